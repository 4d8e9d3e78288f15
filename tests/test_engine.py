"""Engine selection, fallback and parity: the OpenVINO EP, OpenVINO's own runtime and ONNX Runtime's
CPU EP on real rasters."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from tiwm import engine as engines
from tiwm.calibration.accuracy import sqnr_db
from tiwm.io.bundle.manifest import load_bundle
from tiwm.world.dataset import synthetic_sequences

HAVE_OPENVINO = engines.openvino_device()[0] is not None
needs_openvino = pytest.mark.skipif(not HAVE_OPENVINO, reason=f"no OpenVINO EP here: {engines.openvino_device()[1]}")
HAVE_NATIVE = engines.openvino_native()[0] is not None
needs_native = pytest.mark.skipif(not HAVE_NATIVE, reason=f"no OpenVINO runtime here: {engines.openvino_native()[1]}")
OPENVINOS = [pytest.param("openvino", marks=needs_openvino), pytest.param("openvino-native", marks=needs_native)]


def test_auto_takes_openvino_where_it_registers_and_says_why():
    r = engines.resolve(engines.EngineConfig())
    assert r.name == ("openvino" if HAVE_OPENVINO else "cpu") and r.reason
    assert engines.resolve(engines.EngineConfig(engine="cpu")).name == "cpu"  # forced
    with pytest.raises(engines.EngineError, match="bf16 needs the openvino engine"):
        engines.resolve(engines.EngineConfig(engine="cpu", precision="bf16"))
    with pytest.raises(engines.EngineError, match="not one of"):
        engines.resolve(engines.EngineConfig(engine="tensorrt"))


def test_without_the_plugin_auto_falls_back_and_openvino_is_a_clear_error(tmp_path):
    """The plugin made unimportable in a fresh interpreter, as on a machine it has no wheel for."""
    code = (
        "import sys, json; sys.modules['onnxruntime_ep_openvino'] = None\n"
        "from tiwm import engine as e\n"
        "r = e.resolve(e.EngineConfig())\n"
        "try:\n    e.resolve(e.EngineConfig(engine='openvino')); err = None\n"
        "except e.EngineError as exc:\n    err = str(exc)\n"
        "print(json.dumps({'name': r.name, 'reason': r.reason, 'error': err}))"
    )
    out = json.loads(
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    )
    assert out["name"] == "cpu" and "not installed" in out["reason"]
    assert out["error"].startswith("engine openvino is not available: the onnxruntime-ep-openvino plugin")


@pytest.fixture(scope="module")
def rasters(int8_bundle):
    bundle, _ = int8_bundle
    spec = load_bundle(bundle).spec
    seqs = synthetic_sequences(spec, [4_100_000, 4_100_001], 8)  # held-out scenes, apart from every other set
    return seqs.frames.reshape(-1, *spec.raster_shape)


def _plans(bundle_dir, engine, rasters) -> tuple[np.ndarray, np.ndarray]:
    b = load_bundle(bundle_dir)
    enc, plan = engines.session(b.path("encoder"), engine), engines.session(b.path("planner"), engine)
    tokens = np.stack([enc.run(None, {"bev": r[None]})[0][0] for r in rasters])
    windows = [tokens[i - 3 : i + 1] for i in range(3, len(tokens)) if i % 8 >= 3]  # within one scene
    return tokens, np.stack([plan.run(None, {"tokens": w[None]})[0][0] for w in windows])


@pytest.mark.parametrize("ov_name", OPENVINOS)
@pytest.mark.parametrize(
    "bundle_kind, precision, min_token_sqnr, max_drift_m",
    [
        ("int8", "auto", 25.0, 0.25),  # the product: int8 QDQ on the OpenVINO EP
        ("fp32", "auto", 60.0, 0.01),  # fp32 graphs stay f32 unless asked: near-identical to ORT
        ("fp32", "bf16", 35.0, 0.25),  # the measured bf16 mode
    ],
)
def test_openvino_matches_the_ort_fp32_reference(
    int8_bundle, rasters, ov_name, bundle_kind, precision, min_token_sqnr, max_drift_m
):
    bundle, _ = int8_bundle
    ref_tokens, ref_plans = _plans(bundle / "fp32", engines.reference(), rasters)
    ov = engines.resolve(engines.EngineConfig(engine=ov_name, precision=precision))
    tokens, plans = _plans(bundle if bundle_kind == "int8" else bundle / "fp32", ov, rasters)
    drift = float(np.linalg.norm(plans - ref_plans, axis=-1).mean())
    assert sqnr_db(ref_tokens, tokens) >= min_token_sqnr and drift <= max_drift_m, (sqnr_db(ref_tokens, tokens), drift)


@pytest.mark.parametrize("ov_name", OPENVINOS)
def test_openvino_int8_agrees_with_the_cpu_ep_on_the_same_graph(int8_bundle, rasters, ov_name):
    bundle, _ = int8_bundle
    _, cpu = _plans(bundle, engines.reference(), rasters)
    _, ov = _plans(bundle, engines.resolve(engines.EngineConfig(engine=ov_name)), rasters)
    assert float(np.linalg.norm(ov - cpu, axis=-1).mean()) <= 0.25


@pytest.mark.parametrize("ov_name", OPENVINOS)
def test_compiled_graphs_are_cached_by_bundle_hash(int8_bundle, tmp_path, ov_name):
    from tiwm.runtime.model import Model

    bundle, _ = int8_bundle
    b = load_bundle(bundle)
    cold = Model(b, engines.EngineConfig(engine=ov_name, cache_dir=tmp_path))
    assert cold.cache_warm == {"encoder": False, "planner": False}
    for role in ("encoder", "planner"):  # one folder per engine and float precision (a bf16 planner keeps its own)
        assert any(f.is_file() for f in (tmp_path / b.short_hash / role / ov_name).rglob("*"))
    warm = Model(b, engines.EngineConfig(engine=ov_name, cache_dir=tmp_path))
    assert warm.cache_warm == {"encoder": True, "planner": True} and "cache warm" in warm.describe()
    assert warm.precision == "INT8" and warm.name == ov_name


def test_auto_measures_its_candidates_and_keeps_the_fastest():
    import time

    slow, fast = (engines.Engine(n, "candidate", "f32") for n in ("cpu", "openvino-native"))
    ticks = {"cpu": lambda: time.sleep(0.004), "openvino-native": lambda: None}
    chosen, p50 = engines.fastest([slow, fast], lambda e: ticks[e.name], runs=5)
    assert chosen.name == "openvino-native" and set(p50) == {"cpu", "openvino-native"}
    assert p50["cpu"] >= 4.0 and "the fastest tick here: openvino-native" in chosen.reason

    def broken(engine):
        if engine.name == "openvino-native":
            raise RuntimeError("cannot compile this graph")
        return ticks[engine.name]

    kept, none = engines.fastest([slow, fast], broken)  # an engine that cannot run the graphs is left out, said so
    assert kept.name == "cpu" and none == {} and "openvino-native left out: RuntimeError: cannot compile" in kept.reason
    only = engines.candidates(engines.EngineConfig(engine="cpu"))
    assert [e.name for e in only] == ["cpu"]  # an engine asked for is never second-guessed
    auto = [e.name for e in engines.candidates(engines.EngineConfig())]
    assert auto == (["openvino"] if HAVE_OPENVINO else ["cpu"] + (["openvino-native"] if HAVE_NATIVE else []))


@needs_native
@pytest.mark.skipif(HAVE_OPENVINO, reason="auto takes the OpenVINO EP alone where it offers a device")
def test_auto_measures_its_candidates_in_a_child_and_builds_only_the_winner(int8_bundle, tmp_path, monkeypatch):
    """Both engines in one process keep about 55 MB more than the winner alone (docs/benchmark.md)."""
    import tiwm.runtime.model as model

    b = load_bundle(int8_bundle[0])
    config = engines.EngineConfig(cache_dir=tmp_path)

    def in_process(*_):
        raise AssertionError("auto measured its candidates in the runtime's own process")

    monkeypatch.setattr(model, "fastest", in_process)
    apart = model.Model(b, config)
    assert set(apart.engine_ticks_ms) == {"cpu", "openvino-native"} and apart.engine.reason.startswith(
        "auto, the fastest"
    )
    assert set(apart.sessions) == {"encoder", "planner"} and apart.engine.name in apart.engine_ticks_ms
    assert len(apart.warm_up(2, idle_s=0.01)) == 2
    stopped = threading.Event()
    stopped.set()
    assert apart.warm_up(3, stopped, idle_s=3600.0) == []  # a stop cuts the idle short: no tick, no hour
    monkeypatch.undo()
    monkeypatch.setattr(sys, "executable", str(tmp_path / "no-python"))  # the child cannot start
    here = model.Model(b, config)
    assert set(here.engine_ticks_ms) == {"cpu", "openvino-native"}
    assert "measured in process: the probe process failed: FileNotFoundError" in here.engine.reason


def test_a_bf16_planner_runs_in_bf16_where_the_engine_computes_it(int8_bundle):
    """The export's "bf16" planner is its fp32 graph, measured fastest in bf16: the OpenVINO EP runs
    it so, OpenVINO's own runtime where this CPU has native bf16, the CPU EP in fp32."""
    cpu = engines.reference()
    assert engines.for_graph(cpu, "bf16") == cpu and not engines.computes_bf16(cpu)
    ep = engines.Engine("openvino", "test", "f32")
    assert engines.for_graph(ep, "bf16").precision == "bf16" and engines.for_graph(ep, "fp32") == ep
    if engines.openvino_native()[0] is None:
        return
    import openvino

    native = engines.resolve(engines.EngineConfig(engine="openvino-native"))
    capable = "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    assert engines.native_bf16() == capable
    assert engines.for_graph(native, "bf16").precision == ("bf16" if capable else "f32")
    assert engines.for_graph(native, "int8") == native
    from tiwm.runtime.model import Model

    b = load_bundle(int8_bundle[0])
    b.manifest["files"]["planner.onnx"]["precision"] = "bf16"  # as an export that chose bf16 writes it
    m = Model(b, engines.EngineConfig(engine="openvino-native"))
    assert ("planner bf16;" in m.describe()) == capable, m.describe()
    assert m.plan(np.zeros((4, 16, 256), np.float32)).shape == (80, 2)


def test_every_engine_has_a_value_on_can():
    from tiwm.io.plan import EngineKind

    for name in engines.ENGINES:
        if name != "auto":
            assert EngineKind.of(name).name == name.upper().replace("-", "_")


def test_the_runtime_refuses_an_engine_it_cannot_run(random_fp32_bundle):
    from helpers import endpoint, spawn

    proc = spawn(
        "tiwm-runtime",
        "--zenoh",
        endpoint(),
        "--model",
        str(random_fp32_bundle),
        "--engine",
        "cpu",
        "--precision",
        "bf16",
    )
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and err.strip().count("\n") == 0 and "bf16 needs the openvino engine" in err, err
