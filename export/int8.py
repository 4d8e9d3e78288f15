"""tiwm-export --int8: static QDQ int8 encoder, a measured planner choice, an accuracy gate."""

from __future__ import annotations

import dataclasses
import shutil
import statistics
import tempfile
from functools import partial
from pathlib import Path

import numpy as np
from onnxruntime.quantization import (
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quant_pre_process,
    quantize_dynamic,
    quantize_static,
)

from tiwm import engine as engines
from tiwm.calibration import accuracy
from tiwm.calibration.data import FrameSet, RasterReader, TokenReader, load_sets
from tiwm.calibration.timing import interleaved, pinned
from tiwm.io.bundle.spec import Spec

METHODS = {
    "minmax": CalibrationMethod.MinMax,
    "entropy": CalibrationMethod.Entropy,
    "percentile": CalibrationMethod.Percentile,
}
AUTO = "auto"
SEARCH_METHODS = ("minmax", "percentile", "entropy")  # the calibration search's order, cheapest and plainest first
FLOAT_NODE_STEPS = (2, 4, 8)  # then the most sensitive encoder nodes kept in float, this many in turn
SENSITIVE_OPS = {"Conv", "MatMul", "Gemm"}  # the nodes whose inputs and weights the encoder quantizes
DEFAULT_CALIBRATION = "synthetic:24"
DEFAULT_MAX_DRIFT_M = 0.1
SPEED_REPS = 30
WORST_TENSOR_FRAMES = 8  # qdq_loss_debug keeps every intermediate tensor of every frame in memory
PLANNER_MIN_GAIN = 1.10  # a quantized planner must be at least this much faster to be chosen
PLANNER_DRIFT_SHARE = 0.25  # ... and use at most this share of the drift budget on its own
BF16_BASELINE = "fp32, bf16's engine"  # timed only: bf16 measured on another engine than the export's


def _progress(desc: str, total: int):
    from tiwm.io.host.progress import Progress

    return Progress(total=total or None, desc=desc)


def _static(src: Path, dst: Path, reader, method: str, op_types=None, float_nodes=()) -> None:
    quantize_static(
        str(src),
        str(dst),
        reader,
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
        calibrate_method=METHODS[method],
        op_types_to_quantize=op_types,
        nodes_to_exclude=list(float_nodes),
        extra_options={"WeightSymmetric": True, "ActivationSymmetric": False},
    )


def _median_ms(times: list[float]) -> float:
    return float(statistics.median(times))


