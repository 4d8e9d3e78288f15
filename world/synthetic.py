"""Synthetic scenes, deterministic by seed.

A 4-way all-way-stop intersection with multi-lane arms that run straight and then curve,
stop lines, crosswalks and lane connectors. Vehicles follow lane paths with IDM car
following, slow for the curves ahead and stop at stop lines; pedestrians walk the crosswalks;
the ego is vehicle 0, follows its route and keeps to each arm's speed limit.

A car can drive every route: curvature changes along clothoids (into each arm's curve and into
and out of each turn), so that its rate of change stays within the steering's, and no turn is
tighter than RIGHT_TURN_RADIUS_M; the right turns, which start before the box, sweep a kerb
fillet at each corner that the map draws as part of the intersection.

The world is simulated at 20 Hz, so it can be sampled at any rate that divides 20 Hz; every sample
carries the ego's true 80-point future in its ego frame.

One pose convention, nuPlan's and Autoware's base_link: the ego's pose is its rear axle. Every
vehicle moves along its lane path by its box centre; the ego's pose (`ego_pose()`, what a scene
carries, what the logs store, what `set_ego` takes) is that centre EGO_REAR_AXLE_TO_CENTER_M behind,
so the raster's ego box, the world's and the metrics' are one box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tiwm.io.bundle.spec import EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M
from tiwm.io.scene.schema import (
    SCHEMA_VERSION,
    Agent,
    Header,
    MapData,
    MapFeature,
    MapLayer,
    Pose,
    Scene,
    points_to_bytes,
    speeds_to_bytes,
)
from tiwm.world.recovery import Recovery

SIM_HZ = 20
SIM_DT = 1.0 / SIM_HZ
FUTURE_POINTS = 80
FUTURE_DT = 0.1
BASE_TIME_NS = 1_767_225_600 * 10**9  # 2026-01-01T00:00:00Z
DEFAULT_VEHICLE = "ego"

# IDM parameters (Treiber et al.)
IDM_A, IDM_B, IDM_T, IDM_S0, IDM_DELTA = 1.5, 2.0, 1.2, 2.5, 4
LAT_ACCEL = 2.0  # m/s^2: the lateral acceleration drivers take curves at, so a speed cap on curved paths
LAT_JERK = 2.5  # m/s^3: and the lateral jerk they ease into them with (half ISO 11270's 5)
CURVE_LOOKAHEAD_M = 60.0  # drivers brake for a cap this far ahead, to reach it as they get there
STOP_DWELL_S = 1.0
SPEED_LIMITS_MPS = (6.71, 8.94, 11.18, 13.41)  # each arm's legal limit, one of 15, 20, 25 and 30 mph
SPEED_LIMIT_MPS = max(SPEED_LIMITS_MPS)  # the town's highest
ARM_CURVE_FROM_M, ARM_CURVE_RAMP_M = 25.0, 20.0  # arms run straight, then ease into their curve over 20 m
RIGHT_TURN_RADIUS_M = 8.0  # the kerb-lane right turn's arc (of the box centre): 0.125 /m, half the lock's 0.25
TURN_RAMP_M = 5.0  # the clothoid into and out of each turn
LEFT_TURN_EARLY_M = 2.0  # left turns start this far before the box, for about the right turns' radius
EGO_LENGTH_M = EGO_FRONT_M + EGO_REAR_M  # nuPlan's ego (a Chrysler Pacifica), as the raster draws it
EGO_REAR_AXLE_TO_CENTER_M = EGO_LENGTH_M / 2 - EGO_REAR_M


def _resample(points: np.ndarray, step: float = 1.0) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(s[-1] / step) + 1)
    si = np.linspace(0, s[-1], n)
    return np.stack([np.interp(si, s, points[:, 0]), np.interp(si, s, points[:, 1])], axis=1)


def _normals(points: np.ndarray) -> np.ndarray:
    d = np.gradient(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return np.stack([-d[:, 1], d[:, 0]], axis=1)  # left normals


@dataclass
class LanePath:
    """A lane-following path with arc length, heading and curvature speed limits."""

    points: np.ndarray  # [K, 2] at ~1 m spacing
    stop_s: float  # arc length of the stop line (inf: none)
    box_s: tuple[float, float]  # arc length interval inside the intersection box
    index: int = -1
    lane_in: tuple[int, int] = (-1, -1)  # (arm, lane) it comes from and goes to: the map's lane graph
    lane_out: tuple[int, int] = (-1, -1)
    turn: str = "straight"  # straight, left or right
    s: np.ndarray = field(init=False)
    heading: np.ndarray = field(init=False)
    curvature: np.ndarray = field(init=False)  # signed, left positive
    vmax: np.ndarray = field(init=False)  # the curve's speed at LAT_ACCEL and LAT_JERK
    legal: np.ndarray = field(init=False)  # the legal speed limit (set_limits)

    def __post_init__(self):
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        d = np.gradient(self.points, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.curvature = np.convolve(np.gradient(self.heading, self.s, edge_order=1), np.ones(5) / 5, mode="same")
        rate = np.abs(np.gradient(self.curvature, self.s))  # lateral jerk at speed v: v^3 dk/ds
        curve = np.sqrt(LAT_ACCEL / np.maximum(np.abs(self.curvature), 1e-4))
        self.vmax = np.minimum(curve, np.cbrt(LAT_JERK / np.maximum(rate, 1e-6)))
        self.legal = np.full(len(self.s), SPEED_LIMIT_MPS)

    def set_limits(self, limit_in: float, limit_out: float) -> None:
        """The legal limit: the inbound arm's up to the box, the outbound arm's after it, the lower inside."""
        s0, s1 = self.box_s
        self.legal = np.where(self.s < s0, limit_in, np.where(self.s > s1, limit_out, min(limit_in, limit_out)))

    def approach_accel(self, s: float, v: float, lawful: bool) -> float:
        """The acceleration that brings speed v at arc length s down to every cap within
        CURVE_LOOKAHEAD_M ahead (the curves', and the legal limit for a lawful driver) by the time it
        gets there; +inf when no cap ahead is below v."""
        ahead = (self.s > s) & (self.s <= s + CURVE_LOOKAHEAD_M)
        if not ahead.any():
            return math.inf
        cap = np.minimum(self.vmax[ahead], self.legal[ahead]) if lawful else self.vmax[ahead]
        return float(np.min((cap**2 - v * v) / (2.0 * np.maximum(self.s[ahead] - s, 1.0))))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: float) -> tuple[float, float, float]:
        s = min(max(s, 0.0), self.length)
        return (
            float(np.interp(s, self.s, self.points[:, 0])),
            float(np.interp(s, self.s, self.points[:, 1])),
            float(np.interp(s, self.s, self.heading)),
        )

    def legal_at(self, s: float) -> float:
        return float(self.legal[min(int(np.searchsorted(self.s, s)), len(self.s) - 1)])

    def project(self, x: float, y: float, near_s: float | None = None, window_m: float = 40.0) -> tuple[float, float]:
        """(arc length, signed lateral offset, left positive) of the point's projection on the path,
        searched within window_m of near_s where given (a path never comes back near itself there)."""
        i0, i1 = 0, len(self.points) - 1
        if near_s is not None:
            i0 = max(0, int(np.searchsorted(self.s, near_s - window_m)) - 1)
            i1 = min(i1, int(np.searchsorted(self.s, near_s + window_m)) + 1)
        a, b = self.points[i0:i1], self.points[i0 + 1 : i1 + 1]
        d = b - a
        seg2 = np.maximum((d * d).sum(axis=1), 1e-12)
        u = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / seg2, 0.0, 1.0)
        px, py = a[:, 0] + u * d[:, 0], a[:, 1] + u * d[:, 1]
        j = int(np.argmin((px - x) ** 2 + (py - y) ** 2))
        s = float(self.s[i0 + j] + u[j] * np.sqrt(seg2[j]))
        lateral = float((d[j, 0] * (y - py[j]) - d[j, 1] * (x - px[j])) / np.sqrt(seg2[j]))
        return s, lateral


@dataclass
class WorldMap:
    map_id: str
    features: list[MapFeature]
    paths: list[LanePath]
    box_half: float
    extent: float
    conflicts: np.ndarray | None = field(default=None)  # [P, P] paths whose box segments come close
    lane_width: float = 3.5
    speed_limits: tuple[float, ...] = (SPEED_LIMIT_MPS,) * 4  # each arm's legal limit

    def __post_init__(self):
        for i, p in enumerate(self.paths):
            p.index = i
        inside = [p.points[(p.s >= p.box_s[0] - 1) & (p.s <= p.box_s[1] + 1)] for p in self.paths]
        n = len(self.paths)
        self.conflicts = np.zeros((n, n), bool)
        for i in range(n):
            for j in range(n):
                d = np.linalg.norm(inside[i][:, None] - inside[j][None], axis=2)
                self.conflicts[i, j] = i == j or d.min() < 3.0

    def to_message(self, version: int = 1) -> MapData:
        return MapData(schema_version=SCHEMA_VERSION, map_id=self.map_id, map_version=version, features=self.features)


def _turn(turn_rad: float, radius: float, ramp: float = TURN_RAMP_M, step: float = 0.05) -> np.ndarray:
    """A turn's points in its start frame (at the origin, heading +x): a clothoid of length `ramp` up
    to the curvature 1/radius, an arc, and a clothoid back to straight, turning turn_rad (left +)."""
    arc = abs(turn_rad) * radius - ramp  # the turn angle is kappa * (ramp + arc)
    if arc < 0:
        raise ValueError(f"a {math.degrees(turn_rad):.0f} degree turn of radius {radius} m has no room for its ramps")
    total = 2 * ramp + arc
    s = np.linspace(0.0, total, max(3, int(math.ceil(total / step)) + 1))
    kappa = math.copysign(1.0 / radius, turn_rad) * np.clip(np.minimum(s, total - s) / ramp, 0.0, 1.0)
    ds = np.diff(s)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    return np.stack([x, y], axis=1)


def _corner_distance(radius: float) -> float:
    """From a square turn's start to the corner where its two straight lines meet."""
    return float(_turn(math.pi / 2, radius)[-1, 0])


def _radius_for(corner_m: float) -> float:
    """The square turn's radius whose start lies corner_m before the corner (bisection)."""
    lo, hi = TURN_RAMP_M / (math.pi / 2) + 1e-6, 4.0 * corner_m
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _corner_distance(mid) < corner_m else (lo, mid)
    return 0.5 * (lo + hi)


def _connect(lane_in: np.ndarray, lane_out: np.ndarray, turn: str, corner_m: float) -> tuple[np.ndarray, int, int]:
    """A route through the box: lane_in, then a straight run or a square turn that starts corner_m
    before the corner of the two lanes' lines, then lane_out. Returns the 1 m points and the indices
    (in the points before resampling) where the turn starts and ends."""
    p0, p3 = lane_in[-1], lane_out[0]
    d0 = (lane_in[-1] - lane_in[-2]) / np.linalg.norm(lane_in[-1] - lane_in[-2])
    d3 = (lane_out[1] - lane_out[0]) / np.linalg.norm(lane_out[1] - lane_out[0])
    if turn == "straight":
        start, end = p0, p3
        link = p0 + (p3 - p0) * np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(p3 - p0) / 0.25)))[:, None]
    else:
        # the corner: p0 + t d0 = p3 - u d3
        t, _ = np.linalg.solve(np.stack([d0, d3], axis=1), p3 - p0)
        corner = p0 + t * d0
        start, end = corner - corner_m * d0, corner + corner_m * d3
        local = _turn(math.pi / 2 if turn == "left" else -math.pi / 2, _radius_for(corner_m))
        c, s = d0
        link = start + local @ np.array([[c, s], [-s, c]])
    before = lane_in[(lane_in - start) @ d0 < -1e-6]
    after = lane_out[(lane_out - end) @ d3 > 1e-6]
    raw = np.concatenate([before, link, after])
    return raw, len(before), len(before) + len(link) - 1


