"""ONNX Runtime sessions for a bundle's encoder and planner, checked against its spec."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from tiwm.io.bundle import GRAPHS, Bundle, BundleError, load_bundle
from tiwm.io.spec import MAP_LAYERS, Spec

SUPPORTED_SOURCES = {"ego", "agents", "map", "route"}
SUPPORTED_ORIENTATION = "nuplan-heading-up"


@dataclass(frozen=True)
class ThreadConfig:
    intra_op: int = 2  # the vehicle computer's 2 cores
    spinning: bool = False  # measured: spinning steals the Zenoh/CAN threads' core on 2 cores (README)
    optimized_model_dir: str | None = None  # cache ORT's optimized graphs here


def check_servable(spec: Spec) -> None:
    """Refuse specs this runtime cannot rasterize or plan with; the message names the field."""
    r = spec.raster
    if r.orientation != SUPPORTED_ORIENTATION:
        raise BundleError(f"spec.raster.orientation {r.orientation!r} is not served (only {SUPPORTED_ORIENTATION!r})")
    if r.dtype != "float32":
        raise BundleError(f"spec.raster.dtype {r.dtype!r} is not served (only float32)")
    for i, ch in enumerate(r.channels):
        if ch.source not in SUPPORTED_SOURCES:
            raise BundleError(f"spec.raster.channels[{i}].source {ch.source!r} is not served")
        for lv in ch.layers:
            if lv.layer not in MAP_LAYERS:
                raise BundleError(f"spec.raster.channels[{i}].layers: map layer {lv.layer!r} is not served")


def _expect_shape(session: ort.InferenceSession, role: str, side: str, expected: tuple, fields: tuple[str, ...]) -> None:
    info = (session.get_inputs() if side == "input" else session.get_outputs())[0]
    got = tuple(info.shape[1:])
    for g, e, field in zip(got, expected, fields):
        if isinstance(g, int) and g != e:
            raise BundleError(f"{GRAPHS[role][0]} {side} {info.name!r} has shape {list(info.shape)}, but the manifest's "
                              f"{field} says {e}: the bundle's spec does not match its graphs")


class Engine:
    """encode(bev [C, H, W]) -> tokens [N, D]; plan(tokens [F, N, D]) -> trajectory [P, 2]."""

    def __init__(self, bundle: Bundle, threads: ThreadConfig = ThreadConfig()):
        self.bundle, self.spec = bundle, bundle.spec
        check_servable(self.spec)
        self.sessions = {role: self._session(role, threads) for role in ("encoder", "planner")}
        s = self.spec
        _expect_shape(self.sessions["encoder"], "encoder", "input", s.raster_shape,
                      ("spec.raster.channels (count)", "spec.raster.height", "spec.raster.width"))
        _expect_shape(self.sessions["encoder"], "encoder", "output", (s.tokens.count, s.tokens.dim),
                      ("spec.tokens.count", "spec.tokens.dim"))
        _expect_shape(self.sessions["planner"], "planner", "input", (s.history.frames, s.tokens.count, s.tokens.dim),
                      ("spec.history.frames", "spec.tokens.count", "spec.tokens.dim"))
        _expect_shape(self.sessions["planner"], "planner", "output", (s.trajectory.points, 2),
                      ("spec.trajectory.points", "trajectory axes"))
        self._enc_in = np.zeros((1, *s.raster_shape), np.float32)  # reused: no allocation per tick
        self._plan_in = np.zeros((1, s.history.frames, s.tokens.count, s.tokens.dim), np.float32)

    def _session(self, role: str, threads: ThreadConfig) -> ort.InferenceSession:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads.intra_op
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if threads.spinning else "0")
        opts.log_severity_level = 3
        if threads.optimized_model_dir:
            os.makedirs(threads.optimized_model_dir, exist_ok=True)
            opts.optimized_model_filepath = os.path.join(threads.optimized_model_dir, f"{role}.opt.onnx")
        try:
            return ort.InferenceSession(str(self.bundle.path(role)), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own types for a graph it cannot load
            raise BundleError(f"{GRAPHS[role][0]} cannot be loaded by ONNX Runtime: {exc}") from None

    def encode(self, bev: np.ndarray) -> np.ndarray:
        self._enc_in[0] = bev
        return self.sessions["encoder"].run(None, {"bev": self._enc_in})[0][0]

    def plan(self, tokens: np.ndarray) -> np.ndarray:
        self._plan_in[0] = tokens
        return self.sessions["planner"].run(None, {"tokens": self._plan_in})[0][0]

    def warm_up(self, runs: int = 5, stop=None) -> None:
        zeros_bev = np.zeros(self.spec.raster_shape, np.float32)
        zeros_tok = np.zeros((self.spec.history.frames, self.spec.tokens.count, self.spec.tokens.dim), np.float32)
        for _ in range(runs):
            if stop is not None and stop.is_set():
                return
            self.encode(zeros_bev)
            self.plan(zeros_tok)


def open_engine(bundle_dir, threads: ThreadConfig = ThreadConfig()) -> Engine:
    return Engine(load_bundle(bundle_dir), threads)