def quantize(
    fp32_dir: Path,
    out: Path,
    spec: Spec,
    source: str,
    method: str,
    max_drift_m: float,
    cores: int,
    stage,
    eval_scenes: int = 12,
    engine=None,
    others=(),
) -> dict:
    """Write int8 encoder/planner into `out`; returns the manifest's quantization section.

    `engine` (tiwm.engine.Engine; None: ONNX Runtime's CPU EP) is the engine that will run the
    bundle: the planner's choice, the drift gate and the speed check are measured on it, always
    against the fp32 graphs on ONNX Runtime's CPU EP. `others` are the engines `auto` may pick instead
    at run time (tiwm.engine.candidates): the drift gate measures the encoder on each of them too."""
    with _progress("calibration scenes", 0) as bar:
        cal, ev, split = load_sets(spec, source, eval_scenes, progress=bar.update)
    stage(
        "calibration data",
        f"{len(cal.rasters)} calibration frames / {len(cal.windows)} windows, "
        f"{len(ev.rasters)} held-out frames / {len(ev.windows)} windows ({split['rule']})",
    )
    tmp = Path(tempfile.mkdtemp(prefix="tiwm-int8-"))
    try:
        return _quantize(fp32_dir, out, tmp, spec, cal, ev, split, method, max_drift_m, cores, stage, engine, others)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _quantize(
    fp32_dir, out, tmp, spec, cal: FrameSet, ev: FrameSet, split, method, max_drift_m, cores, stage, engine, others
):
    pre = {}
    for role in ("encoder", "planner"):
        pre[role] = tmp / f"{role}.pre.onnx"
        # symbolic shape inference trips on the traced dynamic-batch Reshapes; ONNX shape inference suffices
        quant_pre_process(str(fp32_dir / f"{role}.onnx"), str(pre[role]), skip_symbolic_shape=True)
    f32 = {r: accuracy.session(fp32_dir / f"{r}.onnx", cores) for r in ("encoder", "planner")}
    cal_tokens = accuracy.encode_all(f32["encoder"], cal.rasters)
    ev_tokens = accuracy.encode_all(f32["encoder"], ev.rasters)
    ref = accuracy.plan_all(f32["planner"], ev_tokens, ev.windows)
    # --- planner: the measurement decides (it reads the fp32 encoder's tokens, so it goes first) ---
    planner_method = SEARCH_METHODS[0] if method == AUTO else method
    choice, reason, measured, chosen = _choose_planner(
        pre["planner"],
        tmp,
        cal_tokens,
        cal.windows,
        ev_tokens,
        ev.windows,
        ref,
        planner_method,
        max_drift_m,
        cores,
        engine,
        others,
    )
    shutil.copyfile(chosen, out / "planner.onnx")
    stage(
        "planner",
        f"{choice} ({reason}); measured "
        + ", ".join(f"{n} {m['p50_ms']:.2f} ms / {m['drift_mean_m']:.4f} m" for n, m in measured.items()),
    )

    def planner_on(e):  # as the runtime runs it: a bf16 planner in bf16 where the engine computes it
        return engines.for_graph(e, "bf16" if choice == "bf16" else "fp32")

    planner_engine = planner_on(engine) if engine is not None else None
    planners = {
        (engine or engines.reference(cores)).name: (
            engine,
            accuracy.session(out / "planner.onnx", cores, planner_engine),
        )
    }
    for other in others:
        planners[other.name] = (other, accuracy.session(out / "planner.onnx", cores, planner_on(other)))
    # --- encoder: static QDQ, U8 activations, S8 per-channel weights; the first calibration that passes ---
    search = _search_encoder(
        pre["encoder"], out / "encoder.onnx", tmp, cal, ev, ref, planners, method, max_drift_m, cores, stage
    )
    # --- accuracy against the fp32 bundle on held-out scenes ------------------------------------
    int8_paths = {"encoder": out / "encoder.onnx", "planner": out / "planner.onnx"}
    report = accuracy.evaluate(
        {r: fp32_dir / f"{r}.onnx" for r in ("encoder", "planner")}, int8_paths, ev, cores, engine, planner_engine
    )
    # frames spread over the held-out scenes: a scene's first frames can carry a tenth of the usual
    # token norm, and SQNR over those alone reads ~20 dB lower than over the whole set
    spread = np.linspace(0, len(ev.rasters) - 1, min(WORST_TENSOR_FRAMES, len(ev.rasters))).round().astype(int)
    worst = accuracy.worst_tensors(pre["encoder"], out / "encoder.onnx", RasterReader(ev.rasters[spread]))
    # --- speed, side by side on the user's cores -------------------------------------------------
    enc = {
        "fp32": accuracy.session(fp32_dir / "encoder.onnx", cores, engine),
        "int8": accuracy.session(out / "encoder.onnx", cores, engine),
    }
    bev = {"bev": ev.rasters[:1]}
    with pinned(cores) as used:
        enc_times = interleaved({n: partial(s.run, None, bev) for n, s in enc.items()}, SPEED_REPS)
    speed = {
        "cores": used,
        "reps": SPEED_REPS,
        "engine": report["engine"],
        "encoder_fp32_p50_ms": _median_ms(enc_times["fp32"]),
        "encoder_int8_p50_ms": _median_ms(enc_times["int8"]),
        "planner_fp32_p50_ms": measured["fp32"]["p50_ms"],
        # bf16 measured on another engine: this one runs the graph in fp32
        "planner_chosen_p50_ms": measured["fp32" if "engine" in measured[choice] else choice]["p50_ms"],
    }
    speed["encoder_speedup"] = speed["encoder_fp32_p50_ms"] / speed["encoder_int8_p50_ms"]
    speed["tick_p50_ms"] = speed["encoder_int8_p50_ms"] + speed["planner_chosen_p50_ms"]  # the runtime's budget line
    cpu_flags = _cpu_flags()
    speed["cpu_int8_support"] = {"avx512_vnni": "avx512_vnni" in cpu_flags, "amx_int8": "amx_int8" in cpu_flags}
    if speed["encoder_speedup"] < 1.0:
        speed["note"] = "int8 is NOT faster than fp32 on this CPU" + (
            "" if cpu_flags & {"avx512_vnni", "avx_vnni"} else " (no VNNI: int8 GEMM has no fast path here)"
        )
    elif speed["encoder_speedup"] < 1.8:
        speed["note"] = f"int8 encoder is {speed['encoder_speedup']:.2f}x faster, short of the 1.8x aim"
    stage(
        "speed",
        f"encoder fp32 {speed['encoder_fp32_p50_ms']:.2f} ms vs int8 {speed['encoder_int8_p50_ms']:.2f} ms "
        f"= {speed['encoder_speedup']:.2f}x on {len(used)} core(s)"
        + (f" ({speed['note']})" if "note" in speed else ""),
    )
    return {
        "split": split,
        "calibration": {
            "source": split["source"],
            "frames": int(len(cal.rasters)),
            "windows": int(len(cal.windows)),
            "planner_method": planner_method,
            **search,
        },
        "choices": {
            "encoder": {
                "format": "QDQ static",
                "activations": "QUInt8",
                "weights": "QInt8 per-channel",
                "float_nodes": search["float_nodes"],
                "reason": "the encoder is ~90% of the MACs; int8 conv is the point of --int8",
            },
            "planner": {"choice": choice, "reason": reason, "measured": measured},
        },
        "accuracy": report,
        "worst_tensors": worst,
        "speed": speed,
    }


