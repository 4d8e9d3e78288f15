"""tiwm-eval: ADE and FDE over 8 s on held-out synthetic scenes, for a checkpoint or a bundle."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from tiwm.errors import boundary
from tiwm.io.bundle.spec import Spec
from tiwm.io.host.progress import Progress
from tiwm.world.dataset import synthetic_sequences

EVAL_SEEDS_FROM = 2_000_000  # disjoint from training (0..), validation (1e6..) and int8 (3e6.., 4e6..)
EVAL_FRAMES = 16
BOOTSTRAP_RESAMPLES = 2000
MOVING_MPS = 0.5  # ground-truth speed above which the ego counts as moving
HALTED_MPS = 0.3  # ... and below which it has come to a halt


def _metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    d = np.linalg.norm(pred - gt, axis=-1)  # [W, P]
    return {
        "ade_m": float(d.mean()),
        "fde_m": float(d[:, -1].mean()),
        "ade_p95_m": float(np.percentile(d.mean(axis=1), 95)),
        "fde_p95_m": float(np.percentile(d[:, -1], 95)),
        "windows": int(len(d)),
    }


def ade_ci95(pred: np.ndarray, gt: np.ndarray, scene: np.ndarray) -> tuple[float, float]:
    """95 % bootstrap interval of ADE, resampling whole scenes: a scene's windows are not independent."""
    ade = np.linalg.norm(pred - gt, axis=-1).mean(axis=1)  # [W]
    ids, scene = np.unique(scene, return_inverse=True)
    sums, counts = np.bincount(scene, ade, len(ids)), np.bincount(scene, minlength=len(ids))
    pick = np.random.default_rng(0).integers(len(ids), size=(BOOTSTRAP_RESAMPLES, len(ids)))
    lo, hi = np.percentile(sums[pick].sum(axis=1) / counts[pick].sum(axis=1), [2.5, 97.5])
    return float(lo), float(hi)


def situations(gt: np.ndarray, dt_s: float) -> dict[str, np.ndarray]:
    """Split windows by what the ego actually does over the horizon (from the ground-truth future)."""
    speed = np.linalg.norm(np.diff(gt, axis=1, prepend=np.zeros_like(gt[:, :1])), axis=-1) / dt_s  # [W, P]
    moving = speed[:, :5].mean(axis=1) >= MOVING_MPS
    halts = speed.min(axis=1) < HALTED_MPS
    return {"standing": ~moving, "stopping": moving & halts, "driving": moving & ~halts}


def _bundle_predictions(bundle_dir: Path, bev: np.ndarray, engine=None) -> np.ndarray:
    """Every window's plan from a bundle on `engine` (tiwm.engine.Engine; None: ONNX Runtime's CPU EP)."""
    from tiwm import engine as engines
    from tiwm.io.bundle.manifest import load_bundle

    b = load_bundle(bundle_dir)
    run_on = engine or engines.reference()
    enc = engines.session(b.path("encoder"), run_on, f"{b.short_hash}/encoder")
    plan = engines.session(b.path("planner"), run_on, f"{b.short_hash}/planner")
    out = []
    for seq in Progress(bev, desc="predicting"):  # [T, C, H, W]: encode each frame once, plan every window
        tokens = np.stack([enc.run(None, {"bev": seq[i : i + 1]})[0][0] for i in range(len(seq))])
        f = b.spec.history.frames
        out.append(
            np.stack(
                [plan.run(None, {"tokens": tokens[k - f + 1 : k + 1][None]})[0][0] for k in range(f - 1, len(seq))]
            )
        )
    return np.stack(out)


def reference_bundle(bundle_dir: Path) -> Path:
    """The fp32 bundle an int8 bundle was quantized from (its `reference`), or the bundle itself."""
    manifest = json.loads((Path(bundle_dir) / "manifest.json").read_text())
    ref = manifest.get("reference", {}).get("bundle")
    return Path(bundle_dir) / ref if ref else Path(bundle_dir)


def _checkpoint_predictions(path: Path, bev: np.ndarray) -> np.ndarray:
    import torch

    from tiwm.export.checkpoint import load_checkpoint
    from tiwm.train.train import windows_forward

    model, _ = load_checkpoint(path)
    with torch.no_grad():
        return np.stack(
            [
                windows_forward(model, torch.from_numpy(s[None]), model.spec.history.frames)[0].numpy()
                for s in Progress(bev, desc="predicting")
            ]
        )


