"""A training campaign in stretches (scripts/train-demo-v4): each stretch trains on from the last, and
its end is published into the repository, so that the next stretch resumes from a clone on any
machine (`tiwm-train --resume-from DIR/checkpoint.pt`):

- DIR/checkpoint.pt: the weights in fp16 with the step, the validation curve and the recipe; not the
  optimizer's moments (four times the weights' bytes), which the next stretch ramps in afresh;
- DIR/curve.json: the curve and one entry per stretch (when, steps, minutes, the machine).

    python -m tiwm.train.campaign publish --run build/train-v4 --to train/campaign-v4
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from datetime import UTC, datetime
from pathlib import Path

import torch

from tiwm.errors import TiwmError, boundary
from tiwm.export.checkpoint import load_checkpoint, save_checkpoint

CHECKPOINT, CURVE = "checkpoint.pt", "curve.json"


def machine() -> str:
    """The accelerator, else the CPU's model and the flags that decide its speed."""
    if torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} (CUDA {torch.version.cuda})"
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    model = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
    shown = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8") if f in flags]
    return f"{model or platform.machine()}, {torch.get_num_threads()} threads, flags {' '.join(shown) or 'none'}"


def stretch_start(stretches: list[dict], history: list[dict]) -> int:
    """The step this run went on from: the newest published stretch on its own curve. A stretch that
    went on from an earlier one than the last (a branch) starts there, not at the last's end. A stretch
    is on the curve when a point there has its step and its minutes: another branch may pass the step."""
    points = {(h["step"], round(h["minutes"], 1)) for h in history}
    return max((s["step"] for s in stretches if (s["step"], s["minutes_total"]) in points), default=0)


def publish(run: Path, to: Path, note: str = "") -> dict:
    """Write RUN/last.pt's stretch into TO (the two files above); returns the stretch's entry."""
    last = run / "last.pt"
    if not last.is_file():
        raise TiwmError(f"{last} does not exist: no stretch to publish (run tiwm-train --out {run} first)")
    model, meta = load_checkpoint(last)
    history = list(meta.get("history", []))
    kept = {"step": int(meta.get("step", 0)), "history": history, "training": meta.get("training", {})}
    to.mkdir(parents=True, exist_ok=True)
    tmp = to / (CHECKPOINT + ".tmp")
    save_checkpoint(tmp, model, kept, dtype=torch.float16)
    tmp.replace(to / CHECKPOINT)
    curve_path = to / CURVE
    curve = json.loads(curve_path.read_text()) if curve_path.is_file() else {"stretches": []}
    began = stretch_start(curve["stretches"], history)
    entry = {
        "ended": datetime.now(UTC).isoformat(timespec="seconds"),
        "steps_from": began,
        "step": kept["step"],
        "curve": [h for h in history if h["step"] > began],  # its own points: a later branch replaces "history"
        "minutes_total": round(history[-1]["minutes"], 1) if history else None,
        "machine": machine(),
        "note": note,
    }
    curve["stretches"].append(entry)
    curve["history"] = history
    curve_path.write_text(json.dumps(curve, indent=1) + "\n")
    return entry


@boundary("tiwm-campaign")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tiwm.train.campaign", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    pub = sub.add_parser("publish", help="write a run's last stretch into the campaign's folder")
    pub.add_argument("--run", type=Path, required=True, help="the tiwm-train run directory")
    pub.add_argument("--to", type=Path, required=True, help="the campaign's folder in the repository")
    pub.add_argument("--note", default="", help="one line kept with the stretch")
    args = p.parse_args(argv)
    entry = publish(args.run, args.to, args.note)
    print(
        f"tiwm-campaign: stretch {entry['steps_from']}..{entry['step']} published to {args.to / CHECKPOINT} "
        f"and {args.to / CURVE} ({entry['machine']}); commit them"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
