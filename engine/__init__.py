"""tiwm.engine: ONNX Runtime sessions on the execution provider that runs them fastest here.

`--engine auto|openvino|cpu` is the whole choice, the same flag in tiwm-runtime, tiwm-bench,
tiwm-eval and tiwm-export's speed and drift reports:
- `openvino`: ONNX Runtime with the OpenVINO execution provider plugin (`onnxruntime-ep-openvino`,
  registered into the plain onnxruntime through the plugin-EP API), on the CPU device;
- `cpu`: ONNX Runtime's own CPU execution provider (MLAS);
- `auto`: openvino where the plugin registers and offers a CPU device, else cpu, with the reason.

Precision stays honest: OpenVINO runs fp32 graphs in bf16 on AMX/AVX512-BF16 CPUs unless told
otherwise, so the hint is f32 unless `--precision bf16` asks for bf16. Int8 (QDQ) graphs keep
their integer arithmetic either way; the hint covers their float parts.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import onnxruntime as ort

ENGINES = ("auto", "openvino", "cpu")
PRECISIONS = ("auto", "f32", "bf16")
OPENVINO_EP = "OpenVINOExecutionProvider"
OPENVINO_LIBRARY_NAME = "openvino_ep"

_registration: dict = {}
_registration_lock = threading.Lock()


class EngineError(ValueError):
    """An engine that was asked for and cannot run here; the message says why."""


def default_cache_dir() -> Path:
    """Compiled graphs: $TIWM_CACHE_DIR, else $XDG_CACHE_HOME/tiwm/engine, else ~/.cache/tiwm/engine."""
    if os.environ.get("TIWM_CACHE_DIR"):
        return Path(os.environ["TIWM_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tiwm" / "engine"


@dataclass(frozen=True)
class EngineConfig:
    engine: str = "auto"
    precision: str = "auto"  # fp32 graphs: f32 unless bf16 is asked for
    threads: int = 2  # the vehicle computer's 2 cores
    spinning: bool = False  # ONNX Runtime's intra-op threads spin between ops (docs/benchmark.md)
    cache_dir: Path | None = None  # OpenVINO's compiled graphs, keyed by bundle; None: default_cache_dir()


@dataclass(frozen=True)
class Resolved:
    """The engine that will run, and why."""

    name: str  # "openvino" or "cpu"
    reason: str
    precision: str  # "f32" or "bf16": the float arithmetic
    config: EngineConfig = field(default_factory=EngineConfig)

    def describe(self) -> str:
        return f"{self.name} ({self.reason}; float precision {self.precision})"


def openvino_device():
    """The OpenVINO EP's CPU device, registering the plugin once per process; (device, None) or (None, why)."""
    with _registration_lock:
        if "result" not in _registration:
            _registration["result"] = _register_openvino()
        return _registration["result"]


def _register_openvino():
    try:
        import onnxruntime_ep_openvino
    except ImportError:
        return None, "the onnxruntime-ep-openvino plugin is not installed (x86-64 Linux wheels only)"
    if not hasattr(ort, "register_execution_provider_library"):
        return None, f"onnxruntime {ort.__version__} has no plugin-EP API (needs 1.23 or later)"
    try:
        ort.register_execution_provider_library(OPENVINO_LIBRARY_NAME, onnxruntime_ep_openvino.get_library_path())
    except Exception as exc:  # a library that will not load, or one registered elsewhere in this process
        if not any(d.ep_name == OPENVINO_EP for d in ort.get_ep_devices()):
            return None, f"the OpenVINO EP plugin did not register: {exc}"
    for dev in ort.get_ep_devices():
        if dev.ep_name == OPENVINO_EP and dev.ep_metadata.get("ov_device") == "CPU":
            return dev, None
    return None, "the OpenVINO EP registered but offers no CPU device"


def resolve(config: EngineConfig) -> Resolved:
    if config.engine not in ENGINES:
        raise EngineError(f"engine {config.engine!r} is not one of {', '.join(ENGINES)}")
    if config.precision not in PRECISIONS:
        raise EngineError(f"precision {config.precision!r} is not one of {', '.join(PRECISIONS)}")
    precision = "bf16" if config.precision == "bf16" else "f32"
    if config.engine == "cpu":
        if precision == "bf16":
            raise EngineError("--precision bf16 needs the openvino engine (the CPU EP runs fp32 graphs in fp32)")
        return Resolved("cpu", "asked for", "f32", config)
    device, why = openvino_device()
    if device is not None:
        return Resolved(
            "openvino", "OpenVINO EP on CPU" + (" (auto)" if config.engine == "auto" else ""), precision, config
        )
    if config.engine == "openvino":
        raise EngineError(f"engine openvino is not available: {why}")
    if precision == "bf16":
        raise EngineError(f"--precision bf16 needs the openvino engine, which is not available: {why}")
    return Resolved("cpu", f"auto: {why}", "f32", config)


def session(path: str | Path, engine: Resolved, cache_key: str | None = None) -> ort.InferenceSession:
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


def timed_session(path: str | Path, engine: Resolved, cache_key: str | None = None):
    """(session, seconds it took to build, whether OpenVINO's cache held the graph already)."""
    warm = False
    if engine.name == "openvino" and cache_key is not None:
        cache = (engine.config.cache_dir or default_cache_dir()) / cache_key / engine.precision
        warm = cache.is_dir() and any(cache.iterdir())
    t0 = time.perf_counter()
    sess = session(path, engine, cache_key)
    return sess, time.perf_counter() - t0, warm


def reference(threads: int = 2) -> Resolved:
    """ONNX Runtime's CPU EP: the fp32 reference every engine and precision is measured against."""
    return Resolved("cpu", "ONNX Runtime's CPU EP", "f32", EngineConfig(engine="cpu", threads=threads))


def add_engine_args(parser: argparse.ArgumentParser, tuning: bool = True) -> None:
    """--engine and --precision; with tuning also --threads, --spin and --cache-dir."""
    g = parser.add_argument_group("inference engine")
    g.add_argument(
        "--engine",
        choices=ENGINES,
        default="auto",
        help="auto: ONNX Runtime's OpenVINO EP where it registers, else its CPU EP (default auto)",
    )
    g.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="float arithmetic of OpenVINO: auto runs fp32 graphs in f32; bf16 is a measured, "
        "faster mode (docs/benchmark.md)",
    )
    if not tuning:
        return
    g.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    g.add_argument("--spin", action="store_true", help="let ONNX Runtime's CPU EP threads spin between ops")
    g.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help=f"where OpenVINO keeps compiled graphs, per bundle (default {default_cache_dir()})",
    )


def config_from_args(args, threads: int | None = None) -> EngineConfig:
    return EngineConfig(
        engine=args.engine,
        precision=args.precision,
        threads=threads if threads is not None else args.threads,
        spinning=getattr(args, "spin", False),
        cache_dir=getattr(args, "cache_dir", None),
    )
