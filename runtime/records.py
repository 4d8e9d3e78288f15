"""Per-plan records (stamps and stage times) in a preallocated ring: constant memory however long
the runtime serves. A deque of dicts grew ~1 KB a plan (36 MB in an hour at 10 Hz)."""

from __future__ import annotations

import numpy as np


class PlanRecords:
    """The newest `capacity` plans' records; iterating yields dicts, oldest first."""

    def __init__(self, capacity: int, history_frames: int, stages: tuple[str, ...]):
        self.stages = stages
        self._rows = np.zeros(
            capacity,
            dtype=[
                ("plan_seq", "i8"),
                ("scene_seq", "i8"),
                ("latency_ms", "f8"),
                ("late", "?"),
                ("history_seqs", "i8", (history_frames,)),
                ("stages_ms", "f4", (len(stages),)),
            ],
        )
        self._rows["stages_ms"] = np.nan  # written once here, so every page is resident from the start
        self._next = 0  # plans recorded so far

    def append(self, plan_seq: int, scene_seq: int, latency_ms: float, late: bool, history_seqs, stages_ms: dict):
        row = self._rows[self._next % len(self._rows)]
        row["plan_seq"], row["scene_seq"], row["latency_ms"], row["late"] = plan_seq, scene_seq, latency_ms, late
        row["history_seqs"] = history_seqs
        row["stages_ms"] = [stages_ms.get(s, np.nan) for s in self.stages]
        self._next += 1

    def __len__(self) -> int:
        return min(self._next, len(self._rows))

    def __iter__(self):
        n, cap = len(self), len(self._rows)
        for i in range(self._next - n, self._next):
            r = self._rows[i % cap]
            yield {
                "plan_seq": int(r["plan_seq"]),
                "scene_seq": int(r["scene_seq"]),
                "latency_ms": float(r["latency_ms"]),
                "late": bool(r["late"]),
                "history_seqs": [int(x) for x in r["history_seqs"]],
                **{s: float(v) for s, v in zip(self.stages, r["stages_ms"]) if v == v},
            }
