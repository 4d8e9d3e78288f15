"""Sessions of one graph on an Engine (ONNX Runtime's, or OpenVINO's own with an InferenceSession's
face), with OpenVINO's compiled-graph cache, and `fastest`: the engine `auto` keeps, measured."""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import onnxruntime as ort

from .select import NATIVE, Engine, EngineError, openvino_device

FASTEST_WARMUP = 3  # ticks per candidate before timing: first runs allocate and page in
FASTEST_RUNS = 12  # timed ticks per candidate, interleaved so that a busy moment hits all alike

_native_core = None


class _Port:
    def __init__(self, name: str, shape: list):
        self.name, self.shape = name, shape


class NativeSession:
    """A graph compiled by OpenVINO's own runtime, run through the part of onnxruntime's
    InferenceSession the product uses: run(None, feed), get_inputs(), get_outputs()."""

    def __init__(self, path: str | Path, props: dict):
        global _native_core
        import openvino

        if _native_core is None:
            _native_core = openvino.Core()
        self.compiled = _native_core.compile_model(str(path), "CPU", props)
        self.request = self.compiled.create_infer_request()
        self._inputs = [_Port(p.get_any_name(), _dims(p)) for p in self.compiled.inputs]
        self._outputs = [_Port(p.get_any_name(), _dims(p)) for p in self.compiled.outputs]

    def run(self, output_names, feed: dict) -> list:
        # the caller's input buffers are read in place (as CompiledModel.__call__ does): the raster is
        # 1.4 MB, which infer() would otherwise copy each tick; the outputs come back as owned copies
        return list(self.request.infer(feed, share_inputs=True).to_tuple())

    def get_inputs(self) -> list[_Port]:
        return self._inputs

    def get_outputs(self) -> list[_Port]:
        return self._outputs


def _dims(port) -> list:
    return [d.get_length() if d.is_static else None for d in port.get_partial_shape()]


def default_cache_dir() -> Path:
    """Compiled graphs: $TIWM_CACHE_DIR, else $XDG_CACHE_HOME/tiwm/engine, else ~/.cache/tiwm/engine."""
    if os.environ.get("TIWM_CACHE_DIR"):
        return Path(os.environ["TIWM_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tiwm" / "engine"


def session(path: str | Path, engine: Engine, cache_key: str | None = None) -> ort.InferenceSession:
    """An InferenceSession for one graph on `engine`. cache_key (the bundle's hash and the graph's
    role) names the folder under the cache directory where OpenVINO keeps the compiled graph."""
    cfg = engine.config
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = cfg.threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if cfg.spinning else "0")
    opts.log_severity_level = 3
    if engine.name == "cpu":
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    props = {
        "PERFORMANCE_HINT": "LATENCY",
        "NUM_STREAMS": "1",
        "INFERENCE_NUM_THREADS": str(cfg.threads),
        "INFERENCE_PRECISION_HINT": engine.precision,
    }
    cache = _cache(engine, cache_key)
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        props["CACHE_DIR"] = str(cache)
    if engine.name == NATIVE:
        return NativeSession(path, props)  # the face of an InferenceSession that the product uses
    device, why = openvino_device()
    if device is None:
        raise EngineError(f"engine openvino is not available: {why}")
    opts.add_provider_for_devices([device], {"load_config": json.dumps({"CPU": props})})
    return ort.InferenceSession(str(path), opts)


def timed_session(path: str | Path, engine: Engine, cache_key: str | None = None):
    """(session, seconds it took to build, whether OpenVINO's cache held the graph already)."""
    cache = _cache(engine, cache_key)
    warm = cache is not None and cache.is_dir() and any(cache.iterdir())
    t0 = time.perf_counter()
    sess = session(path, engine, cache_key)
    return sess, time.perf_counter() - t0, warm


def _cache(engine: Engine, cache_key: str | None) -> Path | None:
    """Where OpenVINO (the EP or its own runtime) keeps this graph compiled; None for the CPU EP."""
    if engine.name == "cpu" or cache_key is None:
        return None
    return (engine.config.cache_dir or default_cache_dir()) / cache_key / engine.name / engine.precision


def fastest(engines: list[Engine], tick_on, runs: int = FASTEST_RUNS) -> tuple[Engine, dict[str, float]]:
    """The engine whose tick is fastest here, and every candidate's p50 in ms. `tick_on(engine)` gives
    a function that runs one tick on that engine; the candidates' ticks are timed interleaved."""
    ticks, left_out = {engines[0].name: tick_on(engines[0])}, []
    for other in engines[1:]:
        try:
            ticks[other.name] = tick_on(other)
        except Exception as exc:  # a graph one engine cannot compile leaves that engine out, said so
            left_out.append(f"{other.name} left out: {type(exc).__name__}: {str(exc)[:200]}")
    if len(ticks) == 1:
        return (
            replace(engines[0], reason=f"{engines[0].reason}; {'; '.join(left_out)}") if left_out else engines[0]
        ), {}
    times: dict[str, list[float]] = {name: [] for name in ticks}
    for _ in range(FASTEST_WARMUP):
        for tick in ticks.values():
            tick()
    for _ in range(runs):
        for name, tick in ticks.items():
            t0 = time.perf_counter()
            tick()
            times[name].append((time.perf_counter() - t0) * 1e3)
    p50 = {name: sorted(t)[len(t) // 2] for name, t in times.items()}
    measured = ", ".join(f"{name} {ms:.2f} ms" for name, ms in sorted(p50.items(), key=lambda kv: kv[1]))
    best = min((e for e in engines if e.name in ticks), key=lambda e: p50[e.name])
    return replace(best, reason=f"auto, the fastest tick here: {measured} (p50 of {runs}, interleaved)"), p50
