"""tiwm-viz: a scene's raster layers with the planned and ground-truth trajectories and the 16
tokens' spatial attention maps (the paper's attention study), to PNG or an animated GIF."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from tiwm.errors import TiwmError, boundary
from tiwm.io.scene.picture import composite
from tiwm.io.scene.raster import ego_to_pixel
from tiwm.world.dataset import synthetic_sequences


def _draw(fig, spec, raster, planned, truth, attention, title):
    gs = fig.add_gridspec(4, 8, width_ratios=[1] * 8)
    ax = fig.add_subplot(gs[:, :4])
    ax.imshow(composite(raster, spec))
    for traj, colour, label in ((truth, "white", "ground truth"), (planned, "magenta", "TIWM plan")):
        if traj is not None:
            pix = ego_to_pixel(np.vstack([[0, 0], traj]), spec.raster)
            ax.plot(pix[:, 0], pix[:, 1], color=colour, lw=1.6, label=label)
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    ax.axis("off")
    for i in range(16):
        a = fig.add_subplot(gs[i // 4, 4 + i % 4])
        a.imshow(composite(raster, spec) * 0.5)
        att = attention[i]
        up = np.kron(att / max(att.max(), 1e-9), np.ones((32, 32)))[: raster.shape[1], : raster.shape[2]]
        a.imshow(up, cmap="inferno", alpha=0.6, extent=(0, raster.shape[2], raster.shape[1], 0))
        a.set_title(f"token {i}", fontsize=6)
        a.axis("off")


@boundary("tiwm-viz")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-viz",
        description="Render raster layers, plan, ground truth and token attention maps for synthetic scenes.",
    )
    p.add_argument("--checkpoint", type=Path, help="default: the embedded demo model")
    p.add_argument("--seed", type=int, default=2_000_000, help="scene seed (default: the first held-out seed)")
    p.add_argument("--frame", type=int, default=6, help="frame index of the scene (>= 3)")
    p.add_argument("--frames", type=int, default=1, help="render this many consecutive frames (> 1: animation)")
    p.add_argument("--out", type=Path, default=Path("build/viz.png"), help=".png, or .gif for an animation")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from tiwm.export.checkpoint import load_checkpoint
    from tiwm.export.weights import embedded_checkpoint

    ck = args.checkpoint or embedded_checkpoint()
    if ck is None:
        raise TiwmError("no --checkpoint and no embedded demo model")
    model, meta = load_checkpoint(ck)
    spec = model.spec
    first = max(args.frame, spec.history.frames - 1)
    seqs = synthetic_sequences(spec, [args.seed], first + args.frames)
    bev = torch.from_numpy(seqs.frames[0])
    with torch.no_grad():
        tokens, attn = model.encoder.forward_with_attention(bev)
        frames = []
        for k in range(first, first + args.frames):
            plan = model.planner(tokens[k - spec.history.frames + 1 : k + 1][None])[0].numpy()
            frames.append((seqs.frames[0, k], plan, seqs.futures[0, k], attn[k].numpy(), k))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    name = Path(ck).name
    if args.frames == 1 or args.out.suffix.lower() == ".png":
        raster, plan, truth, att, k = frames[0]
        fig = plt.figure(figsize=(12, 6))
        _draw(fig, spec, raster, plan, truth, att, f"{name}: seed {args.seed}, frame {k}")
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)
    else:
        from matplotlib.animation import FuncAnimation, PillowWriter

        fig = plt.figure(figsize=(12, 6))

        def update(i):
            fig.clear()
            raster, plan, truth, att, k = frames[i]
            _draw(fig, spec, raster, plan, truth, att, f"{name}: seed {args.seed}, frame {k}")

        FuncAnimation(fig, update, frames=len(frames)).save(args.out, writer=PillowWriter(fps=2))
    print(f"tiwm-viz: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
