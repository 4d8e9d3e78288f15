"""The plan check: a trajectory's own physics, and Autoware's planning-validator checks against the
ego's measured motion and the scene's agents, judged on the model's points after outlier filtering
and before the forward-only post-processing (so that the model's own backward steps are seen).

Kinematics are taken over `window_s` (0.5 s: ISO 11270 averages jerk over half a second), which
keeps a point's centimetre of noise from reading as a jerk of tens of m/s^3. The validator's
geometry is judged on the points at least VALIDATOR_SPACING_M apart (relative angle, curvature), as
the validator resamples a trajectory without interpolating, and the steering and its rate on those
STEERING_SPACING_M apart, the arc over which the command gate fits the curvature it commands. A plan
that fails any check is never sent as OK: it is flagged INVALID, and each output does with it what
the runtime's INVALID policy says (docs/safety.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .control import ARC_HALF_WINDOW_M
from .limits import PlanCheck

MAX_ABS_M = 300.0  # beyond the CAN range (327.67 m) and any 8 s drive
DEVIATION_BASE_S = 1.0  # the deviation check compares with the last valid plan up to this much older
VALIDATOR_SPACING_M = 1.0  # planning_validator: resampleTrajectory(trajectory, min_interval = 1.0)
STEERING_SPACING_M = ARC_HALF_WINDOW_M  # the steering a controller commands: curvature over the arc the gate fits
HEADING_STEP_M = 0.05  # a shorter step has no direction of its own: the box keeps the one before


@dataclass(frozen=True)
class EgoMotion:
    """The ego's measured motion at the plan's capture: ROS 2 odometry's twist, a scene's twist, or the
    last two scenes' poses."""

    speed: float  # m/s along its heading
    yaw_rate: float = 0.0


@dataclass(frozen=True)
class Vehicle:
    """What the validator's steering and collision checks need of the ego: its bicycle and its box
    about the pose (the rear axle)."""

    wheelbase_m: float
    angle_max_rad: float
    front_m: float
    rear_m: float
    width_m: float


@dataclass(frozen=True)
class Obstacle:
    """An agent as the scene gives it, at the capture (world frame): box centre, heading, size, velocity."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    vx: float
    vy: float


@dataclass(frozen=True)
class Violation:
    check: str  # range, speed, accel, decel, jerk, lateral_accel, heading_jump, deviation, and the validator's
    value: float
    limit: float

    def __str__(self) -> str:
        if self.check == "collision":  # value: when the boxes first meet
            return f"collision at {self.value:.3g} s"
        if self.check == "forward_length":  # value: the plan's length, limit: the stop it must cover
            return f"forward_length {self.value:.3g} < {self.limit:.3g}"
        return f"{self.check} {self.value:.3g} > {self.limit:.3g}"


@dataclass(frozen=True)
class PlanPose:
    """Where a plan starts: its scene's capture time and the ego's world pose then."""

    capture_time_ns: int
    x: float
    y: float
    yaw: float


def start_speed(points: np.ndarray, dt: float, window_s: float) -> float:
    """The plan's speed over its first window: the velocity deviation's (kinematics' first speed)."""
    step = max(1, int(round(window_s / dt)))
    return float(np.hypot(*points[step - 1])) / (step * dt) if len(points) >= step else 0.0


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
    jumps = np.abs(_wrap(np.diff(heading)))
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


def spaced(points: np.ndarray, spacing: float = VALIDATOR_SPACING_M) -> tuple[np.ndarray, np.ndarray]:
    """The ego, then each point more than `spacing` from the last one kept (planning_validator's
    resampleTrajectory: no interpolation); with each kept point's index (the ego: -1)."""
    kept, idx = [(0.0, 0.0)], [-1]
    lx = ly = 0.0
    for i, (x, y) in enumerate(points.tolist()):  # plain floats: several times faster than numpy's rows here
        if math.hypot(x - lx, y - ly) > spacing:
            kept.append((x, y))
            idx.append(i)
            lx, ly = x, y
    return np.array(kept), np.array(idx)


def _azimuths(path: np.ndarray) -> np.ndarray:
    d = np.diff(path, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


def curvatures(path: np.ndarray) -> np.ndarray:
    """Three-point (Menger) curvature at each inner point of `path`, signed left positive."""
    if len(path) < 3:
        return np.zeros(0)
    a, b, c = path[:-2], path[1:-1], path[2:]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ab, bc, ca = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1))
    return 2.0 * cross / np.maximum(ab * bc * ca, 1e-12)


