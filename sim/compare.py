"""Paired comparisons of closed-loop runs (tiwm-sim --compare RUN_A RUN_B): the same scenarios under
two models, planners or settings, scenario by scenario, as a replacement rule needs them.

A side is a tiwm-sim --out directory, optionally narrowed to one configuration
(`out/sim:runtime classic NR`). Two whole directories pair within each configuration they share;
two configurations pair with each other. Either way a pair is one world and one ego start (seed,
start, mode, duration). Per pair group: the mean CLS of each side, the mean of the per-scenario
difference A - B with a paired bootstrap 95 % interval (the scenarios resampled, each keeping its
pair), wins and losses, and at-fault collisions and minimal-risk manoeuvres side by side. A side is
better only where the interval excludes 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tiwm.errors import TiwmError

from .results import configuration, finished_runs

BOOTSTRAP = 10_000
TIE = 1e-9


def load_side(spec: str) -> tuple[Path, str | None, list[dict]]:
    """DIR or DIR:CONFIGURATION -> (dir, configuration or None, its finished results)."""
    path, _, config = spec.partition(":") if not Path(spec).is_dir() else (spec, "", "")
    results = list(finished_runs(Path(path)).values())
    if not results:
        raise TiwmError(f"no finished closed-loop runs in {path} (tiwm-sim --out {path})")
    if config:
        known = sorted({configuration(r) for r in results})
        results = [r for r in results if configuration(r) == config]
        if not results:
            raise TiwmError(f"{path} has no configuration {config!r}; it has: {', '.join(known)}")
    return Path(path), config or None, results


def _pair_key(r: dict, with_configuration: bool) -> tuple:
    s = r["scenario"]
    world = (s["seed"], s["start"], s["reactive"], s["duration_s"])
    return (configuration(r), *world) if with_configuration else world


def paired(a: list[dict], b: list[dict], seed: int = 0) -> dict:
    """The paired statistics of two equally long lists of results, pair i being a[i] and b[i]."""
    sa, sb = np.array([r["score"] for r in a]), np.array([r["score"] for r in b])
    d = sa - sb
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (BOOTSTRAP, len(d)))].mean(axis=1)
    lo, hi = (float(v) for v in np.percentile(means, [2.5, 97.5]))
    at_fault = [sum(sum(c["at_fault"] for c in r["collisions"]) for r in side) for side in (a, b)]
    return {
        "pairs": len(d),
        "score_a": float(sa.mean()),
        "score_b": float(sb.mean()),
        "delta": float(d.mean()),
        "delta_ci95": [lo, hi],
        "bootstrap_share_above_0": float((means > 0).mean()),
        "a_better": int((d > TIE).sum()),
        "b_better": int((d < -TIE).sum()),
        "ties": int((np.abs(d) <= TIE).sum()),
        "at_fault_collisions": at_fault,
        "mrm_events": [sum(len(r["mrm"]) for r in side) for side in (a, b)],
        "verdict": "A better" if lo > 0 else "B better" if hi < 0 else "no difference shown (the interval holds 0)",
    }


def compare(spec_a: str, spec_b: str) -> dict:
    """Every pair group of two sides, by group name."""
    (_, ca, ra), (_, cb, rb) = load_side(spec_a), load_side(spec_b)
    with_configuration = ca is None and cb is None
    if (ca is None) != (cb is None):
        raise TiwmError("give both sides a configuration (DIR:CONFIGURATION), or neither")
    index_b = {_pair_key(r, with_configuration): r for r in rb}
    groups: dict[str, tuple[list, list]] = {}
    for r in sorted(ra, key=lambda r: r["name"]):
        other = index_b.get(_pair_key(r, with_configuration))
        if other is not None:
            name = configuration(r) if with_configuration else f"{ca} vs {cb}"
            ga, gb = groups.setdefault(name, ([], []))
            ga.append(r)
            gb.append(other)
    if not groups:
        raise TiwmError(f"{spec_a} and {spec_b} share no scenario (same seed, start, mode and duration)")
    return {name: paired(ga, gb) for name, (ga, gb) in sorted(groups.items())}


def markdown(groups: dict, spec_a: str, spec_b: str) -> str:
    lines = [
        f"A: {spec_a}  B: {spec_b}  (CLS x 100; delta = A - B, paired bootstrap 95 % interval)",
        "",
        "| pairs of | n | A | B | delta | 95 % CI | A better / B better / ties | at-fault collisions A, B | MRMs A, B |"
        " verdict |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, g in groups.items():
        lo, hi = g["delta_ci95"]
        lines.append(
            f"| {name} | {g['pairs']} | {g['score_a'] * 100:.1f} | {g['score_b'] * 100:.1f} | "
            f"**{g['delta'] * 100:+.1f}** | {lo * 100:+.1f} to {hi * 100:+.1f} | "
            f"{g['a_better']} / {g['b_better']} / {g['ties']} | {g['at_fault_collisions'][0]}, "
            f"{g['at_fault_collisions'][1]} | {g['mrm_events'][0]}, {g['mrm_events'][1]} | {g['verdict']} |"
        )
    return "\n".join(lines) + "\n"


def compare_main(spec_a: str, spec_b: str) -> int:
    print(markdown(compare(spec_a, spec_b), spec_a, spec_b), end="")
    return 0
