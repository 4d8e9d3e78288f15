"""ONNX Runtime sessions of one graph on an Engine, with OpenVINO's compiled-graph cache."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import onnxruntime as ort

from .select import Engine, EngineError, openvino_device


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
    device, why = openvino_device()
    if device is None:
        raise EngineError(f"engine openvino is not available: {why}")
    props = {
        "PERFORMANCE_HINT": "LATENCY",
        "NUM_STREAMS": "1",
        "INFERENCE_NUM_THREADS": str(cfg.threads),
        "INFERENCE_PRECISION_HINT": engine.precision,
    }
    if cache_key is not None:
        cache = (cfg.cache_dir or default_cache_dir()) / cache_key / engine.precision
        cache.mkdir(parents=True, exist_ok=True)
        props["CACHE_DIR"] = str(cache)
    opts.add_provider_for_devices([device], {"load_config": json.dumps({"CPU": props})})
    return ort.InferenceSession(str(path), opts)


def timed_session(path: str | Path, engine: Engine, cache_key: str | None = None):
    """(session, seconds it took to build, whether OpenVINO's cache held the graph already)."""
    warm = False
    if engine.name == "openvino" and cache_key is not None:
        cache = (engine.config.cache_dir or default_cache_dir()) / cache_key / engine.precision
        warm = cache.is_dir() and any(cache.iterdir())
    t0 = time.perf_counter()
    sess = session(path, engine, cache_key)
    return sess, time.perf_counter() - t0, warm
