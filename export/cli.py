"""tiwm-export: trace TIWM to a verified ONNX bundle (encoder, planner, full + manifest.json)."""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import sys
import time
from pathlib import Path

from tiwm.errors import boundary
from tiwm.io.bundle.manifest import BUNDLE_FORMAT, BUNDLE_FORMAT_VERSION, GRAPHS, sha256_file, write_manifest
from tiwm.io.bundle.spec import DEFAULT_PRESET, PRESETS, preset

VERIFY_SEEDS = (9001, 9002)  # scene seeds for parity rasters, apart from calibration/eval seeds
VERIFY_LENGTH = 6


class Stages:
    """One line per stage with its wall time."""

    def __init__(self, stream=sys.stdout):
        self.stream, self.t0 = stream, time.perf_counter()

    def __call__(self, name: str, detail: str = "") -> None:
        now = time.perf_counter()
        print(f"[{now - self.t0:7.2f}s] {name}{': ' + detail if detail else ''}", file=self.stream, flush=True)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tiwm-export", description="Trace a TIWM checkpoint to an ONNX model bundle and verify it against torch."
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        help="a tiwm-checkpoint/1 torch file; default: the embedded "
        "demo model if installed, else a seeded random initialization (loudly flagged)",
    )
    p.add_argument("--random-init", action="store_true", help="ignore the embedded model; export seeded random weights")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initialization (default 0)")
    p.add_argument(
        "--spec",
        choices=sorted(PRESETS),
        default=None,
        help=f"I/O spec preset; default: the checkpoint's, or {DEFAULT_PRESET!r}",
    )
    p.add_argument("--out", type=Path, default=Path("build/tiwm"), help="bundle directory (default build/tiwm)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument(
        "--sign-key",
        type=Path,
        help="Ed25519 private key (PEM): sign every bundle written (manifest.json.sig; see tiwm-sign)",
    )
    q = p.add_argument_group("int8")
    q.add_argument(
        "--int8",
        action="store_true",
        help="quantize to INT8: static QDQ encoder, a measured planner "
        "choice, accuracy against fp32 on held-out scenes (the fp32 reference goes to OUT/fp32)",
    )
    q.add_argument(
        "--calibration",
        default=None,
        metavar="synthetic:N|FILE",
        help="calibration scenes: N synthetic scene sequences or a tiwm-record file (default synthetic:24)",
    )
    q.add_argument(
        "--calib-method",
        choices=("auto", "minmax", "percentile", "entropy"),
        default="auto",
        help="activation range calibration; auto (the default) takes the first that passes the drift gate: "
        "minmax, percentile, entropy, then the best of them with the most sensitive encoder nodes in float",
    )
    q.add_argument(
        "--max-drift-m",
        type=float,
        default=None,
        help="fail when the int8 trajectory drifts more than this from fp32 (mean over all points; default 0.1 m)",
    )
    q.add_argument("--allow-drift", action="store_true", help="keep a bundle that fails the drift gate (recorded)")
    q.add_argument(
        "--eval-scenes",
        type=int,
        default=12,
        help="held-out synthetic scene sequences for the accuracy report (default 12; recordings use their last 30%%)",
    )
    q.add_argument("--cores", type=int, default=2, help="cores for the fp32/int8 speed check (default 2)")
    from tiwm.engine import add_engine_args

    add_engine_args(p, tuning=False)  # the engine that will run the bundle: the drift gate and speed measure it
    return p


@boundary("tiwm-export")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.int8 and (args.calibration or args.max_drift_m is not None or args.allow_drift):
        parser.error("--calibration, --max-drift-m and --allow-drift need --int8")
    return _export(args)


