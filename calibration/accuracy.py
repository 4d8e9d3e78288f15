"""Accuracy of an int8 bundle against its fp32 reference, on held-out scenes."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

from tiwm import engine as engines

from .data import FrameSet, RasterReader, TokenReader


def session(path: str | Path, threads: int = 2, engine: engines.Engine | None = None) -> ort.InferenceSession:
    """A session on `engine`; None is ONNX Runtime's CPU EP, the fp32 reference."""
    return engines.session(path, engine or engines.reference(threads))


def sqnr_db(reference: np.ndarray, test: np.ndarray) -> float:
    """20 log10(|ref| / |ref - test|), as onnxruntime's qdq_loss_debug computes it."""
    noise = float(np.linalg.norm(reference - test))
    signal = float(np.linalg.norm(reference))
    eps = float(np.finfo(np.float32).eps)
    return 20 * math.log10(max(signal, eps) / max(noise, eps))


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cosine similarity of each token vector (last axis)."""
    num = (a * b).sum(-1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return num / np.maximum(den, 1e-12)


def encode_all(sess: ort.InferenceSession, rasters: np.ndarray) -> np.ndarray:
    return np.stack([sess.run(None, {"bev": rasters[i : i + 1]})[0][0] for i in range(len(rasters))])


def plan_all(sess: ort.InferenceSession, tokens: np.ndarray, windows: np.ndarray) -> np.ndarray:
    return np.stack([sess.run(None, {"tokens": tokens[w][None]})[0][0] for w in windows])


def drift(reference: np.ndarray, test: np.ndarray) -> dict:
    """Displacement (m) between trajectories [W, P, 2]: at all points and at the final point."""
    d = np.linalg.norm(reference - test, axis=-1)
    final = d[:, -1]
    return {
        "all_points": {"mean": float(d.mean()), "p95": float(np.percentile(d, 95)), "max": float(d.max())},
        "final_point": {"mean": float(final.mean()), "p95": float(np.percentile(final, 95)), "max": float(final.max())},
    }


def worst_tensors(float_model: Path, qdq_model: Path, reader, top: int | None = 5) -> list[dict]:
    """Tensors with the lowest SQNR between the float and QDQ models (onnxruntime qdq_loss_debug);
    `top` None: every tensor, worst first."""
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations,
        compute_activation_error,
        create_activation_matching,
        modify_model_output_intermediate_tensors,
    )

    with tempfile.TemporaryDirectory() as tmp:
        aug_f, aug_q = Path(tmp) / "float.onnx", Path(tmp) / "qdq.onnx"
        modify_model_output_intermediate_tensors(str(float_model), str(aug_f))
        modify_model_output_intermediate_tensors(str(qdq_model), str(aug_q))
        reader.rewind()
        float_acts = collect_activations(str(aug_f), reader)
        reader.rewind()
        qdq_acts = collect_activations(str(aug_q), reader)
    errors = compute_activation_error(create_activation_matching(qdq_acts, float_acts))
    rows = [
        {"tensor": name, "sqnr_db": float(e["xmodel_err"]), "qdq_sqnr_db": float(e["qdq_err"])}
        for name, e in errors.items()
        if "xmodel_err" in e and math.isfinite(e["xmodel_err"])
    ]
    return sorted(rows, key=lambda r: r["sqnr_db"])[:top]


def evaluate(
    fp32: dict[str, Path],
    int8: dict[str, Path],
    ev: FrameSet,
    threads: int = 2,
    engine: engines.Engine | None = None,
    planner_engine: engines.Engine | None = None,
) -> dict:
    """The accuracy report: per-graph SQNR, token cosine, trajectory drift, on held-out frames; the
    fp32 graphs on the reference (ONNX Runtime's CPU EP), the others on `engine` (the one that will
    run; the planner on `planner_engine` where its precision differs)."""
    s = {k: session(v, threads) for k, v in fp32.items()}
    q = {k: session(v, threads, planner_engine or engine if k == "planner" else engine) for k, v in int8.items()}
    tok_f = encode_all(s["encoder"], ev.rasters)
    tok_q = encode_all(q["encoder"], ev.rasters)
    traj_f = plan_all(s["planner"], tok_f, ev.windows)
    traj_planner_only = plan_all(q["planner"], tok_f, ev.windows)
    traj_q = plan_all(q["planner"], tok_q, ev.windows)
    cos = cosine(tok_f, tok_q)
    return {
        "engine": (engine or engines.reference(threads)).describe(),
        "frames": int(len(ev.rasters)),
        "windows": int(len(ev.windows)),
        "sqnr_db": {
            "encoder_tokens": sqnr_db(tok_f, tok_q),
            "planner_trajectory": sqnr_db(traj_f, traj_planner_only),
            "end_to_end_trajectory": sqnr_db(traj_f, traj_q),
        },
        "token_cosine": {"mean": float(cos.mean()), "min": float(cos.min())},
        "trajectory_drift_m": drift(traj_f, traj_q),
        "trajectory_scale_m": {
            "mean_abs": float(np.abs(traj_f).mean()),
            "mean_final_distance": float(np.linalg.norm(traj_f[:, -1], axis=-1).mean()),
        },
    }


def readers(cal: FrameSet, tokens: np.ndarray):
    return RasterReader(cal.rasters), TokenReader(tokens, cal.windows)


def format_report(report: dict) -> str:
    """The accuracy report as a plain table."""
    a = report["accuracy"]
    d = a["trajectory_drift_m"]
    lines = [
        f"held-out: {a['frames']} frames, {a['windows']} 4-frame windows ({report['split']['evaluation_scenes']})",
        f"{'metric':<38}{'value':>12}",
        f"{'SQNR encoder tokens (dB)':<38}{a['sqnr_db']['encoder_tokens']:>12.2f}",
        f"{'SQNR planner trajectory (dB)':<38}{a['sqnr_db']['planner_trajectory']:>12.2f}",
        f"{'SQNR end-to-end trajectory (dB)':<38}{a['sqnr_db']['end_to_end_trajectory']:>12.2f}",
        f"{'token cosine mean / min':<38}{a['token_cosine']['mean']:>6.4f} / {a['token_cosine']['min']:.4f}",
        f"{'drift all points mean / p95 / max (m)':<38}{d['all_points']['mean']:>6.3f} / {d['all_points']['p95']:.3f}"
        f" / {d['all_points']['max']:.3f}",
        f"{'drift final point mean / p95 / max (m)':<38}{d['final_point']['mean']:>6.3f} / "
        f"{d['final_point']['p95']:.3f} / {d['final_point']['max']:.3f}",
    ]
    if report.get("worst_tensors"):
        lines.append("worst encoder tensors by SQNR (fp32 vs int8):")
        lines += [f"  {w['sqnr_db']:7.2f} dB  {w['tensor']}" for w in report["worst_tensors"]]
    return "\n".join(lines)