def build_map(
    rng: np.random.Generator,
    map_polygons: int = 300,
    lanes_per_dir: int = 2,
    lane_width: float = 3.5,
    arm_length: float = 150.0,
) -> WorldMap:
    """An all-way-stop intersection; arms ease into a curve after 25 m. ~map_polygons polygons in all."""
    k, w = lanes_per_dir, lane_width
    half = k * w  # intersection box half-size
    cw_in, cw_out, stop_at = half + 0.5, half + 3.5, half + 4.0
    arms = []
    for a in range(4):
        theta = a * math.pi / 2
        kappa = float(rng.uniform(-1 / 90, 1 / 90)) if rng.random() < 0.7 else 0.0
        s = np.arange(0.0, arm_length + 1e-9, 1.0)
        u = np.clip(s - ARM_CURVE_FROM_M, 0.0, None)
        ramped = np.where(u < ARM_CURVE_RAMP_M, u**2 / (2 * ARM_CURVE_RAMP_M), u - ARM_CURVE_RAMP_M / 2)
        psi = theta + kappa * ramped
        steps = np.stack([np.cos(psi), np.sin(psi)], axis=1)
        centre = np.concatenate(
            [
                [[half * math.cos(theta), half * math.sin(theta)]],
                half * np.array([[math.cos(theta), math.sin(theta)]]) + np.cumsum(steps[:-1], axis=0),
            ]
        )
        arms.append(centre)
    limits = [float(v) for v in rng.choice(SPEED_LIMITS_MPS, size=4)]
    fixed = 1 + 4 + 4 * k + 4  # intersection, crosswalks, stop lines, kerb fillets
    per_lane = max(1, math.ceil((map_polygons - fixed) / (4 * 2 * k)))
    features: list[MapFeature] = []
    fid = iter(range(1, 1 << 30))

    def poly(layer: MapLayer, pts: np.ndarray) -> None:
        features.append(MapFeature(id=next(fid), layer=layer, kind="polygon", points=points_to_bytes(pts)))

    poly("INTERSECTION", np.array([[-half, -half], [half, -half], [half, half], [-half, half]], float))
    outbound: list[list[np.ndarray]] = []
    inbound: list[list[np.ndarray]] = []
    for a, centre in enumerate(arms):
        nrm = _normals(centre)
        outs, ins = [], []
        for i in range(k):
            off_out, off_in = -(i + 0.5) * w, (i + 0.5) * w
            outs.append(centre + nrm * off_out)
            ins.append((centre + nrm * off_in)[::-1])  # towards the intersection
            for lo_off, hi_off in ((-(i + 1) * w, -i * w), (i * w, (i + 1) * w)):
                edges = np.array_split(np.arange(len(centre)), per_lane)
                for idx in edges:
                    idx = np.arange(max(idx[0] - 1, 0), idx[-1] + 1)  # overlap one point: no seams
                    if len(idx) < 2:
                        continue
                    left, right = centre[idx] + nrm[idx] * hi_off, centre[idx] + nrm[idx] * lo_off
                    poly("LANE", np.concatenate([right, left[::-1]]))
        outbound.append(outs)
        inbound.append(ins)
        theta = a * math.pi / 2
        u = np.array([math.cos(theta), math.sin(theta)])
        v = np.array([-u[1], u[0]])
        poly(
            "CROSSWALK",
            np.array([u * cw_in - v * half, u * cw_out - v * half, u * cw_out + v * half, u * cw_in + v * half]),
        )
        for i in range(k):  # inbound lanes lie on the arm's left (+v) side
            lo, hi = i * w + 0.15, (i + 1) * w - 0.15
            poly(
                "STOP_LINE",
                np.array(
                    [
                        u * stop_at + v * lo,
                        u * (stop_at + 0.5) + v * lo,
                        u * (stop_at + 0.5) + v * hi,
                        u * stop_at + v * hi,
                    ]
                ),
            )
    # Right-hand traffic: an arm's inbound lanes run towards -u, so arm a+1 lies to their right.
    # Left turns leave from the inner lane (0), right turns from the kerb lane (k-1); both start
    # before the box, far enough for a radius of about RIGHT_TURN_RADIUS_M.
    left_corner = half + 0.5 * w + LEFT_TURN_EARLY_M  # from the turn's start to where the inner lanes' lines meet
    right_corner = _corner_distance(RIGHT_TURN_RADIUS_M)
    paths = []
    for a in range(4):
        for i in range(k):
            lane_in = inbound[a][i]
            for b, turn in (((a + 2) % 4, "straight"), ((a + 1) % 4, "right"), ((a + 3) % 4, "left")):
                if turn == "right" and i != k - 1 or turn == "left" and i != 0:
                    continue
                raw, i0, i1 = _connect(lane_in, outbound[b][i], turn, right_corner if turn == "right" else left_corner)
                pts = _resample(raw, 1.0)
                path = LanePath(pts, 0.0, (0.0, 0.0), lane_in=(a, i), lane_out=(b, i), turn=turn)
                s_in = float(path.s[np.argmin(np.linalg.norm(pts - raw[i0], axis=1))])
                s_out = float(path.s[np.argmin(np.linalg.norm(pts - raw[i1], axis=1))])
                from_centre = float(abs(raw[i0] @ np.array([math.cos(a * math.pi / 2), math.sin(a * math.pi / 2)])))
                path.stop_s, path.box_s = s_in - (stop_at - from_centre), (s_in, s_out)
                path.set_limits(limits[a], limits[b])
                paths.append(path)
                if turn == "right":  # the kerb fillet: the corner up to the turn's inner edge
                    turn_pts = raw[i0 : i1 + 1]
                    edge = turn_pts - _normals(turn_pts) * (w / 2)
                    u_a = np.array([math.cos(a * math.pi / 2), math.sin(a * math.pi / 2)])
                    u_b = np.array([math.cos(b * math.pi / 2), math.sin(b * math.pi / 2)])
                    poly("INTERSECTION", np.concatenate([edge[::8], edge[-1:], [half * (u_a + u_b)]]))
    return WorldMap(
        map_id=f"synth-{int(rng.integers(1 << 30)):08x}",
        features=features,
        paths=paths,
        box_half=half,
        extent=arm_length + half,
        lane_width=w,
        speed_limits=tuple(limits),
    )


