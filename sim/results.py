"""A run directory's results, as tiwm-sim writes them: each scenario's result.json, and the
configuration (planner, CAN set, mode, sweep case or fault) it is tabled under. The runner, the
report and the paired comparison all read runs through it."""

from __future__ import annotations

import json
from pathlib import Path


def configuration(r: dict) -> str:
    """What a result belongs to in the table: planner, CAN set, mode and any sweep case."""
    s = r["scenario"]
    parts = [s["planner"], "FD" if s["fd"] else "classic", "R" if s["reactive"] else "NR"]
    if s["extra_latency_s"]:
        parts.append(f"+{s['extra_latency_s'] * 1e3:.0f} ms")
    if s["slow_actuator"]:
        parts.append("slow actuator")
    if s["fault"]:
        parts.append(s["fault"])
    return " ".join(parts)


def finished_runs(out: Path) -> dict[str, dict]:
    """The finished runs in `out`, by name; a run that failed or never wrote its result is not kept."""
    kept = {}
    for path in out.glob("*/result.json"):
        try:
            r = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if "error" not in r and "name" in r:
            kept[r["name"]] = r
    return kept
