"""Make the embedded demo checkpoint: fp16 weights, no optimizer state, with what it was trained
on, for how long, and its evaluation figures in the metadata (read by tiwm-export's manifest).

    python -m tiwm.export.embed --checkpoint build/train-demo/last.pt --evaluation eval.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from .checkpoint import load_checkpoint, save_checkpoint, training_record
from .weights import EMBEDDED

MAX_BYTES = 30 * 2**20


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tiwm.export.embed")
    p.add_argument("--checkpoint", type=Path, required=True, help="a tiwm-train checkpoint")
    p.add_argument("--evaluation", type=Path, required=True, help="tiwm-eval --json output for it")
    p.add_argument("--out", type=Path, default=EMBEDDED)
    args = p.parse_args(argv)
    model, meta = load_checkpoint(args.checkpoint)
    training = training_record(meta)
    evaluation = json.loads(args.evaluation.read_text())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(args.out, model, {"training": training, "evaluation": evaluation}, dtype=torch.float16)
    size = args.out.stat().st_size
    if size > MAX_BYTES:
        print(f"error: {args.out} is {size / 2**20:.1f} MiB, over the 30 MiB limit", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({size / 2**20:.1f} MiB, fp16)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