@dataclass
class _Vehicle:
    id: int
    path: LanePath
    s: float
    v: float
    v0: float
    length: float
    width: float
    state: str = "approach"  # approach -> wait -> cross -> free
    wait_s: float = 0.0
    arrival: float = 0.0


@dataclass
class _Pedestrian:
    id: int
    a: np.ndarray
    b: np.ndarray
    u: float  # position along a->b in [0, 1]
    speed: float
    direction: int = 1


@dataclass
class SceneSample:
    scene: Scene
    future: np.ndarray  # [80, 2] ego future at 0.1..8.0 s in this scene's ego frame
    time_s: float
    future_valid: bool = True  # False when the ego's route restarted inside the future window


class Simulator:
    """Steps the synthetic world at SIM_HZ."""

    def __init__(
        self,
        seed: int = 0,
        vehicles: int = 16,
        pedestrians: int = 6,
        map_polygons: int = 300,
        ego_before_stop_m: tuple[float, float] | None = None,
    ):
        self.rng = np.random.default_rng(seed)
        self.map = build_map(self.rng, map_polygons)
        self.t = 0.0
        self.vehicles: list[_Vehicle] = []
        self.peds: list[_Pedestrian] = []
        self._next_id = 1
        self.ego_epoch = 0  # bumps when the ego's route ends and it starts a new one
        ego_path = self.map.paths[int(self.rng.integers(len(self.map.paths)))]
        if ego_before_stop_m is None:  # anywhere on the approach, 40 m from either end
            ego_s = float(self.rng.uniform(40.0, ego_path.stop_s - 40.0))
        else:  # near the stop line: the stop, the wait and the start all fall inside a sequence
            ego_s = ego_path.stop_s - float(self.rng.uniform(*ego_before_stop_m))
        self.ego = _Vehicle(
            0,
            ego_path,
            ego_s,
            min(float(self.rng.uniform(4, 10)), ego_path.legal_at(ego_s)),
            float(self.rng.uniform(9, 12)),
            EGO_LENGTH_M,
            EGO_WIDTH_M,
        )
        self.external_ego: tuple[float, float, float] | None = None  # closed loop: the ego's pose comes from outside
        self.recovery: Recovery | None = None  # training: the ego pushed off its lane centre (displace)
        self._drift_from_s = 0.0  # the ego's arc length where the push began
        self.vehicles.append(self.ego)
        for _ in range(vehicles):
            self._spawn_vehicle(initial=True)
        for _ in range(pedestrians):
            self._spawn_pedestrian()

    # --- population -------------------------------------------------------------------------
    def _spawn_vehicle(self, initial: bool) -> None:
        for _ in range(20):
            path = self.map.paths[int(self.rng.integers(len(self.map.paths)))]
            s = float(self.rng.uniform(0.0, path.length - 20)) if initial else 0.0
            x, y, _ = path.at(s)
            if all(math.hypot(x - px, y - py) > 12.0 for px, py, _ in (o.path.at(o.s) for o in self.vehicles)):
                v = _Vehicle(
                    self._next_id,
                    path,
                    s,
                    float(self.rng.uniform(0, 8)),
                    float(self.rng.uniform(8, 13)),
                    float(self.rng.uniform(4.2, 5.5)),
                    float(self.rng.uniform(1.8, 2.2)),
                )
                if s + v.length / 2 > path.stop_s - 3.0:  # spawned at or past its stop line
                    v.state = "free"
                self._next_id += 1
                self.vehicles.append(v)
                return

    def _spawn_pedestrian(self) -> None:
        crosswalks = [f for f in self.map.features if f.layer == "CROSSWALK"]
        cw = np.frombuffer(crosswalks[int(self.rng.integers(len(crosswalks)))].points, "<f4").reshape(-1, 2)
        mid_a, mid_b = (cw[0] + cw[1]) / 2, (cw[2] + cw[3]) / 2
        self.peds.append(
            _Pedestrian(
                self._next_id,
                mid_a.astype(float),
                mid_b.astype(float),
                float(self.rng.uniform(0, 1)),
                float(self.rng.uniform(0.9, 1.6)),
                int(self.rng.choice([-1, 1])),
            )
        )
        self._next_id += 1

    # --- dynamics ---------------------------------------------------------------------------
    def _obstacles(self) -> np.ndarray:
        pts = [self.pose_of(v)[:2] for v in self.vehicles]
        pts += [tuple(p.a + (p.b - p.a) * p.u) for p in self.peds]
        return np.array(pts, dtype=float).reshape(-1, 2)

    def _leader_gap(self, idx: int, veh: _Vehicle, obstacles: np.ndarray) -> tuple[float, float]:
        """Gap (m) and speed of the nearest obstacle on the path ahead (inf if none)."""
        s_ahead = veh.s + np.arange(1.0, 60.0, 1.0)
        s_ahead = s_ahead[s_ahead <= veh.path.length]
        if len(s_ahead) == 0:
            return math.inf, 0.0
        ahead = np.stack(
            [
                np.interp(s_ahead, veh.path.s, veh.path.points[:, 0]),
                np.interp(s_ahead, veh.path.s, veh.path.points[:, 1]),
            ],
            axis=1,
        )
        others = np.delete(obstacles, idx, axis=0)
        if len(others) == 0:
            return math.inf, 0.0
        d = np.linalg.norm(others[:, None, :] - ahead[None, :, :], axis=2)  # [O, A]
        hit = d.min(axis=0) < 1.8
        if not hit.any():
            return math.inf, 0.0
        j = int(np.argmax(hit))
        k = int(np.argmin(d[:, j]))
        original = k + (1 if k >= idx else 0)
        other_speed = self.vehicles[original].v if original < len(self.vehicles) else 0.0
        return float(s_ahead[j] - veh.s - veh.length), other_speed

    @staticmethod
    def _idm(v: float, v0: float, gap: float, v_lead: float) -> float:
        free = 1 - (v / max(v0, 0.1)) ** IDM_DELTA
        if not math.isfinite(gap):
            return IDM_A * free
        s_star = IDM_S0 + max(0.0, v * IDM_T + v * (v - v_lead) / (2 * math.sqrt(IDM_A * IDM_B)))
        return IDM_A * (free - (s_star / max(gap, 0.1)) ** 2)

    def _may_cross(self, veh: _Vehicle, crossing: list[_Vehicle], waiting: list[_Vehicle]) -> bool:
        """All-way stop: go when no conflicting path is in the box and no conflicting car came first."""
        conflicts = self.map.conflicts
        assert conflicts is not None  # computed when the map is built
        me = veh.path.index
        if any(conflicts[me, c.path.index] for c in crossing):
            return False
        return not any(conflicts[me, w.path.index] and w.arrival < veh.arrival for w in waiting if w is not veh)

    def step(self) -> None:
        obstacles = self._obstacles()
        crossing = [v for v in self.vehicles if v.state == "cross"]
        waiting = [v for v in self.vehicles if v.state == "wait"]
        for i, veh in enumerate(self.vehicles):
            if veh is self.ego and self.external_ego is not None:
                continue  # driven from outside (set_ego); its right-of-way state follows its pose
            gap, v_lead = self._leader_gap(i, veh, obstacles)
            lawful = veh is self.ego  # the expert keeps to the limits; other drivers may not
            v0 = min(veh.v0, veh.path.legal_at(veh.s)) if lawful else veh.v0
            if veh.state in ("approach", "wait"):
                to_line = veh.path.stop_s - (veh.s + veh.length / 2)  # front bumper to stop line
                if to_line + IDM_S0 < gap:  # the stop line acts as a standing leader
                    gap, v_lead = to_line + IDM_S0, 0.0
                if veh.state == "approach" and to_line < 1.5 and veh.v < 0.5:
                    veh.state, veh.arrival = "wait", self.t
                if veh.state == "wait":
                    veh.wait_s += SIM_DT
                    if veh.wait_s >= STOP_DWELL_S and self._may_cross(veh, crossing, waiting):
                        veh.state = "cross"
                        crossing.append(veh)
                        gap, v_lead = self._leader_gap(i, veh, obstacles)
            acc = min(self._idm(veh.v, v0, gap, v_lead), veh.path.approach_accel(veh.s, veh.v, lawful))
            if veh.state == "wait":
                acc = min(acc, -veh.v / SIM_DT)
            acc = float(np.clip(acc, -6.0, IDM_A))
            veh.v = max(0.0, veh.v + acc * SIM_DT)
            veh.s += veh.v * SIM_DT
            if veh.state == "cross" and veh.s > veh.path.box_s[1] + veh.length:
                veh.state = "free"
        for p in self.peds:
            length = float(np.linalg.norm(p.b - p.a))
            p.u += p.direction * p.speed * SIM_DT / max(length, 1e-3)
            if not 0.0 <= p.u <= 1.0:
                p.direction *= -1
                p.u = min(max(p.u, 0.0), 1.0)
        done = [v for v in self.vehicles if v is not self.ego and v.s >= v.path.length - 1.0]
        for v in done:
            self.vehicles.remove(v)
            self._spawn_vehicle(initial=False)
        if self.external_ego is None and self.ego.s >= self.ego.path.length - 1.0:  # the route ends: a new one
            self.ego.path = self.map.paths[int(self.rng.integers(len(self.map.paths)))]
            self.ego.s, self.ego.state = 0.0, "approach"
            self.ego.v = min(self.ego.v, self.ego.path.legal_at(0.0))  # a lawful start on the new arm
            self.ego_epoch += 1
            self.recovery = None
        self.t += SIM_DT

    # --- closed loop --------------------------------------------------------------------------
    def set_ego(self, x: float, y: float, yaw: float, speed: float) -> None:
        """Place the ego where a vehicle model drove it (its rear axle's pose): the other vehicles see
        its box there, as a leader and at the all-way stop (waiting once stopped at its line, crossing
        once past it)."""
        ego = self.ego
        cx, cy, _ = box_centre((x, y, yaw))
        ego.s, _ = ego.path.project(cx, cy, ego.s)
        ego.v = speed
        self.external_ego = (cx, cy, yaw)
        front_to_line = ego.path.stop_s - (ego.s + ego.length / 2)
        if ego.state == "approach" and front_to_line < 1.5 and speed < 0.5:
            ego.state, ego.arrival = "wait", self.t
        if ego.state in ("approach", "wait") and front_to_line < -0.5:
            ego.state = "cross"  # past its stop line, stopped there or not
        if ego.state == "cross" and ego.s > ego.path.box_s[1] + ego.length:
            ego.state = "free"

    def displace(self, recovery: Recovery) -> None:
        """Push the ego off its lane centre from here on (world.recovery): its offset follows the
        arc length it travels, and its speed changes by the push's at once."""
        self.recovery, self._drift_from_s = recovery, self.ego.s
        self.ego.v = max(0.0, self.ego.v + recovery.speed_mps)

    def take_over(self, x: float, y: float, yaw: float, speed: float, return_m: float) -> None:
        """Hand the ego back to its rule driver at a state another driver left it in (its rear axle's
        pose and speed): along its route from the projection there, at that speed, its stop line still
        ahead of it if its front is; and steered back to the lane centre over `return_m` from the
        offset and heading error it has there (world.recovery's return). Labels the states a policy
        visits (DAgger)."""
        ego = self.ego
        cx, cy, _ = box_centre((x, y, yaw))
        ego.s, offset = ego.path.project(cx, cy, ego.s)
        ego.v, self.external_ego = max(0.0, speed), None
        front_to_line = ego.path.stop_s - (ego.s + ego.length / 2)
        if ego.state == "wait" and front_to_line > 1.5 or ego.state in ("cross", "free") and front_to_line > 0.5:
            ego.state = "approach"  # short of where it stops: it drives up to its line and stops there
        elif ego.state in ("approach", "wait") and front_to_line < -0.5:
            ego.state = "cross"  # past its line: it goes on
        error = (yaw - ego.path.at(ego.s)[2] + math.pi) % (2 * math.pi) - math.pi
        self.recovery = Recovery(offset, error, 0.0, 0.0, 1e-3, return_m)  # a 1 mm push, already past its peak
        self._drift_from_s = ego.s - 2e-3

    def drift_s(self) -> float:
        """The arc length the ego has travelled since its push began (0 where it was not pushed)."""
        return self.ego.s - self._drift_from_s if self.recovery is not None else 0.0

    def pose_of(self, veh: _Vehicle) -> tuple[float, float, float]:
        """A vehicle's box centre and heading."""
        if veh is self.ego and self.external_ego is not None:
            return self.external_ego
        if veh is self.ego and self.recovery is not None:
            offset, slope, _ = self.recovery.state(self.drift_s())
            return offset_pose(veh.path, veh.s, offset, slope)
        return veh.path.at(veh.s)

    # --- observation ------------------------------------------------------------------------
    def ego_pose(self) -> tuple[float, float, float]:
        """The ego's rear axle and heading: the pose a scene carries."""
        return rear_axle(self.pose_of(self.ego))

    def observe(self, seq: int, vehicle_id: str) -> Scene:
        ex, ey, eyaw = self.ego_pose()
        path = self.ego.path
        near = np.abs(path.s - self.ego.s) <= 120.0
        header = Header(
            schema_version=SCHEMA_VERSION,
            vehicle_id=vehicle_id,
            seq=seq,
            capture_time_ns=BASE_TIME_NS + int(round(self.t * 1e9)),
            map_id=self.map.map_id,
            map_version=1,
        )
        return Scene(
            header=header,
            ego=Pose(ex, ey, eyaw),
            agents=self.agents(),
            route=points_to_bytes(path.points[near]),
            route_speed_limits=speeds_to_bytes(path.legal[near]),
        )

    def agents(self) -> list[Agent]:
        """Every vehicle but the ego, then every pedestrian, as a scene carries them."""
        agents = []
        for v in self.vehicles:
            if v is self.ego:
                continue
            x, y, yaw = self.pose_of(v)
            agents.append(
                Agent(
                    id=v.id,
                    type="vehicle",
                    x=x,
                    y=y,
                    yaw=yaw,
                    length=v.length,
                    width=v.width,
                    vx=v.v * math.cos(yaw),
                    vy=v.v * math.sin(yaw),
                )
            )
        for p in self.peds:
            d = (p.b - p.a) * p.direction
            yaw = math.atan2(d[1], d[0])
            x, y = p.a + (p.b - p.a) * p.u
            agents.append(
                Agent(
                    id=p.id,
                    type="pedestrian",
                    x=float(x),
                    y=float(y),
                    yaw=yaw,
                    length=0.6,
                    width=0.6,
                    vx=p.speed * math.cos(yaw),
                    vy=p.speed * math.sin(yaw),
                )
            )
        return agents