def _choose_planner(
    pre, tmp, cal_tokens, cal_windows, ev_tokens, ev_windows, ref, method, max_drift_m, cores, engine, others
):
    """fp32, dynamic or static int8 (or bf16 on OpenVINO), measured: the fastest that is at least
    PLANNER_MIN_GAIN faster than fp32 within PLANNER_DRIFT_SHARE of the budget. bf16 is measured on
    the first of `engine` and `others` that computes it (tiwm.engine.computes_bf16), against fp32 on
    that same engine. Returns (choice, reason, measured, path of the chosen graph)."""
    candidates = {"fp32": pre, "dynamic": tmp / "planner.dynamic.onnx", "static": tmp / "planner.static.onnx"}
    quantize_dynamic(
        str(pre), str(candidates["dynamic"]), op_types_to_quantize=["MatMul", "Gemm"], weight_type=QuantType.QInt8
    )
    with _progress("calibrating planner", len(cal_windows)) as bar:
        _static(
            pre,
            candidates["static"],
            TokenReader(cal_tokens, cal_windows, bar.update),
            method,
            op_types=["MatMul", "Gemm"],
        )
    feed = {"tokens": ev_tokens[ev_windows[0]][None]}
    sessions = {name: accuracy.session(p, cores, engine) for name, p in candidates.items()}
    groups = [{n: partial(s.run, None, feed) for n, s in sessions.items()}]  # each timed interleaved
    bf16_on = next((e for e in (engine, *others) if e is not None and engines.computes_bf16(e)), None)
    if bf16_on is not None:  # the fp32 graph computed in bf16 (AMX, AVX512-BF16): measured too
        sessions["bf16"] = accuracy.session(pre, cores, dataclasses.replace(bf16_on, precision="bf16"))
        candidates["bf16"] = pre
        bf16_run = partial(sessions["bf16"].run, None, feed)
        if bf16_on is engine:
            groups[0]["bf16"] = bf16_run
        else:  # against fp32 on its own engine, apart from the other engine's pools
            fp32_there = accuracy.session(pre, cores, bf16_on)
            groups.append({"bf16": bf16_run, BF16_BASELINE: partial(fp32_there.run, None, feed)})
    with pinned(cores):
        times = {n: t for group in groups for n, t in interleaved(group, SPEED_REPS).items()}
    measured = {}
    for name, sess in sessions.items():
        d = accuracy.drift(ref, accuracy.plan_all(sess, ev_tokens, ev_windows))
        measured[name] = {
            "p50_ms": _median_ms(times[name]),
            "drift_mean_m": d["all_points"]["mean"],
            "drift_max_m": d["all_points"]["max"],
        }
    if BF16_BASELINE in times:
        measured["bf16"] |= {"engine": bf16_on.name, "fp32_p50_ms": _median_ms(times[BF16_BASELINE])}
    choice, reason = "fp32", "no quantized or bf16 planner was both faster and within its drift share"
    for name in sorted((n for n in measured if n != "fp32"), key=lambda n: measured[n]["p50_ms"]):
        m = measured[name]
        fp32_ms = m.get("fp32_p50_ms", measured["fp32"]["p50_ms"])
        if fp32_ms / m["p50_ms"] >= PLANNER_MIN_GAIN and m["drift_mean_m"] <= PLANNER_DRIFT_SHARE * max_drift_m:
            choice = name
            reason = (
                f"{name}: {fp32_ms / m['p50_ms']:.2f}x faster than fp32"
                + (f" on {m['engine']}" if "engine" in m else "")
                + f", planner-only drift {m['drift_mean_m']:.4f} m <= {PLANNER_DRIFT_SHARE:.0%} of the "
                f"{max_drift_m} m budget"
            )
            break
    return choice, reason, measured, candidates[choice]


