"""Autoware's messages and ours: objects, odometry, route and a Lanelet2 map become the scene and the map
the rasterizer draws; a plan becomes an autoware_planning_msgs/Trajectory in the map frame.

Conventions (docs/ros2.md has the field-by-field table):
- positions are in the `map` frame, metres; Autoware's base_link is the rear axle, as our ego pose is;
- an object's twist is in its own frame (x forward), so the world velocity turns by its yaw;
- classification: the most probable label; CAR, TRUCK, BUS, TRAILER, MOTORCYCLE -> vehicle, BICYCLE ->
  cyclist, PEDESTRIAN -> pedestrian, the rest -> other; dimensions from the shape (a cylinder's
  diameter, a polygon's extent);
- the map: lanelets are LANE polygons (left bound, then the right bound reversed), lanelets with a
  turn_direction and intersection_area polygons are INTERSECTION, crosswalk lanelets are CROSSWALK,
  stop_line line strings are STOP_LINE; the route is the centreline of its preferred lanelets in order,
  with their `speed_limit` (km/h, Autoware's lanelet attribute) as the route's limits where every one
  of them has it.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from tiwm.io.scene.schema import (
    MAX_SPEED_MPS,
    SCHEMA_VERSION,
    Agent,
    AgentType,
    Header,
    MapData,
    MapFeature,
    Pose,
    Scene,
    Twist,
    points_to_bytes,
    speeds_to_bytes,
)

from . import types as T
from .types import Ros2Error

VEHICLE_LABELS = {1, 2, 3, 4, 5}
LABEL_TYPES: dict[int, AgentType] = {6: "cyclist", 7: "pedestrian"}
STOP_LINE_WIDTH_M = 0.5
ROUTE_STEP_M = 1.0
MAP_VERSION = 1


# --- small helpers --------------------------------------------------------------------------------
def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def to_stamp(ns: int):
    return T.message("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def yaw_of(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def quaternion(yaw: float):
    return T.message("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _uuid_id(uuid) -> int:
    return int.from_bytes(bytes(np.asarray(uuid.uuid, np.uint8))[:6], "little")


def _dimensions(shape) -> tuple[float, float]:
    if shape.type == 2 and len(shape.footprint.points):  # POLYGON: its extent
        pts = np.array([(p.x, p.y) for p in shape.footprint.points])
        return float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1]))
    return float(shape.dimensions.x), float(shape.dimensions.y)


# --- objects and odometry in --------------------------------------------------------------------------
def agents(objects, tracked: bool = False) -> list[Agent]:
    """PredictedObjects (or TrackedObjects) as scene agents, in the map frame."""
    out = []
    for obj in objects.objects:
        k = obj.kinematics
        pose = (k.pose_with_covariance if tracked else k.initial_pose_with_covariance).pose
        twist = (k.twist_with_covariance if tracked else k.initial_twist_with_covariance).twist
        yaw = yaw_of(pose.orientation)
        label = max(obj.classification, key=lambda c: c.probability).label if obj.classification else 0
        length, width = _dimensions(obj.shape)
        kind: AgentType = "vehicle" if label in VEHICLE_LABELS else LABEL_TYPES.get(label, "other")
        c, s = math.cos(yaw), math.sin(yaw)
        tx, ty = float(twist.linear.x), float(twist.linear.y)
        out.append(
            Agent(
                id=_uuid_id(obj.object_id),
                type=kind,
                x=float(pose.position.x),
                y=float(pose.position.y),
                yaw=yaw,
                length=length,
                width=width,
                vx=c * tx - s * ty,
                vy=s * tx + c * ty,
            )
        )
    return out


def ego_pose(odometry) -> Pose:
    p = odometry.pose.pose
    return Pose(float(p.position.x), float(p.position.y), yaw_of(p.orientation))


def ego_motion(odometry) -> tuple[float, float]:
    """(speed along x, yaw rate) of base_link: Odometry's twist is in its child frame."""
    tw = odometry.twist.twist
    return float(tw.linear.x), float(tw.angular.z)


def extrapolated(pose: Pose, motion: tuple[float, float], dt_s: float) -> Pose:
    """The pose dt_s later at constant speed and yaw rate (an odometry a few ms off the objects' stamp)."""
    v, w = motion
    yaw = pose.yaw + 0.5 * w * dt_s
    return Pose(pose.x + v * math.cos(yaw) * dt_s, pose.y + v * math.sin(yaw) * dt_s, pose.yaw + w * dt_s)