def offset_pose(path: LanePath, s: float, offset: float, slope: float) -> tuple[float, float, float]:
    """The box centre `offset` left of the path at arc length s, heading along the offset's slope."""
    x, y, heading = path.at(s)
    return x - offset * math.sin(heading), y + offset * math.cos(heading), heading + math.atan(slope)


def rear_axle(centre: tuple[float, float, float]) -> tuple[float, float, float]:
    cx, cy, yaw = centre
    c = EGO_REAR_AXLE_TO_CENTER_M
    return cx - c * math.cos(yaw), cy - c * math.sin(yaw), yaw


def box_centre(rear: tuple[float, float, float]) -> tuple[float, float, float]:
    """rear_axle's inverse: the box centre and heading of a rear axle's pose."""
    x, y, yaw = rear
    c = EGO_REAR_AXLE_TO_CENTER_M
    return x + c * math.cos(yaw), y + c * math.sin(yaw), yaw


def world_to_ego(points: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - (x, y)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _stride(rate_hz: float) -> int:
    steps = SIM_HZ / rate_hz if rate_hz > 0 else 0
    if steps < 1 or abs(steps - round(steps)) > 1e-9:
        raise ValueError(f"rate {rate_hz} Hz must divide the simulation rate of {SIM_HZ} Hz (e.g. 2, 5, 10, 20)")
    return int(round(steps))


def generate(
    seed: int = 0,
    count: int = 40,
    rate_hz: float = 2.0,
    vehicle_id: str = DEFAULT_VEHICLE,
    vehicles: int = 16,
    pedestrians: int = 6,
    map_polygons: int = 300,
    warmup_s: float = 5.0,
    ego_before_stop_m: tuple[float, float] | None = None,
    recovery: Recovery | bool = False,
) -> tuple[WorldMap, list[SceneSample]]:
    """A scene sequence at `rate_hz` with the ego's ground-truth futures. `recovery` (True: drawn from
    the seed) pushes the ego off its lane centre; a frame inside the drift gets the driver's return
    from there as its future."""
    stride = _stride(rate_hz)
    sim = Simulator(seed, vehicles, pedestrians, map_polygons, ego_before_stop_m)
    push = Recovery.draw(seed) if recovery is True else recovery or None
    warm = int(warmup_s * SIM_HZ)
    push_step = int(round((warmup_s + push.start_s) * SIM_HZ)) if push else None

    def advance(step: int) -> None:
        if push is not None and step == push_step:
            sim.displace(push)
        sim.step()

    for k in range(warm):
        advance(k)
    future_stride = int(round(FUTURE_DT * SIM_HZ))
    total = (count - 1) * stride + FUTURE_POINTS * future_stride + 1
    poses, epochs, scenes, arc, paths = [], [], {}, [], []
    for k in range(total):
        if k % stride == 0 and k // stride < count:
            scenes[k] = (sim.observe(seq=k // stride, vehicle_id=vehicle_id), sim.t, sim.drift_s())
        poses.append(sim.ego_pose())
        epochs.append(sim.ego_epoch)
        arc.append(sim.ego.s)
        paths.append(sim.ego.path)
        advance(warm + k)
    poses_xy = np.array([p[:2] for p in poses])
    samples = []
    for k, (scene, t, drift) in scenes.items():
        end = k + future_stride * FUTURE_POINTS
        steps = slice(k + future_stride, end + 1, future_stride)
        valid = epochs[end] == epochs[k]  # the ego was not respawned within the 8 s future
        fut = poses_xy[steps]
        if push is not None and valid and push.drifting(drift):
            fut = _returning(paths[k], push, drift, np.array(arc[steps]) - arc[k], arc[steps])
        samples.append(SceneSample(scene, world_to_ego(fut, poses[k]).astype(np.float32), t, valid))
    return sim.map, samples


def _returning(path: LanePath, push: Recovery, drift: float, ahead: np.ndarray, arc) -> np.ndarray:
    """The ego's rear axle along its future arc lengths, had its driver started back from `drift`."""
    offsets, slopes = push.return_from(drift, ahead)
    return np.array([rear_axle(offset_pose(path, s, d, m))[:2] for s, d, m in zip(arc, offsets, slopes)])


def iter_scenes(
    seed: int = 0,
    rate_hz: float = 10.0,
    vehicle_id: str = DEFAULT_VEHICLE,
    vehicles: int = 16,
    pedestrians: int = 6,
    map_polygons: int = 300,
    warmup_s: float = 5.0,
    base_time_ns: int | None = None,
):
    """(WorldMap, endless Scene iterator) for live publishing; capture times start at base_time_ns."""
    stride = _stride(rate_hz)
    sim = Simulator(seed, vehicles, pedestrians, map_polygons)
    for _ in range(int(warmup_s * SIM_HZ)):
        sim.step()
    t0 = sim.t
    offset = (base_time_ns if base_time_ns is not None else BASE_TIME_NS + int(round(t0 * 1e9))) - int(round(t0 * 1e9))

    def scenes():
        seq = 0
        while True:
            scene = sim.observe(seq=seq, vehicle_id=vehicle_id)
            scene.header.capture_time_ns += offset - BASE_TIME_NS
            yield scene
            seq += 1
            for _ in range(stride):
                sim.step()

    return sim.map, scenes()