def _export(args) -> int:
    stage = Stages()
    import numpy as np
    import onnx
    import onnxruntime
    import torch

    from tiwm.world.dataset import synthetic_sequences

    from . import onnx_export
    from .checkpoint import load_checkpoint
    from .model import TIWM, count_parameters
    from .weights import embedded_checkpoint

    checkpoint = args.checkpoint
    if checkpoint is None and not args.random_init:
        checkpoint = embedded_checkpoint()
    if checkpoint is not None:
        model, meta = load_checkpoint(checkpoint, preset(args.spec) if args.spec else None)
        weights, ck_sha = f"checkpoint {Path(checkpoint).name}", sha256_file(checkpoint)
    else:
        torch.manual_seed(args.seed)
        model, meta = TIWM(preset(args.spec or DEFAULT_PRESET)).eval(), {}
        weights, ck_sha = f"random-init, seed {args.seed}", None
        print(
            "WARNING: no checkpoint: exporting RANDOM-INIT weights (seed "
            f"{args.seed}). Its plans are meaningless; pass --checkpoint for a trained model.",
            file=sys.stderr,
            flush=True,
        )
    spec = model.spec
    params = {
        "total": count_parameters(model),
        "encoder": count_parameters(model.encoder),
        "planner": count_parameters(model.planner),
    }
    stage(
        "model",
        f"TIWM {params['total'] / 1e6:.2f} M parameters (encoder {params['encoder'] / 1e6:.2f} M, "
        f"planner {params['planner'] / 1e6:.2f} M), spec {spec.preset!r}, weights: {weights}",
    )

    out: Path = args.out / "fp32" if args.int8 else args.out
    out.mkdir(parents=True, exist_ok=True)
    paths = onnx_export.export_graphs(model, out, args.opset)
    stage("trace", ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in paths.values()))
    onnx_export.check_graphs(paths)
    stage("onnx.checker", "3 graphs valid")

    seqs = synthetic_sequences(spec, list(VERIFY_SEEDS), VERIFY_LENGTH)
    bev, _, _ = seqs.windows(spec.history.frames)
    report = onnx_export.parity(model, paths, bev)
    stage(
        "parity",
        f"{report['samples']} synthetic 4-frame windows: tokens max |err| "
        f"{report['tokens_max_abs_err']:.2e}, trajectory {report['trajectory_max_abs_err']:.2e}, "
        f"full {report['full_trajectory_max_abs_err']:.2e} (tolerance {report['tolerance']:.0e})",
    )

    files = {}
    for role, path in paths.items():
        inputs, outputs = onnx_export.graph_io(path)
        files[path.name] = {
            "role": role,
            "sha256": sha256_file(path),
            "precision": "fp32",
            "opset": args.opset,
            "inputs": inputs,
            "outputs": outputs,
        }
    manifest = {
        "format": BUNDLE_FORMAT,
        "format_version": BUNDLE_FORMAT_VERSION,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "spec": spec.to_dict(),
        "model": {
            "architecture": "TIWM",
            "config": model.cfg.to_dict(),
            "parameters": params,
            "weights": weights,
            "checkpoint_sha256": ck_sha,
            "training": meta.get("training"),
            "evaluation": meta.get("evaluation"),
        },
        "files": files,
        "verification": {"inputs": f"synthetic scenes, seeds {list(VERIFY_SEEDS)}, rasterized by the spec", **report},
        "versions": {
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
    }
    write_manifest(out, manifest)
    _sign(args, out, stage)
    if not report["passed"]:
        print(
            f"tiwm-export: error: ONNX Runtime differs from torch by more than {report['tolerance']:.0e}; "
            f"the bundle in {out} is marked unverified",
            file=sys.stderr,
        )
        return 1
    if args.int8:
        return _int8(args, out, manifest, stage, random_init=ck_sha is None)
    stage("done", f"bundle {out} ({', '.join(GRAPHS[r][0] for r in GRAPHS)}, manifest.json)")
    return 0


def _sign(args, out: Path, stage) -> None:
    if args.sign_key:
        from tiwm.io.bundle.signing import sign_bundle

        stage("sign", f"{sign_bundle(out, args.sign_key)} (Ed25519 over manifest.json)")


def _int8(args, fp32_dir: Path, fp32_manifest: dict, stage, random_init: bool) -> int:
    import json
    import shutil

    from tiwm.calibration.accuracy import format_report

    from . import int8, onnx_export

    out: Path = args.out
    spec = preset(fp32_manifest["spec"]["preset"])
    max_drift = args.max_drift_m if args.max_drift_m is not None else int8.DEFAULT_MAX_DRIFT_M
    from tiwm.engine import candidates, config_from_args

    engine, *others = candidates(config_from_args(args, threads=args.cores))
    stage(
        "engine", engine.describe() + "".join(f"; the gate also measures {o.name}, which auto may pick" for o in others)
    )
    q = int8.quantize(
        fp32_dir,
        out,
        spec,
        args.calibration or int8.DEFAULT_CALIBRATION,
        args.calib_method,
        max_drift,
        args.cores,
        stage,
        args.eval_scenes,
        engine,
        others,
    )
    shutil.copyfile(fp32_dir / "full.onnx", out / "full.onnx")  # the monolithic fp32 graph, for comparison
    passed, verdict = int8.gate(q, max_drift)
    q["gate"] = {
        "max_drift_m": max_drift,
        "metric": "mean displacement over all 80 points vs fp32",
        "passed": passed,
        "allowed_anyway": bool(args.allow_drift and not passed),
        "verdict": verdict,
    }
    if random_init:
        q["note"] = (
            "RANDOM-INIT weights: these drift figures describe an untrained network whose trajectories "
            "are near zero; they do not describe a trained model"
        )
    print(format_report(q), flush=True)
    if "note" in q:
        print(f"NOTE: {q['note']}", flush=True)
    planner_precision = {"fp32": "fp32", "dynamic": "int8-dynamic", "static": "int8", "bf16": "bf16"}[
        q["choices"]["planner"]["choice"]
    ]
    files = {}
    for role, precision in (("encoder", "int8"), ("planner", planner_precision), ("full", "fp32")):
        name = GRAPHS[role][0]
        inputs, outputs = onnx_export.graph_io(out / name)
        files[name] = {
            "role": role,
            "sha256": sha256_file(out / name),
            "precision": precision,
            "opset": fp32_manifest["files"][name]["opset"],
            "inputs": inputs,
            "outputs": outputs,
        }
    manifest = {
        **fp32_manifest,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "files": files,
        "quantization": q,
        "reference": {"bundle": "fp32", "manifest_sha256": sha256_file(fp32_dir / "manifest.json")},
    }
    if not passed and not args.allow_drift:
        (out / "int8_report.json").write_text(json.dumps(q, indent=2))
        (out / "manifest.json").unlink(missing_ok=True)
        print(
            f"tiwm-export: error: {verdict}. No manifest was written, so {out} is not a loadable bundle; "
            f"the report is in {out / 'int8_report.json'}",
            file=sys.stderr,
        )
        return 1
    write_manifest(out, manifest)
    _sign(args, out, stage)
    stage(
        "done",
        f"int8 bundle {out} ({verdict}{'; ALLOWED by --allow-drift' if not passed else ''}), "
        f"fp32 reference in {fp32_dir}",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