def box_headings(points: np.ndarray) -> np.ndarray:
    """The ego box's heading at each point: the direction of the step to it, held over steps shorter
    than HEADING_STEP_M (0 before the first)."""
    path = np.vstack([[0.0, 0.0], points])
    step = np.diff(path, axis=0)
    moving = np.linalg.norm(step, axis=1) >= HEADING_STEP_M
    raw = np.arctan2(step[:, 1], step[:, 0])
    last = np.maximum.accumulate(np.where(moving, np.arange(len(raw)), -1))
    return np.where(last >= 0, raw[np.maximum(last, 0)], 0.0)


def _corners(x, y, yaw, ahead, behind, half_width) -> np.ndarray:
    """[..., 4, 2] corners of boxes reaching `ahead` and `behind` of (x, y) along yaw."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.stack(np.broadcast_arrays(ahead, -behind, -behind, ahead), axis=-1)
    ly = np.stack(np.broadcast_arrays(half_width, half_width, -half_width, -half_width), axis=-1)
    return np.stack([x[..., None] + c * lx - s * ly, y[..., None] + s * lx + c * ly], axis=-1)


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether convex quadrilaterals a and b [..., 4, 2] overlap (separating axes: their edge normals)."""
    hit = np.ones(a.shape[:-2], bool)
    for poly in (a, b):
        for k in range(2):
            edge = poly[..., (k + 1) % 4, :] - poly[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)[..., None, :]
            pa, pb = (a * axis).sum(-1), (b * axis).sum(-1)
            hit &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return hit


def collision(
    points: np.ndarray,
    dt: float,
    pose: PlanPose,
    obstacles: list[Obstacle],
    ego: Vehicle,
    margin_m: float,
    horizon_s: float,
) -> float:
    """The first time (s) at which the ego's box at a plan point overlaps an agent's box moved at its
    velocity to the same time (inf: none). Only points within horizon_s (a constant velocity says
    little of an agent beyond it) where the ego moves (a standing ego that is run into asks nothing
    of its controller)."""
    if not obstacles or not len(points):
        return math.inf
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    wx = pose.x + c * points[:, 0] - s * points[:, 1]
    wy = pose.y + s * points[:, 0] + c * points[:, 1]
    wyaw = pose.yaw + box_headings(points)
    t = (np.arange(len(points)) + 1) * dt
    step = np.linalg.norm(np.diff(np.vstack([[0.0, 0.0], points]), axis=0), axis=1)
    judged = (t <= horizon_s + 1e-9) & (step >= HEADING_STEP_M)
    ob = np.array([(o.x, o.y, o.yaw, o.length, o.width, o.vx, o.vy) for o in obstacles])
    ox, oy = ob[:, 0][None] + ob[:, 5][None] * t[:, None], ob[:, 1][None] + ob[:, 6][None] * t[:, None]  # [P, A]
    reach = math.hypot(max(ego.front_m, ego.rear_m), ego.width_m / 2) + margin_m
    near = np.hypot(ox - wx[:, None], oy - wy[:, None]) <= reach + np.hypot(ob[:, 3], ob[:, 4])[None] / 2
    near &= judged[:, None]
    if not near.any():
        return math.inf
    p, a = np.nonzero(near)
    half_w = ego.width_m / 2 + margin_m
    ego_box = _corners(wx[p], wy[p], wyaw[p], ego.front_m + margin_m, ego.rear_m + margin_m, half_w)
    half_l, half_a = ob[a, 3] / 2, ob[a, 4] / 2
    agent_box = _corners(ox[p, a], oy[p, a], ob[a, 2], half_l, half_l, half_a)
    hit = _overlap(ego_box, agent_box)
    return float(t[p[hit]].min()) if hit.any() else math.inf


