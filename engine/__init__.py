"""tiwm.engine: ONNX Runtime sessions on the execution provider that runs them fastest here.

`--engine auto|openvino|cpu` is the whole choice, the same flag in tiwm-runtime, tiwm-bench,
tiwm-eval and tiwm-export's speed and drift reports:
- `openvino`: ONNX Runtime with the OpenVINO execution provider plugin (`onnxruntime-ep-openvino`,
  registered into the plain onnxruntime through the plugin-EP API), on the CPU device;
- `openvino-native`: OpenVINO's own runtime (`compile_model`) on the same ONNX files, where the
  `openvino` package is installed;
- `cpu`: ONNX Runtime's own CPU execution provider (MLAS);
- `auto`: openvino where the plugin registers and offers a CPU device (the EP lists none on AMD
  CPUs); else the faster of cpu and openvino-native, measured at start (`fastest`), with the reason.

Precision stays honest: OpenVINO runs fp32 graphs in bf16 on AMX/AVX512-BF16 CPUs unless told
otherwise, so the hint is f32 unless `--precision bf16` asks for bf16, or the bundle records its
planner as "bf16" (the export measured it faster and within its drift share; `for_graph`). Int8 (QDQ) graphs keep
their integer arithmetic either way; the hint covers their float parts.
"""

from .cli import add_engine_args, config_from_args
from .select import (
    ENGINES,
    OPENVINO_EP,
    PRECISIONS,
    Engine,
    EngineConfig,
    EngineError,
    candidates,
    computes_bf16,
    for_graph,
    native_bf16,
    openvino_device,
    openvino_native,
    reference,
    resolve,
)
from .sessions import NativeSession, default_cache_dir, fastest, session, timed_session

__all__ = [
    "ENGINES",
    "OPENVINO_EP",
    "PRECISIONS",
    "Engine",
    "EngineConfig",
    "EngineError",
    "NativeSession",
    "add_engine_args",
    "candidates",
    "computes_bf16",
    "config_from_args",
    "default_cache_dir",
    "fastest",
    "for_graph",
    "native_bf16",
    "openvino_device",
    "openvino_native",
    "reference",
    "resolve",
    "session",
    "timed_session",
]
