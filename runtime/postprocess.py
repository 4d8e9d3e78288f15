"""Post-processing of a planned trajectory: outlier filtering and heading by a median method
(the paper keeps post-processing to these two for a downstream LQR), and no step backwards: TIWM
plans forward motion only, so near standstill the model's centimetre noise must not become a
reversing path or a flipped heading. A non-finite output is refused here.

The loop runs it in two halves around the plan check (tiwm.safety.plan_check): `filter_plan`
before, so that the check judges the model's own steps (a backward one included), and
`forward_path` after, on the points that go out."""

from __future__ import annotations

import math

import numpy as np

from tiwm.errors import TiwmError

WINDOW = 5  # points (0.5 s at 0.1 s) for the median filters
OUTLIER_M = 1.0  # a point this far from its median-filtered position is replaced
MIN_STEP_M = 0.05  # shorter steps have no usable direction (the model's noise near standstill is a few
#                   centimetres): hold the heading of the last longer one
MAX_CURVATURE_PER_M = 0.25  # the direction of travel turns no faster than the tightest turn a car makes
#                            (about 4 m radius at the rear axle), whatever a noisy short step says


class InvalidPlan(TiwmError, ValueError):
    """A model output that cannot be sent at all (NaN or Inf)."""


def _median_filter(values: np.ndarray, window: int) -> np.ndarray:
    pad = window // 2
    padded = np.concatenate([np.repeat(values[:1], pad, axis=0), values, np.repeat(values[-1:], pad, axis=0)])
    stacked = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)
    if window % 2 and np.isfinite(values).all():  # each sorted window's middle: np.median's value, faster
        return np.sort(stacked, axis=-1)[..., pad]
    return np.median(stacked, axis=-1)


def validate(points: np.ndarray) -> None:
    if not np.isfinite(points).all():
        raise InvalidPlan("trajectory has NaN or Inf")


def filter_outliers(points: np.ndarray) -> tuple[np.ndarray, int]:
    """Replace points far from the median-filtered path; returns (points, replaced count)."""
    smooth = _median_filter(points, WINDOW)
    bad = np.linalg.norm(points - smooth, axis=1) > OUTLIER_M
    if not bad.any():
        return points, 0
    out = points.copy()
    out[bad] = smooth[bad]
    return out, int(bad.sum())


def forward_path(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The path as a forward-only vehicle drives it. Its direction of travel starts at the ego's
    heading and turns with each step of at least MIN_STEP_M, by no more than MAX_CURVATURE_PER_M times
    the step's length; a point that steps backwards along it is held at the point before (the vehicle
    waits rather than reverses). Returns (points, the direction of travel at each point in radians,
    unwrapped, held count)."""
    xy = points.tolist()  # 80 points: plain floats are several times faster than numpy scalars here
    direction = [0.0] * len(xy)
    px = py = heading = 0.0
    held = 0
    for i, (x, y) in enumerate(xy):
        dx, dy = x - px, y - py
        if dx * math.cos(heading) + dy * math.sin(heading) < 0:
            xy[i] = [px, py]
            held += 1
        else:
            length = math.hypot(dx, dy)
            if length >= MIN_STEP_M:
                turn = (math.atan2(dy, dx) - heading + math.pi) % (2 * math.pi) - math.pi
                limit = MAX_CURVATURE_PER_M * length
                heading += min(max(turn, -limit), limit)
            px, py = x, y
        direction[i] = heading
    out = np.array(xy, points.dtype).reshape(points.shape)
    return out, np.array(direction), held


def headings(points: np.ndarray) -> np.ndarray:
    """Heading per point: the median, over a window, of the direction of travel (forward_path)."""
    return _median_filter(forward_path(points)[1], WINDOW)


def filter_plan(points: np.ndarray) -> tuple[np.ndarray, int]:
    """The model's points, refused when not finite, outliers replaced: what the plan check judges."""
    pts = np.asarray(points, np.float64)
    validate(pts)
    return filter_outliers(pts)


def forward(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points that go out, and their headings: the forward path, headings its median direction."""
    pts, direction, _ = forward_path(points)
    return pts, _median_filter(direction, WINDOW)


def postprocess(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Both halves: (points sent, headings, outliers replaced)."""
    pts, replaced = filter_plan(points)
    return (*forward(pts), replaced)
