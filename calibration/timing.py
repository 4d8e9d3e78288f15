"""Side-by-side timing: variants interleaved A B C, B C A, C A B ... so that drift on a shared machine
hits them all alike, and each follows every other equally often (a variant's caches are colder after
a bigger one); a warm-up is discarded. Used by the int8 speed check and the benchmark."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable


@contextlib.contextmanager
def pinned(cores: int):
    """Run on the first `cores` CPUs this process may use (restored afterwards)."""
    before = os.sched_getaffinity(0)
    chosen = sorted(before)[:cores]
    os.sched_setaffinity(0, chosen)
    try:
        yield chosen
    finally:
        os.sched_setaffinity(0, before)


def interleaved(
    variants: dict[str, Callable[[], object]], reps: int, warmup: int = 3, progress=None
) -> dict[str, list[float]]:
    """Milliseconds per call for each variant, measured in rounds that run every variant once, each
    round starting one variant later than the last."""
    for _ in range(warmup):
        for fn in variants.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in variants}
    order = list(variants.items())
    for r in range(reps):
        for name, fn in order[r % len(order) :] + order[: r % len(order)]:
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
        if progress:
            progress(1)
    return times
