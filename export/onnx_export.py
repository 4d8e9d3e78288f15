"""Trace TIWM to three ONNX graphs (encoder, planner, full) and verify them against torch."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import numpy as np
import torch

from tiwm.io.bundle.manifest import GRAPHS

from .model import TIWM

DEFAULT_OPSET = 17
PARITY_TOLERANCE = 1e-4


@contextlib.contextmanager
def _export_mode():
    """The fused MHA fast path has no ONNX translation; tracing must take the plain path."""
    prev = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        torch.backends.mha.set_fastpath_enabled(prev)


class _Full(torch.nn.Module):
    def __init__(self, model: TIWM):
        super().__init__()
        self.model = model

    def forward(self, bev_history):
        return self.model(bev_history)


def export_graphs(model: TIWM, out: Path, opset: int = DEFAULT_OPSET) -> dict[str, Path]:
    """Write encoder.onnx, planner.onnx and full.onnx with a dynamic batch axis; weights inline."""
    spec = model.spec
    c, h, w = spec.raster_shape
    f, n, d = spec.history.frames, spec.tokens.count, spec.tokens.dim
    model = model.eval()
    out_shapes = {"encoder": (n, d), "planner": (spec.trajectory.points, 2), "full": (spec.trajectory.points, 2)}
    samples = {
        "encoder": (model.encoder, torch.zeros(1, c, h, w)),
        "planner": (model.planner, torch.zeros(1, f, n, d)),
        "full": (_Full(model).eval(), torch.zeros(1, f, c, h, w)),  # a new Module starts in train mode
    }
    paths = {}
    with _export_mode(), torch.no_grad():
        for role, (module, sample) in samples.items():
            name, inputs, outputs = GRAPHS[role]
            path = out / name
            torch.onnx.export(
                module,
                (sample,),
                str(path),
                input_names=list(inputs),
                output_names=list(outputs),
                dynamic_axes={inputs[0]: {0: "batch"}, outputs[0]: {0: "batch"}},
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )
            _pin_output_shape(path, out_shapes[role])
            paths[role] = path
    model.eval()  # torch.onnx.export restores each module's prior mode; keep inference mode regardless
    return paths


def _pin_output_shape(path: Path, dims: tuple[int, ...]) -> None:
    """Tracing loses some static dims (e.g. N after the softmax reshape); the contract fixes them."""
    import onnx

    m = onnx.load(str(path))
    shape = m.graph.output[0].type.tensor_type.shape
    for dim, value in zip(shape.dim[1:], dims):
        dim.Clear()
        dim.dim_value = value
    onnx.save(m, str(path))


def check_graphs(paths: dict[str, Path]) -> None:
    import onnx

    for path in paths.values():
        onnx.checker.check_model(str(path), full_check=True)


def graph_io(path: Path) -> tuple[list[dict], list[dict]]:
    import onnx

    m = onnx.load(str(path), load_external_data=False)

    def describe(values):
        out = []
        for v in values:
            dims = [dd.dim_param or dd.dim_value for dd in v.type.tensor_type.shape.dim]
            out.append(
                {
                    "name": v.name,
                    "shape": dims,
                    "dtype": onnx.helper.tensor_dtype_to_np_dtype(v.type.tensor_type.elem_type).name,
                }
            )
        return out

    return describe(m.graph.input), describe(m.graph.output)


def parity(model: TIWM, paths: dict[str, Path], rasters: np.ndarray, tolerance: float = PARITY_TOLERANCE) -> dict:
    """Max abs error of ONNX Runtime against torch on `rasters` [S, F, C, H, W]."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = {r: ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"]) for r, p in paths.items()}
    errs = {"tokens": 0.0, "trajectory": 0.0, "full_trajectory": 0.0}
    with torch.no_grad():
        for seq in rasters:
            bev = torch.from_numpy(seq)
            tok_t = model.encoder(bev)  # [F, N, D]
            traj_t = model.planner(tok_t[None])
            tok_o = sess["encoder"].run(None, {"bev": seq})[0]
            traj_o = sess["planner"].run(None, {"tokens": tok_t[None].numpy()})[0]
            full_o = sess["full"].run(None, {"bev_history": seq[None]})[0]
            errs["tokens"] = max(errs["tokens"], float(np.abs(tok_o - tok_t.numpy()).max()))
            errs["trajectory"] = max(errs["trajectory"], float(np.abs(traj_o - traj_t.numpy()).max()))
            errs["full_trajectory"] = max(errs["full_trajectory"], float(np.abs(full_o - traj_t.numpy()).max()))
    return {
        "samples": int(len(rasters)),
        "tolerance": tolerance,
        **{f"{k}_max_abs_err": v for k, v in errs.items()},
        "passed": all(v <= tolerance for v in errs.values()),
    }