def _search_encoder(pre, dst, tmp, cal: FrameSet, ev: FrameSet, ref, planners: dict, method, max_drift_m, cores, stage):
    """Quantize the encoder into `dst` with the first calibration whose end-to-end drift passes the
    gate on every engine of `planners` ({name: (engine, its planner session)}; the worst engine's drift
    is the one gated): `method` alone, or under AUTO the SEARCH_METHODS in turn, then the best of them
    with the most sensitive nodes (measured on calibration frames) kept in float. Where none passes,
    the one with the least drift is kept and the gate fails on it. Returns the manifest's record."""
    attempts: list[dict] = []

    def attempt(calib: str, float_nodes=()) -> bool:
        path = tmp / f"encoder.try{len(attempts)}.onnx"
        label = calib + (f" + {len(float_nodes)} nodes in float" if float_nodes else "")
        with _progress(f"calibrating encoder ({label})", len(cal.rasters)) as bar:
            _static(pre, path, RasterReader(cal.rasters, bar.update), calib, float_nodes=float_nodes)
        by_engine = {}
        for name, (engine, planner) in planners.items():
            tokens = accuracy.encode_all(accuracy.session(path, cores, engine), ev.rasters)
            by_engine[name] = accuracy.drift(ref, accuracy.plan_all(planner, tokens, ev.windows))["all_points"]["mean"]
        drift = max(by_engine.values())
        attempts.append(
            {
                "method": calib,
                "float_nodes": list(float_nodes),
                "drift_mean_m": drift,
                "drift_by_engine_m": by_engine,
                "passed": drift <= max_drift_m,
            }
        )
        on = "" if len(by_engine) == 1 else " (" + ", ".join(f"{n} {d:.4f} m" for n, d in by_engine.items()) + ")"
        verdict = "<=" if drift <= max_drift_m else ">"
        stage("encoder", f"static QDQ int8, {label}: drift {drift:.4f} m {verdict} {max_drift_m} m{on}")
        return drift <= max_drift_m

    methods = SEARCH_METHODS if method == AUTO else (method,)
    if not any(attempt(m) for m in methods) and method == AUTO:
        best = min(range(len(attempts)), key=lambda i: attempts[i]["drift_mean_m"])
        ranked = sensitive_nodes(pre, tmp / f"encoder.try{best}.onnx", cal.rasters)
        any(attempt(attempts[best]["method"], ranked[:n]) for n in FLOAT_NODE_STEPS if n <= len(ranked))
    passing = [i for i, a in enumerate(attempts) if a["passed"]]
    kept = passing[0] if passing else min(range(len(attempts)), key=lambda i: attempts[i]["drift_mean_m"])
    shutil.copyfile(tmp / f"encoder.try{kept}.onnx", dst)
    a = attempts[kept]
    label = a["method"] + (f" with {len(a['float_nodes'])} nodes in float" if a["float_nodes"] else "")
    if method != AUTO:
        reason = f"{label}, as asked (--calib-method {method})"
    elif passing:
        reason = f"{label}: the first of the search that passes the {max_drift_m} m gate" + (
            "" if kept == 0 else " (" + "; ".join(_attempt_line(t, max_drift_m) for t in attempts[:kept]) + ")"
        )
    else:
        reason = f"{label}: the least drift of {len(attempts)} configurations tried, none within {max_drift_m} m"
    stage("calibration", reason)
    return {
        "method": a["method"],
        "float_nodes": a["float_nodes"],
        "searched": method == AUTO,
        "drift_by_engine_m": a["drift_by_engine_m"],
        "reason": reason,
        "attempts": attempts,
    }