def scene(
    vehicle: str,
    seq: int,
    capture_ns: int,
    ego: Pose,
    objects: list[Agent],
    route: Route,
    map_id: str,
    motion: tuple[float, float] | None = None,
) -> Scene:
    """The scene the runtime plans from; `motion` (odometry's speed and yaw rate) becomes its twist,
    which the plan check compares the plan's start with, and the route's limits cap the plan's speed
    (the raster sees neither)."""
    header = Header(SCHEMA_VERSION, vehicle, seq, capture_ns, map_id, MAP_VERSION)
    twist = Twist(*motion) if motion is not None else None
    limits = None if route.speed_limits is None else speeds_to_bytes(route.speed_limits)
    return Scene(header, ego, objects, points_to_bytes(route.points), twist, limits)


class Route(NamedTuple):
    """A route's centreline (map frame, metres) and the legal limit from each point on (m/s), or None."""

    points: np.ndarray
    speed_limits: np.ndarray | None


# --- the Lanelet2 map ----------------------------------------------------------------------------------
class Lanelet2Map:
    """A Lanelet2 map read with lanelet2's own reader: the MapData the rasterizer draws, and the
    centrelines a route is made of."""

    def __init__(self, lanelet_map, name: str):
        self.map = lanelet_map
        self.map_id = f"lanelet2-{name}"
        self.data = _map_data(lanelet_map, self.map_id)
        self._centres = {ll.id: np.array([(p.x, p.y) for p in ll.centerline], float) for ll in lanelet_map.laneletLayer}
        self._limits = {ll.id: _speed_limit(ll) for ll in lanelet_map.laneletLayer}

    @classmethod
    def from_file(cls, path: Path, origin: tuple[float, float] = (0.0, 0.0)) -> Lanelet2Map:
        """An OSM (or lanelet2 .bin) file; OSM coordinates projected from `origin` (lat, lon) with a
        local Cartesian projection."""
        import lanelet2.io
        from lanelet2.io import Origin
        from lanelet2.projection import LocalCartesianProjector

        try:
            lanelet_map = lanelet2.io.load(str(path), LocalCartesianProjector(Origin(*origin)))
        except Exception as exc:  # lanelet2 raises its own types for unreadable files
            raise Ros2Error("map", f"lanelet2 cannot read {path}: {exc}") from None
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]
        return cls(lanelet_map, digest)

    @classmethod
    def from_bin_message(cls, msg) -> Lanelet2Map:
        """autoware_map_msgs/LaneletMapBin: its data is lanelet2's binary archive (the map, then the id
        counter; lanelet2_extension's toBinMsg writes what lanelet2's BinHandler reads)."""
        import lanelet2.io
        from lanelet2.io import Origin
        from lanelet2.projection import LocalCartesianProjector

        data = bytes(np.asarray(msg.data, np.uint8))
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "map.bin"
            path.write_bytes(data)
            try:
                lanelet_map = lanelet2.io.load(str(path), LocalCartesianProjector(Origin(0.0, 0.0)))
            except Exception as exc:
                raise Ros2Error("map", f"lanelet2 cannot read the LaneletMapBin data: {exc}") from None
        return cls(lanelet_map, hashlib.sha256(data).hexdigest()[:12])

    def route(self, route_msg, step_m: float = ROUTE_STEP_M) -> Route:
        """LaneletRoute: the centrelines of its preferred lanelets, joined in order and resampled, with
        their speed limits where every one of them has one."""
        parts: list[np.ndarray] = []
        limits: list[float | None] = []
        for seg in route_msg.segments:
            lanelet = int(seg.preferred_primitive.id)
            line = self._centres.get(lanelet)
            if line is None:
                raise Ros2Error("route", f"the route names lanelet {seg.preferred_primitive.id}, not in the map")
            parts.append(line if not parts else line[1:])
            limits.append(self._limits[lanelet])
        if not parts:
            raise Ros2Error("route", "the route has no segments")
        joined = np.concatenate(parts)
        points = _resample(joined, step_m)
        if any(v is None for v in limits):
            return Route(points, None)
        # each joined point's lanelet: a shared end point starts the next lanelet, whose limit holds from it
        owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
        owner[np.cumsum([len(p) for p in parts])[:-1] - 1] += 1
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(joined, axis=0), axis=1))])
        along = np.linspace(0.0, s[-1], len(points))  # where _resample put each point
        at = owner[np.clip(np.searchsorted(s, along, side="right") - 1, 0, len(owner) - 1)]
        return Route(points, np.array([limits[i] for i in at], float))


def _speed_limit(lanelet) -> float | None:
    """A lanelet's `speed_limit` attribute (km/h, as Autoware's maps give it) in m/s; None without one."""
    if "speed_limit" not in lanelet.attributes:
        return None
    text = lanelet.attributes["speed_limit"]
    try:
        kmh = float(text)
    except ValueError:
        raise Ros2Error("map", f"lanelet {lanelet.id} has speed_limit {text!r}, not a number of km/h") from None
    top = MAX_SPEED_MPS * 3.6
    if not 0.0 < kmh <= top:  # NaN too
        raise Ros2Error("map", f"lanelet {lanelet.id} has speed_limit {kmh:g} km/h, outside (0, {top:g}]")
    return kmh / 3.6


