"""Which engine runs a bundle's graphs: ONNX Runtime with the OpenVINO EP plugin, its own CPU EP, or
OpenVINO's own runtime on the same ONNX files.

An `Engine` is that choice made: its name, why, and the float precision it computes in.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from dataclasses import dataclass, field
from pathlib import Path

import onnxruntime as ort

from tiwm.errors import TiwmError

ENGINES = ("auto", "openvino", "openvino-native", "cpu")
NATIVE = "openvino-native"
PRECISIONS = ("auto", "f32", "bf16")
OPENVINO_EP = "OpenVINOExecutionProvider"
OPENVINO_LIBRARY_NAME = "openvino_ep"

_registration: dict = {}
_registration_lock = threading.Lock()


class EngineError(TiwmError, ValueError):
    """An engine that was asked for and cannot run here; the message says why."""


@dataclass(frozen=True)
class EngineConfig:
    engine: str = "auto"
    precision: str = "auto"  # fp32 graphs: f32 unless bf16 is asked for
    threads: int = 2  # the vehicle computer's 2 cores
    spinning: bool = False  # ONNX Runtime's intra-op threads spin between ops (docs/benchmark.md)
    cache_dir: Path | None = None  # OpenVINO's compiled graphs, keyed by bundle; None: default_cache_dir()


@dataclass(frozen=True)
class Engine:
    """The engine that will run, and why."""

    name: str  # "openvino", "openvino-native" or "cpu"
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


def openvino_native():
    """OpenVINO's own runtime (the `openvino` package); (its version, None) or (None, why not)."""
    try:
        import openvino
    except ImportError:
        return None, "the openvino package is not installed (x86-64 Linux wheels only)"
    return openvino.__version__, None


@functools.cache
def native_bf16() -> bool:
    """Whether OpenVINO's own runtime computes bf16 natively on this CPU (AVX512-BF16 or AMX): its CPU
    plugin lists BF16 among its optimization capabilities (AMD's Zen 4 and 5 do; Zen 3 does not)."""
    if openvino_native()[0] is None:
        return False
    import openvino

    return "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def computes_bf16(engine: Engine) -> bool:
    """Whether `engine` computes a float graph in bf16 when told to: the OpenVINO EP (measured where it
    offers a device), or OpenVINO's own runtime on a CPU with native bf16."""
    return engine.name == "openvino" or (engine.name == NATIVE and native_bf16())


def for_graph(engine: Engine, precision: str) -> Engine:
    """`engine` as it runs a graph its bundle records at `precision`: a "bf16" graph (an fp32 graph
    the export measured fastest in bf16, within its drift share) in bf16 where the engine computes it."""
    return dataclasses.replace(engine, precision="bf16") if precision == "bf16" and computes_bf16(engine) else engine


def candidates(config: EngineConfig) -> list[Engine]:
    """The engines `auto` chooses among by measuring a tick (tiwm.engine.fastest): ONNX Runtime's
    OpenVINO EP where it offers a CPU device (measured fastest on Intel, and alone then), else its
    CPU EP and, where installed, OpenVINO's own runtime."""
    first = resolve(config)
    if config.engine != "auto" or first.name != "cpu" or config.precision == "bf16":
        return [first]
    version, _ = openvino_native()
    if version is None:
        return [first]
    return [first, Engine(NATIVE, f"auto: OpenVINO {version} compile_model", "f32", config)]


def resolve(config: EngineConfig) -> Engine:
    if config.engine not in ENGINES:
        raise EngineError(f"engine {config.engine!r} is not one of {', '.join(ENGINES)}")
    if config.precision not in PRECISIONS:
        raise EngineError(f"precision {config.precision!r} is not one of {', '.join(PRECISIONS)}")
    precision = "bf16" if config.precision == "bf16" else "f32"
    if config.engine == "cpu":
        if precision == "bf16":
            raise EngineError("--precision bf16 needs the openvino engine (the CPU EP runs fp32 graphs in fp32)")
        return Engine("cpu", "asked for", "f32", config)
    if config.engine == NATIVE:
        version, why_not = openvino_native()
        if version is None:
            raise EngineError(f"engine {NATIVE} is not available: {why_not}")
        return Engine(NATIVE, f"OpenVINO {version} compile_model, asked for", precision, config)
    device, why = openvino_device()
    if device is not None:
        return Engine(
            "openvino", "OpenVINO EP on CPU" + (" (auto)" if config.engine == "auto" else ""), precision, config
        )
    if config.engine == "openvino":
        raise EngineError(f"engine openvino is not available: {why}")
    if precision == "bf16":
        raise EngineError(f"--precision bf16 needs the openvino engine, which is not available: {why}")
    return Engine("cpu", f"auto: {why}", "f32", config)


def reference(threads: int = 2) -> Engine:
    """ONNX Runtime's CPU EP: the fp32 reference every engine and precision is measured against."""
    return Engine("cpu", "ONNX Runtime's CPU EP", "f32", EngineConfig(engine="cpu", threads=threads))
