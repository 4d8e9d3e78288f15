"""nuPlan's closed-loop metrics and score, on a closed-loop run of the synthetic world.

Each metric follows its definition in nuplan-devkit (motional/nuplan-devkit, files under
nuplan/planning/metrics/evaluation_metrics/common/, thresholds from
nuplan/planning/script/config/common/simulation_metric/), on 10 Hz samples as nuPlan's
simulation takes them. The score of a scenario is nuPlan's closed-loop score
(nuplan/planning/script/config/simulation/metric_aggregator/closed_loop_*_weighted_average.yaml):

    score = no_ego_at_fault_collisions x drivable_area_compliance x ego_is_making_progress
            x driving_direction_compliance
            x (5 progress + 5 time_to_collision + 4 speed_limit + 2 comfort) / 16

Where the synthetic map is simpler than nuPlan's, the metric asks the same question of it:
lanes and lane connectors come from tiwm.sim.geometry, the expert's route is the ego's lane path
(one baseline through lane, connector and lane), and every lane has the town's speed limit.
docs/closed-loop.md lists each definition with its source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.signal import savgol_filter
from shapely.geometry import LineString, Point

from tiwm.world.synthetic import LanePath

from .geometry import MapGeometry, box_corners, boxes

WEIGHTS = {"ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0}
WEIGHTS |= {"speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0}
MULTIPLIERS = (
    "no_ego_at_fault_collisions",
    "drivable_area_compliance",
    "ego_is_making_progress",
    "driving_direction_compliance",
)
STOPPED_SPEED = 5e-2  # collision_utils / idm utils: 0 speed within noise
TTC_STEP_S, TTC_HORIZON_S, TTC_LEAST_S = 0.1, 3.0, 0.95  # time_to_collision_within_bound_statistics.yaml
TTC_STOPPED_SPEED = 5e-3  # compute_time_to_collision's stopped_speed_threshold
DRIVABLE_TOLERANCE_M = 0.3  # drivable_area_compliance_statistics.yaml
DIRECTION_OK_M, DIRECTION_BAD_M, DIRECTION_HORIZON_S = 2.0, 6.0, 1.0  # driving_direction_compliance_statistics.yaml
MIN_PROGRESS_RATIO = 0.2  # ego_is_making_progress_statistics.yaml
ROUTE_HALF_WIDTH_M = 1.75  # on the route: within half the world's 3.5 m lane of its baseline
# state_extractors: extract_ego_jerk passes window_length=15 on; extract_ego_yaw_rate does not, so
# approximate_derivatives' default of 5 applies to the yaw rate and the yaw acceleration
JERK_WINDOW, YAW_WINDOW = 15, 5
PROGRESS_THRESHOLD_M = 2.0  # ego_progress_along_expert_route_statistics.yaml
OVERSPEED_THRESHOLD_MPS = 2.23  # speed_limit_compliance_statistics.yaml
COMFORT = {  # low_level/ego_*_statistics.yaml: (min, max), open intervals
    "lon_acceleration": (-4.05, 2.40),
    "lat_acceleration": (-4.89, 4.89),
    "jerk": (-8.37, 8.37),
    "lon_jerk": (-4.13, 4.13),
    "yaw_acceleration": (-1.93, 1.93),
    "yaw_rate": (-0.95, 0.95),
}
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0  # idm utils: is_agent_ahead / is_agent_behind


@dataclass
class EgoTrack:
    """The ego at 10 Hz: the rear axle's pose (the scenes' ego pose, nuPlan's too), speed, longitudinal
    and lateral acceleration; the box centre is rear_axle_to_center ahead."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    a_lon: np.ndarray
    a_lat: np.ndarray
    length: float
    width: float
    rear_axle_to_center: float

    def center(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x + self.rear_axle_to_center * np.cos(self.yaw), self.y + self.rear_axle_to_center * np.sin(
            self.yaw
        )

    def boxes(self) -> np.ndarray:
        cx, cy = self.center()
        return boxes(cx, cy, self.yaw, self.length, self.width)

    def corners(self) -> np.ndarray:
        cx, cy = self.center()
        return box_corners(cx, cy, self.yaw, self.length, self.width)


@dataclass
class Agents:
    """The other agents at one sample."""

    id: np.ndarray
    vru: np.ndarray  # pedestrians (nuPlan's VRUs); the rest are vehicles
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed: np.ndarray


@dataclass
class Collision:
    time_s: float
    agent_id: int
    vru: bool
    kind: str  # stopped_ego, stopped_track, active_rear, active_front, active_lateral
    at_fault: bool
    ego_speed: float


@dataclass
class ScenarioScore:
    score: float
    metrics: dict[str, float]
    details: dict = field(default_factory=dict)
    collisions: list[Collision] = field(default_factory=list)


# --- helpers ------------------------------------------------------------------------------------------
def _relative_angle(ex, ey, eyaw, ax, ay) -> np.ndarray:
    dx, dy = np.asarray(ax) - ex, np.asarray(ay) - ey
    norm = np.maximum(np.hypot(dx, dy), 1e-9)
    return np.arccos(np.clip((math.cos(eyaw) * dx + math.sin(eyaw) * dy) / norm, -1.0, 1.0))


def _rear_axle(ego: EgoTrack, i: int) -> tuple[float, float]:
    return float(ego.x[i]), float(ego.y[i])


def _derivative(y: np.ndarray, t: np.ndarray, deriv: int = 1, poly: int = 2, window: int = JERK_WINDOW) -> np.ndarray:
    """state_extractors.approximate_derivatives: a Savitzky-Golay derivative over equally spaced t."""
    window = min(window, len(t))
    if window <= poly:
        return np.zeros_like(y)
    return savgol_filter(y, polyorder=poly, window_length=window, deriv=deriv, delta=float(np.mean(np.diff(t))))


def _filtered(a: np.ndarray) -> np.ndarray:
    """state_extractors.extract_ego_acceleration: Savitzky-Golay, order 2, window 8."""
    window = min(8, len(a))
    return a if window <= 2 else savgol_filter(a, polyorder=2, window_length=window)


# --- the lane graph along the run ----------------------------------------------------------------------
def corners_in_common_or_connected(geo: MapGeometry, ego: EgoTrack) -> np.ndarray:
    """Per sample: all four corners share a lane or lane connector, or lie in two connected ones
    (route_extractor.get_common_or_connected_route_objs_of_corners); False when they straddle lanes
    or leave the lane graph."""
    corners = ego.corners()
    out = np.zeros(len(ego.t), bool)
    for i, cs in enumerate(corners):
        sets = [{o.id for o in geo.objects_at(cx, cy)} for cx, cy in cs]
        if not all(sets):
            continue
        if set.intersection(*sets):
            out[i] = True
            continue
        union = set.union(*sets)
        out[i] = any(geo.connected(a, b) and all(s & {a, b} for s in sets) for a in union for b in union if a < b)
    return out


def driven_route(geo: MapGeometry, ego: EgoTrack) -> list[list]:
    """Per sample, the lanes or lane connectors holding the ego's centre, with the connectors of a
    pass through the intersection narrowed to the one that leads where the ego went
    (route_extractor.get_route and remove_extra_lane_connectors)."""
    route = [geo.objects_at(x, y) for x, y in zip(*ego.center())]
    following: set[str] = set()
    for i in range(len(route) - 1, -1, -1):
        objs = route[i]
        if len(objs) > 1 and following:
            keep = [o for o in objs if o.outgoing & following or o.id in following]
            if keep:
                route[i] = objs = keep
        if objs:
            following = {o.id for o in objs}
    return route


# --- the metrics -------------------------------------------------------------------------------------------
def collisions(ego: EgoTrack, agents: list[Agents], in_lane: np.ndarray) -> list[Collision]:
    """no_ego_at_fault_collisions: each agent counted once, at the first sample its box meets the
    ego's; at fault when the ego hit it head on, hit it standing, or hit it from the side while
    between lanes or off the lane graph."""
    found: list[Collision] = []
    seen: set[int] = set()
    ego_boxes, corners = ego.boxes(), ego.corners()
    cx, cy = ego.center()
    for i, ag in enumerate(agents):
        if not len(ag.id):
            continue
        near = np.hypot(ag.x - cx[i], ag.y - cy[i]) < (ego.length + ag.length) / 2 + ego.width
        if not near.any():
            continue
        idx = np.nonzero(near)[0]
        hit = shapely.intersects(ego_boxes[i], boxes(ag.x[idx], ag.y[idx], ag.yaw[idx], ag.length[idx], ag.width[idx]))
        for j in idx[hit]:
            aid = int(ag.id[j])
            if aid in seen:
                continue
            seen.add(aid)
            rx, ry = _rear_axle(ego, i)
            if ego.v[i] <= STOPPED_SPEED:
                kind = "stopped_ego"
            elif ag.speed[j] <= STOPPED_SPEED:
                kind = "stopped_track"
            elif _relative_angle(rx, ry, ego.yaw[i], ag.x[j], ag.y[j]) > math.radians(BEHIND_DEG):
                kind = "active_rear"
            else:
                front = LineString([corners[i][0], corners[i][3]])
                agent_box = boxes(ag.x[j], ag.y[j], ag.yaw[j], ag.length[j], ag.width[j])
                kind = "active_front" if front.intersects(agent_box) else "active_lateral"
            at_fault = kind in ("active_front", "stopped_track") or (kind == "active_lateral" and not in_lane[i])
            found.append(Collision(float(ego.t[i]), aid, bool(ag.vru[j]), kind, at_fault, float(ego.v[i])))
    return found


def at_fault_collision_score(found: list[Collision]) -> float:
    """VRUs and vehicles tolerate none (max_violation_threshold 0): any at-fault collision scores 0.
    (Static objects, which tolerate one, do not occur in the synthetic world.)"""
    return 0.0 if any(c.at_fault for c in found) else 1.0


def time_to_collision(
    ego: EgoTrack, agents: list[Agents], found: list[Collision], in_lane: np.ndarray, geo: MapGeometry
) -> np.ndarray:
    """time_to_collision_within_bound: ego and agents projected at constant speed along their headings
    in 0.1 s steps up to 3 s; the agents ahead of the ego (within 30 degrees), and in the intersection
    or between lanes also those beside it; collided agents leave; 0 at an at-fault collision."""
    ttc = np.full(len(ego.t), np.inf)
    fault_times = {c.time_s for c in found if c.at_fault}
    collided: set[int] = set()
    by_time: dict[float, set[int]] = {}
    for c in found:
        by_time.setdefault(c.time_s, set()).add(c.agent_id)
    steps = np.arange(TTC_STEP_S, TTC_HORIZON_S, TTC_STEP_S)
    for i, ag in enumerate(agents):
        collided |= by_time.get(float(ego.t[i]), set())
        if float(ego.t[i]) in fault_times:
            ttc[i] = 0.0
            continue
        if not len(ag.id) or ego.v[i] <= TTC_STOPPED_SPEED:
            continue
        rx, ry = _rear_axle(ego, i)
        angle = _relative_angle(rx, ry, ego.yaw[i], ag.x, ag.y)
        lateral_too = not in_lane[i] or geo.in_intersection(rx, ry)
        keep = angle < math.radians(AHEAD_DEG)
        if lateral_too:
            keep |= angle <= math.radians(BEHIND_DEG)
        keep &= ~np.isin(ag.id, list(collided)) if collided else True
        idx = np.nonzero(keep)[0]
        if not len(idx):
            continue
        cos, sin = math.cos(ego.yaw[i]), math.sin(ego.yaw[i])
        cx, cy = ego.x[i] + cos * ego.rear_axle_to_center, ego.y[i] + sin * ego.rear_axle_to_center
        ex, ey = cx + cos * ego.v[i] * steps, cy + sin * ego.v[i] * steps
        eb = boxes(ex, ey, np.full(len(steps), ego.yaw[i]), ego.length, ego.width)
        ax = ag.x[idx][None] + np.cos(ag.yaw[idx])[None] * ag.speed[idx][None] * steps[:, None]
        ay = ag.y[idx][None] + np.sin(ag.yaw[idx])[None] * ag.speed[idx][None] * steps[:, None]
        ab = boxes(ax, ay, np.broadcast_to(ag.yaw[idx], ax.shape), ag.length[idx], ag.width[idx])
        hit = shapely.intersects(eb[:, None], ab).any(axis=1)
        if hit.any():
            ttc[i] = float(steps[int(np.argmax(hit))])
    return ttc


def drivable_area_compliance(geo: MapGeometry, ego: EgoTrack, route: list[list]) -> tuple[float, float]:
    """(score, worst distance of a corner outside): a corner outside every lane and the drivable area,
    0.3 m or more from it (and from the centre's lane), scores 0."""
    worst = 0.0
    corners = ego.corners()
    for i, cs in enumerate(corners):
        for cx, cy in cs:
            if geo.objects_at(cx, cy) or geo.in_drivable(cx, cy):
                continue
            d = geo.distance_to_drivable(cx, cy)
            if route[i]:
                d = min(d, min(o.polygon.distance(Point(cx, cy)) for o in route[i]))
            worst = max(worst, d)
    return (0.0 if worst >= DRIVABLE_TOLERANCE_M else 1.0), worst


def driving_direction_compliance(ego: EgoTrack, route: list[list]) -> tuple[float, float]:
    """(score, worst progress against the lane over 1 s): progress along the baseline of the lane the
    ego's centre is in, summed over 1 s; 2 m or more backwards halves the score, 6 m zeroes it."""
    progress, prev_id, prev_d = [], None, None
    for x, y, objs in zip(*ego.center(), route):
        if not objs:
            progress.append(0.0)
            continue
        obj = objs[0]
        d = obj.baseline.project(Point(x, y))
        if obj.id == prev_id and prev_d is not None:
            progress.append(d - prev_d)
        else:
            progress.append(0.0)
        prev_id, prev_d = obj.id, d
    n = int(round(DIRECTION_HORIZON_S / float(np.mean(np.diff(ego.t)))))
    windows = [sum(progress[max(0, i - n) : i + 1]) for i in range(len(progress))]
    worst = abs(min(windows)) if windows else 0.0
    score = 1.0 if worst < DIRECTION_OK_M else 0.5 if worst < DIRECTION_BAD_M else 0.0
    return score, -worst


def progress_along(route_path: LanePath, x: np.ndarray, y: np.ndarray, half_width: float = ROUTE_HALF_WIDTH_M) -> float:
    """Progress along the route's baseline: the sum of each sample's step in projected arc length,
    counted only where both ends of the step are on the route's lane (nuPlan counts no progress
    outside the expert route's roadblocks)."""
    s, on, near = [], [], None
    for px, py in zip(x, y):
        near, lateral = route_path.project(float(px), float(py), near)
        s.append(near)
        on.append(abs(lateral) <= half_width)
    if len(s) < 2:
        return 0.0
    on_route = np.logical_and(on[:-1], on[1:])
    return float(np.sum(np.diff(s)[on_route]))


def progress_ratio(ego_progress: float, expert_progress: float) -> float:
    """ego_progress_along_expert_route: the ratio to the expert's, in [0, 1]; 0 below -2 m."""
    if ego_progress < -PROGRESS_THRESHOLD_M:
        return 0.0
    return min(1.0, max(ego_progress, PROGRESS_THRESHOLD_M) / max(expert_progress, PROGRESS_THRESHOLD_M))


def speed_limit_compliance(ego: EgoTrack, route: list[list]) -> float:
    """1 - (overspeed integrated over time) / (2.23 m/s x the scenario's duration), at least 0; only
    where the ego is on a lane or connector, against the lowest limit of those holding its centre."""
    over = np.array([max(0.0, v - min(o.speed_limit for o in objs)) if objs else 0.0 for v, objs in zip(ego.v, route)])
    duration = float(ego.t[-1] - ego.t[0])
    if duration <= 0 or not over.any():
        return 1.0
    dt = float(np.mean(np.diff(ego.t)))
    return max(0.0, 1.0 - float(over.sum()) * dt / (OVERSPEED_THRESHOLD_MPS * duration))


def comfort(ego: EgoTrack) -> dict[str, tuple[float, float]]:
    """Each comfort signal's (min, max) over the run, from nuPlan's extractors: accelerations filtered
    (window 8), jerks by Savitzky-Golay derivatives over 15 samples, yaw rate and yaw acceleration
    over 5."""
    t = ego.t
    lon, lat = _filtered(ego.a_lon), _filtered(ego.a_lat)
    mag = _filtered(np.hypot(ego.a_lon, ego.a_lat))
    yaw = np.unwrap(ego.yaw)
    signals = {
        "lon_acceleration": lon,
        "lat_acceleration": lat,
        "jerk": _derivative(mag, t),
        "lon_jerk": _derivative(lon, t),
        "yaw_rate": _derivative(yaw, t, window=YAW_WINDOW),
        "yaw_acceleration": _derivative(yaw, t, deriv=2, poly=3, window=YAW_WINDOW),
    }
    return {k: (float(v.min()), float(v.max())) for k, v in signals.items()}


def comfortable(ranges: dict[str, tuple[float, float]]) -> bool:
    return all(COMFORT[k][0] < lo and hi < COMFORT[k][1] for k, (lo, hi) in ranges.items())


# --- the score ------------------------------------------------------------------------------------------
def score_scenario(
    geo: MapGeometry, ego: EgoTrack, agents: list[Agents], expert: EgoTrack, route_path: LanePath
) -> ScenarioScore:
    in_lane = corners_in_common_or_connected(geo, ego)
    route = driven_route(geo, ego)
    found = collisions(ego, agents, in_lane)
    ttc = time_to_collision(ego, agents, found, in_lane, geo)
    drivable, outside_m = drivable_area_compliance(geo, ego, route)
    direction, against_m = driving_direction_compliance(ego, route)
    ego_progress = progress_along(route_path, *ego.center())
    expert_progress = progress_along(route_path, *expert.center())
    ratio = progress_ratio(ego_progress, expert_progress)
    ranges = comfort(ego)
    metrics = {
        "no_ego_at_fault_collisions": at_fault_collision_score(found),
        "drivable_area_compliance": drivable,
        "ego_is_making_progress": float(ratio >= MIN_PROGRESS_RATIO),
        "driving_direction_compliance": direction,
        "ego_progress_along_expert_route": ratio,
        "time_to_collision_within_bound": float(np.all(ttc > TTC_LEAST_S)),
        "speed_limit_compliance": speed_limit_compliance(ego, route),
        "ego_is_comfortable": float(comfortable(ranges)),
    }
    multiplier = float(np.prod([metrics[m] for m in MULTIPLIERS]))
    weighted = sum(w * metrics[m] for m, w in WEIGHTS.items()) / sum(WEIGHTS.values())
    details = {
        "ego_progress_m": ego_progress,
        "expert_progress_m": expert_progress,
        "min_ttc_s": float(ttc.min()),
        "corner_outside_m": outside_m,
        "against_direction_m": against_m,
        "comfort_ranges": ranges,
        "comfort_failed": sorted(
            k for k, (lo, hi) in ranges.items() if not (COMFORT[k][0] < lo and hi < COMFORT[k][1])
        ),
        "max_speed_mps": float(ego.v.max()),
        "samples": int(len(ego.t)),
    }
    return ScenarioScore(multiplier * weighted, metrics, details, found)
