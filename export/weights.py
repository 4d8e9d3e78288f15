"""The embedded demo checkpoint shipped inside the package (see README, 'Demo model')."""

from __future__ import annotations

from pathlib import Path

EMBEDDED = Path(__file__).with_name("weights") / "tiwm-demo.pt"


def embedded_checkpoint() -> Path | None:
    return EMBEDDED if EMBEDDED.is_file() else None
