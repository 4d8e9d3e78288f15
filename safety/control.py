"""Trajectory math shared by the sender and the runtime: sampling a control target.

Derivatives of a planned path amplify its noise: a centimetre of jitter between 0.1 s points reads
as metres per second squared. So speed and acceleration come from a quadratic fitted over a time
window (a Savitzky-Golay derivative), and curvature from quadratics fitted over an arc-length
window, which keeps its meaning at walking pace.
"""

from __future__ import annotations

import functools
import math

import numpy as np

MIN_SPEED_FOR_CURVATURE = 0.5  # m/s; below it heading is ill-defined and curvature is reported 0
TIME_HALF_WINDOW_S = 0.5  # speed and acceleration: a quadratic over t +- 0.5 s
ARC_HALF_WINDOW_M = 2.5  # curvature: a quadratic over s +- max(2.5 m, half a second of travel)


def _quadratic_at(x: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """First and second derivatives at x = 0 of least-squares quadratics through (x, ys[:, k])."""
    coef = np.linalg.lstsq(np.stack([np.ones_like(x), x, x * x], axis=1), ys, rcond=None)[0]
    return np.stack([coef[1], 2 * coef[2]])  # [2 (d1, d2), K]


def control_target(points: np.ndarray, dt: float, t: float) -> tuple[float, float, float]:
    """(speed m/s, acceleration m/s^2, curvature 1/m) of the plan at t seconds after its start.

    points [P, 2] are at dt, 2dt, ..., P*dt; the start (t = 0) is the ego at the origin.
    """
    pts = np.vstack([[0.0, 0.0], np.asarray(points, np.float64)])
    times = np.arange(len(pts)) * dt
    t = float(min(max(t, 0.0), times[-1]))
    near = np.abs(times - t) <= TIME_HALF_WINDOW_S + 1e-9
    (vx, vy), (ax, ay) = _quadratic_at(times[near] - t, pts[near])
    speed = math.hypot(vx, vy)
    along = (ax * vx + ay * vy) / speed if speed > 1e-6 else 0.0
    if speed < MIN_SPEED_FOR_CURVATURE:
        return speed, along, 0.0
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s0 = float(np.interp(t, times, arc))
    half = max(ARC_HALF_WINDOW_M, TIME_HALF_WINDOW_S * speed)
    near = np.abs(arc - s0) <= half
    if near.sum() < 3 or np.ptp(arc[near]) < 0.8 * ARC_HALF_WINDOW_M:  # too little path around t to bend
        return speed, along, 0.0
    (x1, y1), (x2, y2) = _quadratic_at(arc[near] - s0, pts[near])
    curvature = (x1 * y2 - y1 * x2) / max((x1 * x1 + y1 * y1) ** 1.5, 1e-12)
    return speed, along, float(curvature)


def speed_profile(points: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed and acceleration along the plan at each of its points (t = dt, 2dt, ...), by the same
    quadratic over +-0.5 s that control_target fits (one-sided near the ends)."""
    pts = np.vstack([[0.0, 0.0], np.asarray(points, np.float64)])
    d1, d2 = _derivative_operators(len(pts), round(dt, 9))
    (vx, vy), (ax, ay) = (d1 @ pts).T, (d2 @ pts).T
    speed = np.hypot(vx, vy)
    along = np.where(speed > 1e-6, (ax * vx + ay * vy) / np.maximum(speed, 1e-6), 0.0)
    return speed[1:], along[1:]


@functools.cache
def _derivative_operators(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """[n, n] matrices whose rows give the first and second derivative at each sample of a series
    sampled every dt, from the least-squares quadratic over the samples within +-0.5 s."""
    times = np.arange(n) * dt
    d1, d2 = np.zeros((n, n)), np.zeros((n, n))
    for i in range(n):
        near = np.nonzero(np.abs(times - times[i]) <= TIME_HALF_WINDOW_S + 1e-9)[0]
        x = times[near] - times[i]
        pinv = np.linalg.pinv(np.stack([np.ones_like(x), x, x * x], axis=1))
        d1[i, near], d2[i, near] = pinv[1], 2 * pinv[2]
    return d1, d2
