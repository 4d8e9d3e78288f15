"""The token ring: the newest frames' tokens keyed by capture time.

Each frame is encoded once, when it is newest; a plan takes the strided history
t, t - stride, ..., t - (F-1)*stride from the ring, each within the spec's tolerance.
At 2 Hz the ring holds exactly F frames; faster streams keep enough frames to span the
history (plus one period of slack).
"""

from __future__ import annotations

import math

import numpy as np


class TokenRing:
    def __init__(self, frames: int, stride_s: float, tolerance_s: float, tokens: int, dim: int, max_rate_hz: float):
        self.frames, self.stride_ns, self.tol_ns = frames, int(stride_s * 1e9), int(tolerance_s * 1e9)
        self.capacity = max(frames, math.ceil((frames - 1) * stride_s * max_rate_hz) + 2)
        self.tokens = np.zeros((self.capacity, tokens, dim), np.float32)
        self.times = np.full(self.capacity, -1, np.int64)  # capture time per slot, -1 = empty
        self.seqs = np.full(self.capacity, -1, np.int64)
        self._next = 0
        self._out = np.zeros((frames, tokens, dim), np.float32)

    def push(self, capture_time_ns: int, seq: int, tokens: np.ndarray) -> None:
        i = self._next
        self.tokens[i] = tokens
        self.times[i], self.seqs[i] = capture_time_ns, seq
        self._next = (i + 1) % self.capacity

    def clear(self) -> None:
        self.times[:] = -1
        self.seqs[:] = -1

    def span_s(self) -> float:
        valid = self.times[self.times >= 0]
        return 0.0 if len(valid) < 2 else float(valid.max() - valid.min()) / 1e9

    def history(self, now_ns: int) -> tuple[np.ndarray | None, list[int]]:
        """([F, N, D] oldest first, their seqs) or (None, missing offsets) when a frame is absent."""
        seqs, missing = [], []
        valid = self.times >= 0
        for k in range(self.frames - 1, -1, -1):
            target = now_ns - k * self.stride_ns
            err = np.where(valid, np.abs(self.times - target), np.iinfo(np.int64).max)
            j = int(np.argmin(err))
            if err[j] > self.tol_ns:
                missing.append(k)
                continue
            self._out[self.frames - 1 - k] = self.tokens[j]
            seqs.append(int(self.seqs[j]))
        if missing:
            return None, missing
        return self._out, seqs
