"""A bundle's model: its encoder and planner sessions on the chosen engine (tiwm.engine), checked against its spec."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from tiwm.engine import Engine, EngineConfig, EngineError, candidates, computes_bf16, fastest, for_graph, timed_session
from tiwm.io.bundle.manifest import GRAPHS, Bundle, BundleError, load_bundle
from tiwm.io.bundle.spec import MAP_LAYERS, Spec
from tiwm.io.host.process import die_with_parent

SUPPORTED_SOURCES = {"ego", "agents", "map", "route"}
SUPPORTED_ORIENTATION = "nuplan-heading-up"
PROBE_TIMEOUT_S = 300  # building both engines' sessions cold, then timing them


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


def _expect_shape(
    session: ort.InferenceSession, role: str, side: str, expected: tuple, fields: tuple[str, ...]
) -> None:
    info = (session.get_inputs() if side == "input" else session.get_outputs())[0]
    got = tuple(info.shape[1:])
    for g, e, field in zip(got, expected, fields):
        if isinstance(g, int) and g != e:
            raise BundleError(
                f"{GRAPHS[role][0]} {side} {info.name!r} has shape {list(info.shape)}, but the manifest's "
                f"{field} says {e}: the bundle's spec does not match its graphs"
            )


class Model:
    """encode(bev [C, H, W]) -> tokens [N, D]; plan(tokens [F, N, D]) -> trajectory [P, 2], on `engine`."""

    def __init__(self, bundle: Bundle, config: EngineConfig = EngineConfig(), measure_apart: bool = True):
        self.bundle, self.spec = bundle, bundle.spec
        check_servable(self.spec)
        s = self.spec
        self._enc_in = np.zeros((1, *s.raster_shape), np.float32)  # reused: no allocation per tick
        self._plan_in = np.zeros((1, s.history.frames, s.tokens.count, s.tokens.dim), np.float32)
        # an EngineError says why the engine asked for cannot run; auto may measure more than one
        engines = candidates(config)
        apart, why = _fastest_apart(bundle, engines) if measure_apart and len(engines) > 1 else (None, None)
        if apart is not None:  # the winner's sessions only
            self.engine, self.engine_ticks_ms = apart
            built = {self.engine.name: tuple(zip(*(self._session(r, self.engine) for r in ("encoder", "planner"))))}
            self._check_shapes(*built[self.engine.name][0])
        else:
            built = {}

            def tick_on(engine: Engine):
                built[engine.name] = tuple(zip(*(self._session(role, engine) for role in ("encoder", "planner"))))
                enc, plan = built[engine.name][0]
                self._check_shapes(enc, plan)
                return lambda: (enc.run(None, {"bev": self._enc_in}), plan.run(None, {"tokens": self._plan_in}))

            self.engine, self.engine_ticks_ms = fastest(engines, tick_on)
            if why:
                self.engine = dataclasses.replace(
                    self.engine, reason=f"{self.engine.reason}; measured in process: {why}"
                )
        chosen = built.pop(self.engine.name)
        built.clear()  # the slower engine's sessions go now
        self.sessions = dict(zip(("encoder", "planner"), chosen[0]))
        self.compile_s = dict(zip(("encoder", "planner"), chosen[1]))
        self.cache_warm = dict(zip(("encoder", "planner"), chosen[2]))

    def _check_shapes(self, enc, plan) -> None:
        s = self.spec
        _expect_shape(
            enc,
            "encoder",
            "input",
            s.raster_shape,
            ("spec.raster.channels (count)", "spec.raster.height", "spec.raster.width"),
        )
        _expect_shape(
            enc, "encoder", "output", (s.tokens.count, s.tokens.dim), ("spec.tokens.count", "spec.tokens.dim")
        )
        _expect_shape(
            plan,
            "planner",
            "input",
            (s.history.frames, s.tokens.count, s.tokens.dim),
            ("spec.history.frames", "spec.tokens.count", "spec.tokens.dim"),
        )
        _expect_shape(
            plan, "planner", "output", (s.trajectory.points, 2), ("spec.trajectory.points", "trajectory axes")
        )

    @property
    def name(self) -> str:
        return self.engine.name

    @property
    def export_tick_ms(self) -> float | None:
        """The tick (encoder + planner, p50) the export measured on its engine, where it recorded one."""
        speed = (self.bundle.manifest.get("quantization") or {}).get("speed") or {}
        return speed.get("tick_p50_ms")

    @property
    def precision(self) -> str:
        """What the encoder computes in, as the heartbeat's PRECISION names it."""
        if self.bundle.precision == "int8":
            return "INT8"
        return "BF16" if self.engine.precision == "bf16" else "FP32"

    def describe(self) -> str:
        compile_s = (
            ", ".join(
                f"{r} {self.compile_s[r]:.2f} s ({'cache warm' if self.cache_warm[r] else 'cold'})"
                for r in self.sessions
            )
            if self.name != "cpu"
            else ", ".join(f"{r} {self.compile_s[r]:.2f} s" for r in self.sessions)
        )
        planner = self.bundle.graph_precision("planner")
        if planner == "bf16" and not computes_bf16(self.engine):
            planner = "bf16 graph run in fp32 (" + (
                "the CPU EP has no bf16 mode)" if self.name == "cpu" else "OpenVINO has no native bf16 on this CPU)"
            )
        return (
            f"engine {self.engine.describe()}, encoder {self.precision}, planner {planner}; sessions built: {compile_s}"
        )

    def _session(self, role: str, engine: Engine):
        engine = for_graph(engine, self.bundle.graph_precision(role))  # a bf16 planner in bf16 where the engine can
        try:
            return timed_session(self.bundle.path(role), engine, f"{self.bundle.short_hash}/{role}")
        except EngineError:
            raise
        except Exception as exc:  # ORT raises its own types for a graph it cannot load
            raise BundleError(f"{GRAPHS[role][0]} cannot be loaded by {engine.name}: {exc}") from None

    def encode(self, bev: np.ndarray) -> np.ndarray:
        self._enc_in[0] = bev
        return self.sessions["encoder"].run(None, {"bev": self._enc_in})[0][0]

    def plan(self, tokens: np.ndarray) -> np.ndarray:
        self._plan_in[0] = tokens
        return self.sessions["planner"].run(None, {"tokens": self._plan_in})[0][0]

    def warm_up(self, runs: int = 5, stop=None, idle_s: float = 0.0) -> list[float]:
        """Run `runs` ticks (encode + plan) on zeros, each after `idle_s` of idle cores (0: back to back);
        returns each one's milliseconds."""
        zeros_bev = np.zeros(self.spec.raster_shape, np.float32)
        zeros_tok = np.zeros((self.spec.history.frames, self.spec.tokens.count, self.spec.tokens.dim), np.float32)
        times = []
        for _ in range(runs):
            if idle_s and stop is not None:
                stop.wait(idle_s)  # a stop cuts the idle short
            elif idle_s:
                time.sleep(idle_s)
            if stop is not None and stop.is_set():
                break
            t0 = time.perf_counter()
            self.encode(zeros_bev)
            self.plan(zeros_tok)
            times.append((time.perf_counter() - t0) * 1e3)
        return times


