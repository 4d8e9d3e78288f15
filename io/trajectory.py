"""Trajectory math shared by the sender and the runtime: sampling a control target."""
from __future__ import annotations

import math

import numpy as np

MIN_SPEED_FOR_CURVATURE = 0.5  # m/s; below it heading is ill-defined and curvature is reported 0


def control_target(points: np.ndarray, dt: float, t: float) -> tuple[float, float, float]:
    """(speed m/s, acceleration m/s^2, curvature 1/m) of the plan at t seconds after its start.

    points [P, 2] are at dt, 2dt, ..., P*dt; the start (t = 0) is the ego at the origin.
    Derivatives are central differences over the path, linearly interpolated at t.
    """
    pts = np.vstack([[0.0, 0.0], np.asarray(points, np.float64)])
    times = np.arange(len(pts)) * dt
    vel = np.gradient(pts, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    t = float(min(max(t, 0.0), times[-1]))
    v = np.array([np.interp(t, times, vel[:, 0]), np.interp(t, times, vel[:, 1])])
    a = np.array([np.interp(t, times, acc[:, 0]), np.interp(t, times, acc[:, 1])])
    speed = float(math.hypot(*v))
    if speed < MIN_SPEED_FOR_CURVATURE:
        return speed, float(a @ v / speed) if speed > 1e-6 else 0.0, 0.0
    along = float(a @ v / speed)
    curvature = float((v[0] * a[1] - v[1] * a[0]) / speed**3)
    return speed, along, curvature