def _resample(points: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return points[:1]
    si = np.linspace(0.0, s[-1], max(2, round(s[-1] / step) + 1))  # round: a map's float error never drops a point
    return np.stack([np.interp(si, s, points[:, 0]), np.interp(si, s, points[:, 1])], axis=1)


def _map_data(lanelet_map, map_id: str) -> MapData:
    features: list[MapFeature] = []

    def add(layer: str, kind: str, pts, width: float = 0.0) -> None:
        xy = np.array([(p.x, p.y) for p in pts], float)
        if len(xy) >= 2:
            fid = len(features) + 1
            features.append(MapFeature(fid, layer, kind, points_to_bytes(xy), width))  # type: ignore[arg-type]

    for ll in lanelet_map.laneletLayer:
        subtype = ll.attributes["subtype"] if "subtype" in ll.attributes else "road"
        outline = list(ll.leftBound) + list(ll.rightBound)[::-1]
        if subtype == "crosswalk":
            add("CROSSWALK", "polygon", outline)
            continue
        add("LANE", "polygon", outline)
        if "turn_direction" in ll.attributes:
            add("INTERSECTION", "polygon", outline)
    for area in lanelet_map.polygonLayer:
        if "type" in area.attributes and area.attributes["type"] == "intersection_area":
            add("INTERSECTION", "polygon", list(area))
    for ls in lanelet_map.lineStringLayer:
        if "type" in ls.attributes and ls.attributes["type"] == "stop_line":
            add("STOP_LINE", "polyline", list(ls), STOP_LINE_WIDTH_M)
    return MapData(SCHEMA_VERSION, map_id, MAP_VERSION, features)


# --- the plan out ----------------------------------------------------------------------------------------
def trajectory(
    points: np.ndarray,
    headings: np.ndarray,
    dt: float,
    ego: Pose,
    capture_ns: int,
    speeds: np.ndarray,
    accels: np.ndarray,
    frame_id: str = "map",
):
    """An autoware_planning_msgs/Trajectory: each point moved from the ego frame to the map frame, its
    heading as a quaternion, time_from_start from the scene's capture, speed and acceleration along
    the path (Autoware's controllers read longitudinal_velocity_mps and acceleration_mps2)."""
    M = T.message
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    xs = ego.x + c * points[:, 0] - s * points[:, 1]
    ys = ego.y + s * points[:, 0] + c * points[:, 1]
    yaws = ego.yaw + np.asarray(headings, float)
    rates = np.gradient(np.unwrap(yaws), dt)
    out = []
    for i in range(len(points)):
        t_ns = int(round((i + 1) * dt * 1e9))
        out.append(
            M("autoware_planning_msgs/msg/TrajectoryPoint")(
                time_from_start=M("builtin_interfaces/msg/Duration")(sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                pose=M("geometry_msgs/msg/Pose")(
                    position=M("geometry_msgs/msg/Point")(x=float(xs[i]), y=float(ys[i]), z=0.0),
                    orientation=quaternion(float(yaws[i])),
                ),
                longitudinal_velocity_mps=float(speeds[i]),
                lateral_velocity_mps=0.0,
                acceleration_mps2=float(accels[i]),
                heading_rate_rps=float(rates[i]),
                front_wheel_angle_rad=0.0,
                rear_wheel_angle_rad=0.0,
            )
        )
    header = M("std_msgs/msg/Header")(stamp=to_stamp(capture_ns), frame_id=frame_id)
    return M(T.TRAJECTORY)(header=header, points=out)


def diagnostics(stamp: int, state: str, values: dict[str, object], name: str = "tiwm_runtime: planning"):
    """diagnostic_msgs/DiagnosticArray: the runtime's state as the level (OK while planning, WARN
    when degraded or warming, ERROR when stale or faulted), its counters and the gate's as values."""
    M = T.message
    level = {"ACTIVE": 0, "DEGRADED": 1, "WARMING": 1, "INIT": 1}.get(state, 2)
    status = M("diagnostic_msgs/msg/DiagnosticStatus")(
        level=level,
        name=name,
        message=state,
        hardware_id="tiwm",
        values=[M("diagnostic_msgs/msg/KeyValue")(key=k, value=str(v)) for k, v in values.items()],
    )
    return M(T.DIAGNOSTICS)(header=M("std_msgs/msg/Header")(stamp=to_stamp(stamp), frame_id=""), status=[status])