def _fastest_apart(bundle: Bundle, engines: list[Engine]) -> tuple[tuple[Engine, dict[str, float]] | None, str | None]:
    """`fastest` among auto's candidates, measured in a child process: (the engine and every p50, None)
    or (None, why not). Once both engines have run in one process, it keeps about 55 MB more than the
    winner alone, after the loser's sessions are freed and the heap trimmed: their libraries' state
    stays (docs/benchmark.md)."""
    config = engines[0].config
    request = {**dataclasses.asdict(config), "bundle": str(bundle.root), "parent_pid": os.getpid()}
    request["cache_dir"] = str(config.cache_dir) if config.cache_dir else None
    code = "from tiwm.runtime.model import probe_main; probe_main()"
    try:
        done = subprocess.run(
            [sys.executable, "-c", code, json.dumps(request)], capture_output=True, text=True, timeout=PROBE_TIMEOUT_S
        )
        if done.returncode != 0:
            return (
                None,
                f"the probe process exited {done.returncode}: {(done.stderr.strip().splitlines() or [''])[-1][:200]}",
            )
        answer = json.loads(done.stdout.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, OSError, ValueError, IndexError) as exc:
        return None, f"the probe process failed: {type(exc).__name__}: {str(exc)[:200]}"
    best = next(e for e in engines if e.name == answer["name"])
    return (dataclasses.replace(best, reason=answer["reason"]), answer["ticks_ms"]), None


def probe_main() -> None:
    """The child of `_fastest_apart`: one JSON line with the fastest engine, its reason and every p50."""
    request = json.loads(sys.argv[1])
    die_with_parent(request.pop("parent_pid"))  # a runtime stopped mid-probe takes its probe with it
    bundle = load_bundle(request.pop("bundle"), verify=False)  # the parent has verified it
    cache_dir = request.pop("cache_dir")
    model = Model(
        bundle, EngineConfig(**request, cache_dir=Path(cache_dir) if cache_dir else None), measure_apart=False
    )
    print(json.dumps({"name": model.engine.name, "reason": model.engine.reason, "ticks_ms": model.engine_ticks_ms}))