def _attempt_line(a: dict, max_drift_m: float) -> str:
    nodes = f" + {len(a['float_nodes'])} float nodes" if a["float_nodes"] else ""
    return f"{a['method']}{nodes} drifts {a['drift_mean_m']:.4f} m > {max_drift_m} m"


def sensitive_nodes(float_model: Path, qdq_model: Path, rasters: np.ndarray) -> list[str]:
    """The encoder's quantized nodes (Conv, MatMul, Gemm), worst first by the SQNR of their output
    between the float and the QDQ graph (qdq_loss_debug), on frames spread over the calibration set."""
    import onnx

    producers = {
        out: node.name
        for node in onnx.load(str(float_model), load_external_data=False).graph.node
        if node.op_type in SENSITIVE_OPS
        for out in node.output
    }
    spread = np.linspace(0, len(rasters) - 1, min(WORST_TENSOR_FRAMES, len(rasters))).round().astype(int)
    rows = accuracy.worst_tensors(float_model, qdq_model, RasterReader(rasters[spread]), top=None)
    return [producers[r["tensor"]] for r in rows if r["tensor"] in producers]


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def gate(report: dict, max_drift_m: float) -> tuple[bool, str]:
    """Pass when the mean displacement over all points is within the budget."""
    # the worst engine that may run it (the report's own figure is its first engine's)
    mean = max(
        report["accuracy"]["trajectory_drift_m"]["all_points"]["mean"],
        *report["calibration"]["drift_by_engine_m"].values(),
    )
    if mean <= max_drift_m:
        return True, f"drift {mean:.4f} m <= {max_drift_m} m"
    tried = report["calibration"]["attempts"]
    hint = (
        f"Hint: the search tried {len(tried)} calibrations; try more calibration scenes"
        if report["calibration"]["searched"]
        else "Hint: drop --calib-method to search the calibrations, try more calibration scenes"
    )
    return False, (
        f"int8 trajectory drift {mean:.4f} m (mean over all points) exceeds --max-drift-m {max_drift_m}. {hint} "
        "(--calibration synthetic:64 or a recording of your own traffic), or --allow-drift to accept it"
    )
