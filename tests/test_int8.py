"""tiwm-export --int8: same I/O contract, an honest report, a gate that can fail, disjoint data."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("torch")

from helpers import INT8_CALIBRATION as CAL  # noqa: E402
from helpers import INT8_EVAL_SCENES as EVAL

from tiwm.calibration.data import CalibrationError, load_sets  # noqa: E402
from tiwm.io.bundle.manifest import load_bundle  # noqa: E402
from tiwm.io.bundle.spec import preset  # noqa: E402


def _export(out, *extra, calibration=CAL):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "tiwm.export.cli",
            "--random-init",
            "--int8",
            "--out",
            str(out),
            "--calibration",
            calibration,
            "--eval-scenes",
            str(EVAL),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )


def test_int8_bundle_has_the_fp32_io_contract(int8_bundle):
    out, _ = int8_bundle
    q, f = load_bundle(out, roles=("encoder", "planner", "full")), load_bundle(out / "fp32")
    assert q.spec == f.spec
    for name in ("encoder.onnx", "planner.onnx", "full.onnx"):
        assert q.manifest["files"][name]["inputs"] == f.manifest["files"][name]["inputs"]
        assert q.manifest["files"][name]["outputs"] == f.manifest["files"][name]["outputs"]
    assert q.manifest["files"]["encoder.onnx"]["precision"] == "int8"
    ops = {n.op_type for n in __import__("onnx").load(str(out / "encoder.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    from tiwm.runtime.model import Model

    eng = Model(q)
    tokens = eng.encode(np.zeros(q.spec.raster_shape, np.float32))
    assert tokens.shape == (16, 256)
    assert eng.plan(np.zeros((4, 16, 256), np.float32)).shape == (80, 2)


def test_report_recomputed_independently(int8_bundle):
    out, stdout = int8_bundle
    m = json.loads((out / "manifest.json").read_text())
    q = m["quantization"]
    assert "note" not in q and "SQNR encoder tokens" in stdout  # a trained model: no random-init note
    _, ev, _ = load_sets(preset("tiwm"), CAL, EVAL)  # the same held-out scenes, rebuilt here
    # fp32 on ONNX Runtime's CPU EP, the int8 bundle on the engine the export measured (the one that runs it)
    from tiwm import engine as engines

    engine = engines.resolve(engines.EngineConfig())
    planner_engine = engines.for_graph(engine, m["files"]["planner.onnx"]["precision"])
    sessions = {}

    def run(path, feed, on=engines.reference()):
        if path not in sessions:
            sessions[path] = engines.session(path, on)
        return sessions[path].run(None, feed)[0]

    enc_f = np.concatenate(
        [run(out / "fp32/encoder.onnx", {"bev": ev.rasters[i : i + 1]}) for i in range(len(ev.rasters))]
    )
    enc_q = np.concatenate(
        [run(out / "encoder.onnx", {"bev": ev.rasters[i : i + 1]}, engine) for i in range(len(ev.rasters))]
    )
    traj_f = np.concatenate([run(out / "fp32/planner.onnx", {"tokens": enc_f[w][None]}) for w in ev.windows])
    traj_q = np.concatenate([run(out / "planner.onnx", {"tokens": enc_q[w][None]}, planner_engine) for w in ev.windows])
    d = np.linalg.norm(traj_f - traj_q, axis=-1)
    drift = q["accuracy"]["trajectory_drift_m"]
    assert drift["all_points"]["mean"] == pytest.approx(d.mean(), rel=1e-4, abs=1e-7)
    assert drift["all_points"]["max"] == pytest.approx(d.max(), rel=1e-4, abs=1e-7)
    assert drift["final_point"]["p95"] == pytest.approx(np.percentile(d[:, -1], 95), rel=1e-4, abs=1e-7)
    sqnr = 20 * np.log10(np.linalg.norm(enc_f) / np.linalg.norm(enc_f - enc_q))
    assert q["accuracy"]["sqnr_db"]["encoder_tokens"] == pytest.approx(sqnr, abs=1e-3)
    cos = (enc_f * enc_q).sum(-1) / (np.linalg.norm(enc_f, axis=-1) * np.linalg.norm(enc_q, axis=-1))
    assert q["accuracy"]["token_cosine"]["min"] == pytest.approx(cos.min(), abs=1e-6)
    assert (
        q["choices"]["planner"]["choice"] in ("fp32", "dynamic", "static", "bf16") and q["choices"]["planner"]["reason"]
    )
    # bf16 is an OpenVINO mode: measured where the export's engine, or one auto may pick, computes it
    bf16_on = [e.name for e in engines.candidates(engines.EngineConfig()) if engines.computes_bf16(e)]
    expected = {"fp32", "dynamic", "static"} | ({"bf16"} if bf16_on else set())
    assert set(q["choices"]["planner"]["measured"]) == expected
    if bf16_on and bf16_on[0] != engine.name:  # against fp32 on its own engine, and said so
        bf16 = q["choices"]["planner"]["measured"]["bf16"]
        assert bf16["engine"] == bf16_on[0] and bf16["fp32_p50_ms"] > 0
    assert q["accuracy"]["engine"] == engine.describe()
    assert q["speed"]["encoder_speedup"] > 0 and q["worst_tensors"]
    assert q["gate"]["passed"] is True and q["gate"]["max_drift_m"] == 1.0


def test_gate_fails_on_an_impossible_threshold(tmp_path):
    res = _export(tmp_path / "b", "--max-drift-m", "0", "--calib-method", "minmax")  # the search's failure: below
    assert res.returncode == 1 and "exceeds --max-drift-m 0" in res.stderr and "Hint: drop --calib-method" in res.stderr
    assert not (tmp_path / "b" / "manifest.json").exists()
    report = json.loads((tmp_path / "b" / "int8_report.json").read_text())
    assert report["gate"]["passed"] is False and "Traceback" not in res.stderr
    assert "RANDOM-INIT" in report["note"]  # the figures say they describe no trained model


def test_calibration_and_evaluation_are_disjoint(int8_bundle):
    out, _ = int8_bundle
    split = json.loads((out / "manifest.json").read_text())["quantization"]["split"]
    assert split["rule"] == "disjoint seed ranges"
    cal, ev, _ = load_sets(preset("tiwm"), "synthetic:5", 5)
    assert not set(cal.scenes) & set(ev.scenes)
    assert cal.windows.max() < len(cal.rasters) and ev.windows.max() < len(ev.rasters)


def test_recording_split_is_disjoint_in_time(tmp_path):
    from tiwm.io.recording import RecordingWriter
    from tiwm.io.scene.schema import encode
    from tiwm.world.synthetic import generate

    world, samples = generate(seed=8, count=60, rate_hz=10)
    path = tmp_path / "rec.mcap"
    with RecordingWriter(path, "ego", 1) as rec:
        rec.add("map", 0, encode(world.to_message()))
        for i, s in enumerate(samples):
            rec.add("scene", i * 10**8, encode(s.scene))
    cal, ev, split = load_sets(preset("tiwm"), str(path))
    assert not set(cal.scenes) & set(ev.scenes) and max(cal.scenes) < min(ev.scenes)
    # 10 Hz: a window needs the frame 1.5 s (15 frames) back, inside its own side of the split
    assert len(cal.rasters) == 42 and len(cal.windows) == 42 - 15
    assert len(ev.rasters) == 18 and len(ev.windows) == 18 - 15
    assert "first 70%" in split["rule"]


def test_malformed_calibration_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "cal.mcap"
    bad.write_bytes(b"garbage")
    with pytest.raises(CalibrationError, match="not a tiwm recording"):
        load_sets(preset("tiwm"), str(bad))
    with pytest.raises(CalibrationError, match="synthetic:N"):
        load_sets(preset("tiwm"), "synthetic:many")
    res = _export(tmp_path / "o", calibration=str(bad))
    assert res.returncode == 2 and "not a tiwm recording" in res.stderr and "Traceback" not in res.stderr


DEMO_SETS = ("--calibration", "synthetic:8", "--eval-scenes", "4")  # a third of the Quick start's: the same branches


def _export_demo(out, *extra):
    """The embedded (trained) demo model, whose drift figures mean something (a random-init one's do not),
    on sets a third of the Quick start's."""
    return subprocess.run(
        [sys.executable, "-m", "tiwm.export.cli", "--int8", "--out", str(out), *DEMO_SETS, *extra],
        capture_output=True,
        text=True,
        timeout=900,
    )


def _drift_alone(out, method: str) -> tuple[float, str]:
    """The worst drift over the engines auto may pick, of `method` alone (exported whatever its drift),
    and the planner it kept. The gate is set near zero: the planner's choice depends on its share of
    the gate, and a low one keeps the fp32 planner, as the search's gate just below this drift does
    (bf16's 0.01 m and dynamic int8's 0.04 m are over a quarter of it)."""
    res = _export_demo(out, "--calib-method", method, "--allow-drift", "--max-drift-m", "0.001")
    assert res.returncode == 0, res.stderr[-3000:]
    alone = json.loads((out / "manifest.json").read_text())["quantization"]
    assert alone["calibration"]["method"] == method and alone["calibration"]["searched"] is False
    return max(alone["calibration"]["drift_by_engine_m"].values()), alone["choices"]["planner"]["choice"]


def test_the_default_search_takes_the_first_calibration_that_passes(tmp_path):
    """minmax made to fail (the gate just under its drift, measured alone on the same sets), and the
    search goes on: it keeps the first step that passes, every one before it failed; or, where none
    passes, it fails with the one-line error and a report of every attempt. Which happens depends on
    the sets: on the Quick start's, on the drivable world, no step beats minmax (docs/int8.md)."""
    minmax_drift, planner = _drift_alone(tmp_path / "minmax", "minmax")
    assert planner == "fp32"
    gate = round(minmax_drift * 0.99, 6)
    res = _export_demo(tmp_path / "auto", "--max-drift-m", str(gate))
    failed = tmp_path / "auto" / "int8_report.json"
    q = json.loads(failed.read_text() if res.returncode else (tmp_path / "auto" / "manifest.json").read_text())
    assert (q if res.returncode else q["quantization"])["choices"]["planner"]["choice"] == planner  # both gates
    if res.returncode != 0:
        lines = [x for x in res.stderr.splitlines() if x.startswith("tiwm-export: error:")]
        assert res.returncode == 1 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr[-3000:]
        tried = json.loads((tmp_path / "auto" / "int8_report.json").read_text())["calibration"]["attempts"]
        assert f"the search tried {len(tried)} calibrations" in lines[0] and len(tried) >= 4
        assert all(not a["passed"] and a["drift_mean_m"] > gate for a in tried)
        assert tried[0]["method"] == "minmax" and tried[0]["drift_mean_m"] == pytest.approx(minmax_drift, rel=1e-3)
        assert not (tmp_path / "auto" / "manifest.json").exists()  # no loadable bundle from a failed gate
        return
    q = json.loads((tmp_path / "auto" / "manifest.json").read_text())["quantization"]
    tried = q["calibration"]["attempts"]
    assert tried[0]["method"] == "minmax" and not tried[0]["float_nodes"] and tried[0]["passed"] is False
    assert tried[0]["drift_mean_m"] == pytest.approx(minmax_drift, rel=1e-3)  # the same calibration, measured again
    assert [a["passed"] for a in tried] == [False] * (len(tried) - 1) + [True]  # it stops at the first pass
    assert all(a["drift_mean_m"] > gate for a in tried[:-1]) and tried[-1]["drift_mean_m"] <= gate
    kept = tried[-1]
    assert (q["calibration"]["method"], q["calibration"]["float_nodes"]) == (kept["method"], kept["float_nodes"])
    assert q["calibration"]["searched"] is True and q["gate"]["passed"] is True
    # the search's figures are the report's: the gate judged the graph that was kept, on each engine that may run it
    engine = q["accuracy"]["engine"].split()[0]
    assert q["accuracy"]["trajectory_drift_m"]["all_points"]["mean"] == pytest.approx(
        kept["drift_by_engine_m"][engine], rel=1e-6
    )
    assert kept["drift_mean_m"] == max(kept["drift_by_engine_m"].values()) <= gate
    assert q["calibration"]["drift_by_engine_m"] == kept["drift_by_engine_m"]
    line = next(ln for ln in res.stdout.splitlines() if "] calibration: " in ln)
    assert "the first of the search that passes" in line and f"minmax drifts {tried[0]['drift_mean_m']:.4f} m" in line
