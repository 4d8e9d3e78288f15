"""tiwm-export: a verified fp32 bundle whose three graphs run in ONNX Runtime within parity."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from tiwm.io.bundle.manifest import BundleError, load_bundle, sha256_file  # noqa: E402
from tiwm.world.dataset import synthetic_sequences  # noqa: E402


def test_manifest(random_fp32_bundle):
    m = json.loads((random_fp32_bundle / "manifest.json").read_text())
    assert m["format"] == "tiwm-bundle" and m["format_version"] == 1
    assert m["model"]["weights"] == "random-init, seed 0"
    assert abs(m["model"]["parameters"]["total"] - 12.45e6) / 12.45e6 <= 0.05
    assert set(m["files"]) == {"encoder.onnx", "planner.onnx", "full.onnx"}
    for name, entry in m["files"].items():
        assert entry["sha256"] == sha256_file(random_fp32_bundle / name)
        assert entry["precision"] == "fp32" and entry["opset"] == 17
    enc = m["files"]["encoder.onnx"]
    assert enc["inputs"] == [{"name": "bev", "shape": ["batch", 7, 224, 224], "dtype": "float32"}]
    assert enc["outputs"] == [{"name": "tokens", "shape": ["batch", 16, 256], "dtype": "float32"}]
    assert m["files"]["planner.onnx"]["outputs"][0]["shape"] == ["batch", 80, 2]
    assert m["verification"]["passed"] is True
    assert m["verification"]["tokens_max_abs_err"] <= 1e-4
    for key in ("torch", "onnx", "onnxruntime"):
        assert m["versions"][key]
    # weights inline: nothing but the graphs and the manifest
    assert sorted(p.name for p in random_fp32_bundle.iterdir()) == [
        "encoder.onnx",
        "full.onnx",
        "manifest.json",
        "planner.onnx",
    ]


def test_graphs_match_torch_independently(random_fp32_bundle):
    """Recompute parity here from the bundle and a freshly seeded model, on other scenes."""
    from tiwm.export.model import TIWM
    from tiwm.io.bundle.spec import preset

    torch.manual_seed(0)
    model = TIWM(preset("tiwm")).eval()
    bundle = load_bundle(random_fp32_bundle, roles=("encoder", "planner", "full"))
    sess = {
        r: ort.InferenceSession(str(bundle.path(r)), providers=["CPUExecutionProvider"])
        for r in ("encoder", "planner", "full")
    }
    bev = synthetic_sequences(bundle.spec, [11], 4).frames  # [1, 4, C, H, W]
    with torch.no_grad():
        tokens = model.encoder(torch.from_numpy(bev[0])).numpy()
        traj = model(torch.from_numpy(bev)).numpy()
    ort_tokens = sess["encoder"].run(None, {"bev": bev[0]})[0]
    ort_traj = sess["planner"].run(None, {"tokens": ort_tokens[None]})[0]
    ort_full = sess["full"].run(None, {"bev_history": bev})[0]
    assert np.abs(ort_tokens - tokens).max() <= 1e-4
    assert np.abs(ort_traj - traj).max() <= 1e-4
    assert np.abs(ort_full - traj).max() <= 1e-4


def test_tampered_bundle_is_refused(random_fp32_bundle, tmp_path):
    import shutil

    copy = tmp_path / "b"
    shutil.copytree(random_fp32_bundle, copy)
    with open(copy / "planner.onnx", "r+b") as f:
        f.seek(1000)
        byte = f.read(1)
        f.seek(1000)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(BundleError, match="planner.onnx sha256"):
        load_bundle(copy)
    (copy / "manifest.json").write_text("{")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(copy)
    with pytest.raises(BundleError, match="manifest.json is missing"):
        load_bundle(tmp_path)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "tiwm.export.cli", *args], capture_output=True, text=True, timeout=300)


def test_cli_int8_not_yet_and_bad_checkpoint(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    res = _cli("--checkpoint", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert "cannot be read safely" in res.stderr and "Traceback" not in res.stderr
    res = _cli("--help")
    assert res.returncode == 0
    for flag in ("--checkpoint", "--spec", "--out", "--opset", "--int8"):
        assert flag in res.stdout
