"""The plan check: a trajectory's own physics, judged after post-processing.

Kinematics are taken over `window_s` (0.5 s: ISO 11270 averages jerk over half a second), which
keeps a point's centimetre of noise from reading as a jerk of tens of m/s^3. A plan that fails
any check is never sent as OK: the runtime sends it flagged INVALID (docs/safety.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .limits import PlanCheck

MAX_ABS_M = 300.0  # beyond the CAN range (327.67 m) and any 8 s drive
DEVIATION_BASE_S = 1.0  # the deviation check compares with the last valid plan up to this much older


@dataclass(frozen=True)
class Violation:
    check: str  # range, speed, accel, decel, jerk, lateral_accel, heading_jump, deviation
    value: float
    limit: float

    def __str__(self) -> str:
        return f"{self.check} {self.value:.3g} > {self.limit:.3g}"


@dataclass(frozen=True)
class PlanPose:
    """Where a plan starts: its scene's capture time and the ego's world pose then."""

    capture_time_ns: int
    x: float
    y: float
    yaw: float


def kinematics(points: np.ndarray, dt: float, window_s: float, min_speed: float = 0.0) -> dict[str, np.ndarray]:
    """Speed, longitudinal acceleration, jerk, lateral acceleration and heading jumps over windows
    of `window_s`. The plan starts at the ego (t = 0, the origin, heading 0); `points` [P, 2] are
    at dt, 2dt, ... Heading jumps are between consecutive windows faster than `min_speed`.
    """
    step = max(1, int(round(window_s / dt)))
    h = step * dt
    path = np.vstack([[0.0, 0.0], np.asarray(points, np.float64)])[::step]
    vel = np.diff(path, axis=0) / h  # at window midpoints
    speed = np.linalg.norm(vel, axis=1)
    accel = np.diff(speed) / h
    jerk = np.diff(accel) / h
    acc_vec = np.diff(vel, axis=0) / h
    v_mid = (vel[1:] + vel[:-1]) / 2
    s_mid = np.linalg.norm(v_mid, axis=1)
    cross = v_mid[:, 0] * acc_vec[:, 1] - v_mid[:, 1] * acc_vec[:, 0]
    lateral = np.divide(cross, s_mid, out=np.zeros_like(cross), where=s_mid > 1e-6)
    moving = vel[speed >= max(min_speed, 1e-6)]
    heading = np.concatenate([[0.0], np.arctan2(moving[:, 1], moving[:, 0])])
    jumps = np.abs((np.diff(heading) + math.pi) % (2 * math.pi) - math.pi)
    return {"speed": speed, "accel": accel, "jerk": jerk, "lateral_accel": lateral, "heading_jump": jumps}


def _to_frame(points: np.ndarray, src: PlanPose, dst: PlanPose) -> np.ndarray:
    """Points in the ego frame of `src` expressed in the ego frame of `dst`."""
    c, s = math.cos(src.yaw), math.sin(src.yaw)
    world = points @ np.array([[c, s], [-s, c]]) + [src.x, src.y]
    c, s = math.cos(dst.yaw), math.sin(dst.yaw)
    return (world - [dst.x, dst.y]) @ np.array([[c, -s], [s, c]])


def deviation(
    points: np.ndarray, pose: PlanPose, previous: np.ndarray, previous_pose: PlanPose, dt: float, horizon_s: float
) -> float:
    """Largest distance between this plan and the previous one at the same times, over `horizon_s`."""
    offset_s = (pose.capture_time_ns - previous_pose.capture_time_ns) / 1e9
    if offset_s <= 0:
        return 0.0
    prev = _to_frame(np.vstack([[0.0, 0.0], previous]), previous_pose, pose)
    prev_t = np.arange(len(prev)) * dt - offset_s  # previous plan's times, on this plan's clock
    t = (np.arange(len(points)) + 1) * dt
    use = (t <= horizon_s + 1e-9) & (t <= prev_t[-1])
    if not use.any():
        return 0.0
    px, py = np.interp(t[use], prev_t, prev[:, 0]), np.interp(t[use], prev_t, prev[:, 1])
    return float(np.hypot(points[use, 0] - px, points[use, 1] - py).max())


def check_plan(
    points: np.ndarray,
    dt: float,
    limits: PlanCheck,
    pose: PlanPose | None = None,
    previous: tuple[np.ndarray, PlanPose] | None = None,
) -> list[Violation]:
    """Every check the plan fails (empty: the plan is physically plausible)."""
    out: list[Violation] = []
    pts = np.asarray(points, np.float64)
    extent = float(np.abs(pts).max()) if len(pts) else 0.0
    if extent > MAX_ABS_M:
        out.append(Violation("range", extent, MAX_ABS_M))
    k = kinematics(pts, dt, limits.window_s, limits.heading_min_speed_mps)
    for check, values, limit in (
        ("speed", k["speed"], limits.speed_max_mps),
        ("accel", k["accel"], limits.accel_max_mps2),
        ("decel", -k["accel"], limits.decel_max_mps2),
        ("jerk", np.abs(k["jerk"]), limits.jerk_max_mps3),
        ("lateral_accel", np.abs(k["lateral_accel"]), limits.lateral_accel_max_mps2),
        ("heading_jump", k["heading_jump"], limits.heading_jump_max_rad),
    ):
        worst = float(values.max()) if len(values) else 0.0
        if worst > limit:
            out.append(Violation(check, worst, limit))
    if pose is not None and previous is not None:
        d = deviation(pts, pose, previous[0], previous[1], dt, limits.deviation_horizon_s)
        if d > limits.deviation_max_m:
            out.append(Violation("deviation", d, limits.deviation_max_m))
    return out