def validator_checks(
    points: np.ndarray,
    dt: float,
    limits: PlanCheck,
    vehicle: Vehicle | None,
    motion: EgoMotion | None,
    start_speed: float,
) -> list[Violation]:
    """Autoware's planning-validator checks that need no agent: point interval, relative angle,
    curvature, steering and its rate on the spaced points; and, where the ego's motion is measured,
    the velocity deviation, the distance and longitudinal deviation of the plan's start from the ego,
    and the forward length."""
    out: list[Violation] = []
    path = np.vstack([[0.0, 0.0], points])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    found = {"interval": (float(steps.max()) if len(steps) else 0.0, limits.interval_max_m)}
    kept, idx = spaced(points)
    if len(kept) >= 3:
        found["relative_angle"] = (float(np.abs(_wrap(np.diff(_azimuths(kept)))).max()), limits.relative_angle_max_rad)
        found["curvature"] = (float(np.abs(curvatures(kept)).max()), limits.curvature_max_per_m)
    wide, wide_idx = spaced(points, STEERING_SPACING_M)
    if vehicle is not None and len(wide) >= 3:
        steer = np.arctan(vehicle.wheelbase_m * curvatures(wide))
        found["steering"] = (float(np.abs(steer).max()), vehicle.angle_max_rad)
        if len(steer) >= 2:
            t = (wide_idx[1:-1] + 1) * dt  # each inner kept point's time
            rate = np.abs(np.diff(steer)) / np.maximum(np.diff(t), dt)
            found["steering_rate"] = (float(rate.max()), limits.steering_rate_max_rad_s)
    if motion is not None:
        v = max(motion.speed, 0.0)
        found["velocity_deviation"] = (abs(start_speed - v), limits.velocity_deviation_max_mps)
        # the plan's start line: from its first point along the first step of at least 1 m
        later = kept[idx > 0]  # the kept points after the first point
        direction = later[0] - points[0] if len(later) else None
        first = points[0]
        if direction is not None and np.linalg.norm(direction) > 1e-6:
            u = direction / np.linalg.norm(direction)
            lateral = abs(float(u[0] * first[1] - u[1] * first[0]))
            along = float(first @ u)
        else:
            lateral, along = float(np.hypot(*first)), float(first[0])
        found["distance_deviation"] = (lateral, limits.distance_deviation_max_m)
        found["longitudinal_deviation"] = (abs(along - v * dt), limits.longitudinal_deviation_max_m)
        need = v * v / (2.0 * limits.forward_length_decel_mps2)
        if float(steps.sum()) < need:  # shorter than a stop at the validator's deceleration
            out.append(Violation("forward_length", float(steps.sum()), need))
    out += [Violation(name, value, limit) for name, (value, limit) in found.items() if value > limit]
    return out


def check_plan(
    points: np.ndarray,
    dt: float,
    limits: PlanCheck,
    pose: PlanPose | None = None,
    previous: tuple[np.ndarray, PlanPose] | None = None,
    vehicle: Vehicle | None = None,
    motion: EgoMotion | None = None,
    obstacles: list[Obstacle] | None = None,
) -> list[Violation]:
    """Every check the plan fails (empty: the plan is physically plausible and, where the ego's motion
    and the agents are given, one a controller can follow from where the ego is)."""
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
    out += validator_checks(pts, dt, limits, vehicle, motion, start_speed(pts, dt, limits.window_s))
    if pose is not None and obstacles and vehicle is not None and limits.collision_horizon_s > 0:
        hit_s = collision(pts, dt, pose, obstacles, vehicle, limits.collision_margin_m, limits.collision_horizon_s)
        if math.isfinite(hit_s):
            out.append(Violation("collision", hit_s, 0.0))
    return out
