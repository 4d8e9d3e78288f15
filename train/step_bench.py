"""A fixed benchmark of training steps: each of tiwm.train.train's StepOptions switched on in turn, from
the same weights on the same batches, in ms per step and per window, with the losses checked to agree.

    python -m tiwm.train.step_bench [--steps 5] [--warmup 3] [--batch 4] [--out build/step-bench.json]

Each variant's steps are timed after its warm-up; the first variant's losses are the reference for the
others (bf16 autocast rounds differently in another memory layout: a few parts in a thousand).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from tiwm.export.model import TIWM, ModelConfig
from tiwm.io.bundle.spec import DEFAULT_PRESET, preset

from .train import SEQ_LEN, StepOptions, cpu_has_amx, load_or_make, make_batch, set_mmap, train_step

SEQUENCES = 8
SEED = 0
LOSS_AGREEMENT = 0.02  # relative: bf16 rounding in another layout, not another computation


def variants() -> list[tuple[str, StepOptions]]:
    """Cumulative, in the order the issue measured them."""
    base = StepOptions.baseline()
    steps = [("as before (NCHW)", base)]
    for label, field in (
        ("+ channels_last model and input", "channels_last"),
        ("+ fused AdamW", "fused_adamw"),
        ("+ mirror on uint8, scale in place", "mirror_uint8"),
        ("+ no mmap for large blocks (glibc)", "no_mmap"),
    ):
        base = replace(base, **{field: True})
        steps.append((label, base))
    return steps


def run_variant(opts: StepOptions, data, batches: list, warmup: int, autocast: bool) -> dict:
    set_mmap(not opts.no_mmap)
    torch.manual_seed(SEED)
    model = TIWM(preset(DEFAULT_PRESET), ModelConfig())
    if opts.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # torch's stubs omit it
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4, fused=opts.fused_adamw or None)
    frames = model.spec.history.frames
    times, losses = [], []
    for i, idx in enumerate(batches):
        gen = torch.Generator().manual_seed(SEED + i)
        t0 = time.perf_counter()
        batch = make_batch(data, idx, frames, True, gen, opts)
        loss = train_step(model, opt, batch, autocast)
        elapsed = time.perf_counter() - t0
        losses.append(float(loss))
        if i >= warmup:
            times.append(elapsed * 1e3)
    windows = len(batches[0]) * (SEQ_LEN - frames + 1)
    p50 = float(np.median(times))
    return {"options": asdict(opts), "ms_per_step": p50, "ms_per_window": p50 / windows, "losses": losses}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tiwm.train.step_bench", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=5, help="timed steps per variant (default 5)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first (default 3)")
    p.add_argument("--batch", type=int, default=4, help="sequences per step (default 4, as the v4 recipe)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    p.add_argument("--out", type=Path, default=Path("build/step-bench.json"))
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    autocast = cpu_has_amx()
    data = load_or_make(preset(DEFAULT_PRESET), list(range(SEQUENCES)), SEQ_LEN, None, "step-bench")  # uint8
    rng = np.random.default_rng(SEED)
    batches = [rng.choice(SEQUENCES, size=args.batch, replace=False) for _ in range(args.warmup + args.steps)]
    rows = []
    for label, opts in variants():
        r = run_variant(opts, data, batches, args.warmup, autocast)
        rows.append({"variant": label, **r})
        print(f"step_bench: {label:<40} {r['ms_per_step']:8.0f} ms/step", flush=True)
    ref = np.array(rows[0]["losses"])
    for r in rows:
        r["speedup"] = rows[0]["ms_per_step"] / r["ms_per_step"]
        r["loss_rel_diff_max"] = float(np.max(np.abs(np.array(r["losses"]) - ref) / np.abs(ref)))
        r["losses_agree"] = r["loss_rel_diff_max"] <= LOSS_AGREEMENT
    doc = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "bf16_autocast": autocast,
        "batch": args.batch,
        "warmup": args.warmup,
        "steps": args.steps,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    print("| change | ms/step | ms/window | speed-up | losses agree (max rel. diff) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['variant']} | {r['ms_per_step']:.0f} | {r['ms_per_window']:.1f} | {r['speedup']:.2f}x | "
            f"{'yes' if r['losses_agree'] else 'NO'} ({r['loss_rel_diff_max']:.4f}) |"
        )
    return 0 if all(r["losses_agree"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