def evaluate(spec: Spec, predict, scenes: int, seeds_from: int = EVAL_SEEDS_FROM, limits=None, reference=None) -> dict:
    """ADE/FDE of predict(frames) on held-out scenes; with reference(frames) (the ORT fp32 plans) also
    the drift from it in metres, as the int8 gate measures it."""
    with Progress(total=scenes, desc="rasterizing held-out scenes") as bar:
        seqs = synthetic_sequences(spec, list(range(seeds_from, seeds_from + scenes)), EVAL_FRAMES, progress=bar.update)
    f = spec.history.frames
    pred = predict(seqs.frames)  # [S, W, P, 2]
    assert seqs.poses is not None  # synthetic sequences carry their poses
    gate = _gate_report(pred, seqs.poses[:, f - 1 :], spec.trajectory.dt_s, limits)
    drift = None
    if reference is not None:
        d = np.linalg.norm(pred - reference(seqs.frames), axis=-1)
        drift = {
            "mean_m": float(d.mean()),
            "p95_m": float(np.percentile(d, 95)),
            "max_m": float(d.max()),
            "final_mean_m": float(d[..., -1].mean()),
        }
    gt, valid = seqs.futures[:, f - 1 :], seqs.valid[:, f - 1 :]
    pred, gt, scene = pred[valid], gt[valid], np.nonzero(valid)[0]
    result = _metrics(pred, gt)
    result["ade_ci95_m"] = ade_ci95(pred, gt, scene)
    result["by_situation"] = {
        name: _metrics(pred[m], gt[m]) if m.any() else {"windows": 0}
        for name, m in situations(gt, spec.trajectory.dt_s).items()
    }
    # the trivial baseline a planner must beat: stand still
    result["stand_still_ade_m"] = _metrics(np.zeros_like(gt), gt)["ade_m"]
    result["scenes"] = f"synthetic seeds {seeds_from}..{seeds_from + scenes - 1}, {EVAL_FRAMES} frames at 2 Hz"
    result["gate"] = gate
    if drift is not None:
        result["drift_vs_ort_fp32"] = drift
    return result


def _gate_report(plans: np.ndarray, poses: np.ndarray, dt: float, limits) -> dict:
    """The plan check and the command gate on every window's plan (classic CAN's resolution)."""
    from tiwm.io.can.protocol import Protocol
    from tiwm.safety.gate import Resolution
    from tiwm.safety.limits import load_limits
    from tiwm.safety.report import gate_report

    proto = Protocol(False)
    resolution = Resolution(**proto.control_resolution())
    return gate_report(plans.astype(np.float64), poses, dt, limits or load_limits(), resolution, proto.control_cycle_s)


@boundary("tiwm-eval")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tiwm-eval", description="ADE/FDE over 8 s on held-out synthetic scenes.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="a tiwm checkpoint (needs the export extra)")
    src.add_argument("--bundle", type=Path, help="a bundle directory (fp32 or int8)")
    p.add_argument(
        "--scenes",
        type=int,
        default=200,
        help="held-out scene sequences (default 200: with 24 the 95 %% interval spans 0.7 m)",
    )
    p.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    p.add_argument(
        "--vehicle-limits",
        type=Path,
        metavar="FILE",
        help="limits for the plan check and the command gate report (default: the packaged defaults)",
    )
    from tiwm.engine import add_engine_args

    add_engine_args(p)  # --bundle runs on the engine the runtime would use; the drift is against ORT fp32
    args = p.parse_args(argv)
    from tiwm.engine import config_from_args, resolve
    from tiwm.safety.limits import load_limits

    limits = load_limits(args.vehicle_limits)
    if args.bundle:
        from tiwm.io.bundle.manifest import load_bundle

        spec = load_bundle(args.bundle).spec
        engine = resolve(config_from_args(args))
        ref = reference_bundle(args.bundle)
        result = evaluate(
            spec,
            lambda bev: _bundle_predictions(args.bundle, bev, engine),
            args.scenes,
            limits=limits,
            reference=lambda bev: _bundle_predictions(ref, bev),
        )
        result["model"] = f"bundle {args.bundle}"
        result["engine"] = engine.describe()
    else:
        from tiwm.export.checkpoint import load_checkpoint

        spec = load_checkpoint(args.checkpoint)[0].spec
        result = evaluate(spec, lambda bev: _checkpoint_predictions(args.checkpoint, bev), args.scenes, limits=limits)
        result["model"] = f"checkpoint {args.checkpoint}"
    print(
        f"{'model':<10}{result['model']}"
        + (f" on {result['engine']}" if "engine" in result else "")
        + f"\n{'scenes':<10}{result['scenes']} ({result['windows']} windows)"
    )
    lo, hi = result["ade_ci95_m"]
    print(
        f"{'ADE':<10}{result['ade_m']:.3f} m (p95 {result['ade_p95_m']:.3f}; 95 % interval over scenes "
        f"{lo:.3f}..{hi:.3f})\n"
        f"{'FDE':<10}{result['fde_m']:.3f} m (p95 {result['fde_p95_m']:.3f})\n"
        f"{'baseline':<10}standing still: ADE {result['stand_still_ade_m']:.3f} m"
    )
    for name, m in result["by_situation"].items():  # where the error comes from
        line = f"ADE {m['ade_m']:.3f} m, FDE {m['fde_m']:.3f} m" if m["windows"] else "none"
        print(f"{name:<10}{line} ({m['windows']} windows)")
    if "drift_vs_ort_fp32" in result:
        d = result["drift_vs_ort_fp32"]
        print(
            f"{'drift':<10}{d['mean_m']:.3f} m mean over all points from ONNX Runtime fp32 (p95 {d['p95_m']:.3f}, "
            f"final point {d['final_mean_m']:.3f})"
        )
    g = result["gate"]
    print(
        f"{'check':<10}{g['plans_invalid']} of {g['plans']} plans fail the plan check "
        f"({100 * g['invalid_share']:.1f} %){': ' + json.dumps(g['failed_checks']) if g['failed_checks'] else ''}"
    )
    print(
        f"{'gate':<10}{g['control_targets_clamped']} of {g['control_targets']} control targets clamped "
        f"({100 * g['clamped_share']:.1f} %){': ' + json.dumps(g['clamps']) if g['clamps'] else ''}"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
