"""Post-processing of a planned trajectory: outlier filtering and heading by a median method
(the paper keeps post-processing to these two for a downstream LQR). A non-finite output is
refused here; the plan's physics are judged afterwards by tiwm.safety.plan_check."""

from __future__ import annotations

import numpy as np

from tiwm.errors import TiwmError

WINDOW = 5  # points (0.5 s at 0.1 s) for the median filters
OUTLIER_M = 1.0  # a point this far from its median-filtered position is replaced
MIN_STEP_M = 0.02  # shorter steps have no usable direction: hold the previous heading


class InvalidPlan(TiwmError, ValueError):
    """A model output that cannot be sent at all (NaN or Inf)."""


def _median_filter(values: np.ndarray, window: int) -> np.ndarray:
    pad = window // 2
    padded = np.concatenate([np.repeat(values[:1], pad, axis=0), values, np.repeat(values[-1:], pad, axis=0)])
    stacked = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)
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


def headings(points: np.ndarray) -> np.ndarray:
    """Heading per point: the median of the segment directions in a window, unwrapped."""
    path = np.vstack([[0.0, 0.0], points])
    seg = np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    raw = np.arctan2(seg[:, 1], seg[:, 0])
    moving = length >= MIN_STEP_M
    # hold the last moving segment's heading where the vehicle barely moves (0 before any motion)
    last_moving = np.maximum.accumulate(np.where(moving, np.arange(len(raw)), -1))
    held = np.where(last_moving >= 0, raw[np.maximum(last_moving, 0)], 0.0)
    return _median_filter(np.unwrap(held), WINDOW)


def postprocess(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    pts = np.asarray(points, np.float64)
    validate(pts)
    pts, replaced = filter_outliers(pts)
    return pts, headings(pts), replaced
