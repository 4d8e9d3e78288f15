"""Recovery: the ego pushed off its lane centre, as a driving error would, then driven back by its rule
driver. Training windows of states the expert never visits (ChauffeurNet's perturbations), labelled
with a smooth return.

The push is a lateral offset from the lane centre, as a function of the arc length the ego travels,
so that its heading follows from the offset's slope and a standing car keeps its offset: it drifts
out to `lateral_m`, with `heading_rad` of heading error there, over `drift_m`, then its driver
returns to the centre over `return_m`; each phase is a minimum-jerk quintic. The speed is off by
`speed_mps` from the drift's start, and the driver's IDM corrects it. A frame inside the drift is
labelled with the return from its own state, never with the drift's continuation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LATERAL_M = (0.3, 1.2)  # the peak offset: within the lane's half width plus a little, recoverable
HEADING_RAD = (0.0, 0.08)  # the heading error at the peak, pointing further out (up to 4.6 degrees)
SPEED_MPS = (-2.0, 2.0)  # added to the ego's speed (never below 0)
START_S = (-2.0, 3.0)  # when the drift starts, after the sequence's first frame
DRIFT_M = (15.0, 30.0)  # so the drift's heading error stays under about 8.5 degrees
RETURN_M = (12.0, 30.0)
STREAM = 7  # the seed's own random stream for the push, apart from the world's


@dataclass(frozen=True)
class Recovery:
    lateral_m: float  # the offset at its peak, left positive
    heading_rad: float  # the heading error at the peak, the same side
    speed_mps: float  # added to the ego's speed when the drift starts
    start_s: float  # the drift's start, in seconds after the sequence's first frame
    drift_m: float  # the arc length it drifts over
    return_m: float  # and the arc length its driver returns over

    @classmethod
    def draw(cls, seed: int) -> Recovery:
        rng = np.random.default_rng((seed, STREAM))
        side = float(rng.choice([-1.0, 1.0]))
        return cls(
            lateral_m=side * float(rng.uniform(*LATERAL_M)),
            heading_rad=side * float(rng.uniform(*HEADING_RAD)),
            speed_mps=float(rng.uniform(*SPEED_MPS)),
            start_s=float(rng.uniform(*START_S)),
            drift_m=float(rng.uniform(*DRIFT_M)),
            return_m=float(rng.uniform(*RETURN_M)),
        )

    @property
    def _peak(self) -> tuple[float, float, float]:
        return self.lateral_m, math.tan(self.heading_rad), 0.0

    def state(self, ds: float) -> tuple[float, float, float]:
        """(offset, its slope, its second derivative) in arc length, `ds` past the drift's start."""
        if ds <= 0.0 or ds >= self.drift_m + self.return_m:
            return 0.0, 0.0, 0.0
        if ds < self.drift_m:
            return quintic((0.0, 0.0, 0.0), self._peak, self.drift_m, ds)
        return quintic(self._peak, (0.0, 0.0, 0.0), self.return_m, ds - self.drift_m)

    def drifting(self, ds: float) -> bool:
        return 0.0 < ds < self.drift_m

    def return_from(self, ds: float, ahead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The driver's return from its state at `ds`: (offsets, slopes) at arc lengths `ahead` past it."""
        start = self.state(ds)
        if not self.drifting(ds):  # on the way back already, or not pushed: the path it is on
            got = [self.state(ds + a) for a in ahead]
        else:
            got = [quintic(start, (0.0, 0.0, 0.0), self.return_m, a) for a in ahead]
        arr = np.array(got, float).reshape(-1, 3)
        return arr[:, 0], arr[:, 1]


def quintic(start: tuple[float, float, float], end: tuple[float, float, float], length: float, u: float):
    """The minimum-jerk quintic from `start` to `end` (value, slope, curvature) over `length`, at `u`
    (held at the end beyond it): (value, slope, second derivative)."""
    x0, v0, a0 = start
    x1, v1, a1 = end
    t = length
    c3, c4, c5 = np.linalg.solve(
        [[t**3, t**4, t**5], [3 * t**2, 4 * t**3, 5 * t**4], [6 * t, 12 * t**2, 20 * t**3]],
        [x1 - (x0 + v0 * t + a0 * t * t / 2), v1 - (v0 + a0 * t), a1 - a0],
    )
    if u >= t:
        return float(x1), float(v1), float(a1)
    u = max(u, 0.0)
    value = x0 + v0 * u + a0 * u * u / 2 + c3 * u**3 + c4 * u**4 + c5 * u**5
    slope = v0 + a0 * u + 3 * c3 * u**2 + 4 * c4 * u**3 + 5 * c5 * u**4
    second = a0 + 6 * c3 * u + 12 * c4 * u**2 + 20 * c5 * u**3
    return float(value), float(slope), float(second)
