"""A small Autoware world for the ROS 2 tests: a Lanelet2 map made with lanelet2's own API and writer
(a two-lane road in three lanelets each way, a stop line and a crosswalk), and the messages an
Autoware stack publishes over it (odometry, predicted objects, the route), built from the shipped
.msg types.

The road is not axis-aligned: by default it curves gently left (radius 350 m) from a heading of 35
degrees, its map origin in the southern hemisphere; `Road(curvature_per_m=0)` is straight. Its
arc length s runs from -100 m to 200 m; the ego drives the right lane from s = -20 m at a constant
speed (0: standing)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiwm.io.ros2 import types as T

ORIGIN = (-33.87, 151.21)  # lat, lon of the map's local Cartesian projection
LANE_W = 3.5
SEGMENTS = ((-100.0, 0.0), (0.0, 100.0), (100.0, 200.0))  # the forward lanelets' extents in s
STOP_S = 60.0
CROSSWALK_S = (64.0, 68.0)
EGO_LANE = -LANE_W / 2  # the forward lane's centre, left of the centreline when positive
EGO_START_S = -20.0


@dataclass(frozen=True)
class Road:
    curvature_per_m: float = 1 / 350
    heading_rad: float = math.radians(35.0)  # at s = 0
    ego_speed_mps: float = 8.0

    def heading(self, s: float) -> float:
        return self.heading_rad + self.curvature_per_m * s

    def at(self, s: float, lateral: float = 0.0) -> tuple[float, float]:
        """The map point s along the centreline and `lateral` to its left."""
        k, h0 = self.curvature_per_m, self.heading_rad
        if abs(k) < 1e-12:
            x, y = s * math.cos(h0), s * math.sin(h0)
        else:
            x = (math.sin(h0 + k * s) - math.sin(h0)) / k
            y = (math.cos(h0) - math.cos(h0 + k * s)) / k
        h = self.heading(s)
        return x - lateral * math.sin(h), y + lateral * math.cos(h)

    def ego_s(self, t: float) -> float:
        return EGO_START_S + self.ego_speed_mps * t

    def ego_at(self, t: float) -> tuple[float, float, float]:
        s = self.ego_s(t)
        return (*self.at(s, EGO_LANE), self.heading(s))

    def yaw_rate(self) -> float:
        """The ego's, on its lane (whose radius differs from the centreline's by the offset)."""
        k = self.curvature_per_m
        return self.ego_speed_mps * k / (1 - k * EGO_LANE)


ROAD = Road()
STRAIGHT = Road(curvature_per_m=0.0, heading_rad=0.0)  # along the map's x axis, for unit tests that read positions


def write_map(path: Path, road: Road = ROAD, speed_limits_kmh: tuple[float, ...] | None = None) -> dict:
    """The map as OSM (lanelet2's writer); the forward lanelet ids in route order. `speed_limits_kmh`,
    one per forward lanelet, become their `speed_limit` attributes (none without)."""
    from lanelet2.core import Lanelet, LaneletMap, LineString3d, Point3d, getId
    from lanelet2.io import Origin, write
    from lanelet2.projection import LocalCartesianProjector

    m = LaneletMap()

    def line(points, **attrs):
        ls = LineString3d(getId(), [Point3d(getId(), x, y, 0.0) for x, y in points])
        for k, v in attrs.items():
            ls.attributes[k] = v
        return ls

    east = []
    for i, (s0, s1) in enumerate(SEGMENTS):
        ss = np.linspace(s0, s1, 21)
        left = line([road.at(s) for s in ss], type="line_thin", subtype="dashed")
        right = line([road.at(s, -LANE_W) for s in ss], type="road_border")
        ll = Lanelet(getId(), left, right)
        ll.attributes["subtype"] = "road"
        if speed_limits_kmh is not None:
            ll.attributes["speed_limit"] = f"{speed_limits_kmh[i]:g}"
        m.add(ll)
        east.append(ll.id)
        back = Lanelet(getId(), line([road.at(s) for s in ss[::-1]]), line([road.at(s, LANE_W) for s in ss[::-1]]))
        back.attributes["subtype"] = "road"
        m.add(back)
    m.add(line([road.at(STOP_S), road.at(STOP_S, -LANE_W)], type="stop_line"))
    a, b = CROSSWALK_S
    cw = Lanelet(
        getId(),
        line([road.at(a, -LANE_W), road.at(a, LANE_W)]),
        line([road.at(b, -LANE_W), road.at(b, LANE_W)]),
    )
    cw.attributes["subtype"] = "crosswalk"
    m.add(cw)
    write(str(path), m, LocalCartesianProjector(Origin(*ORIGIN)))
    return {"route": east}


def stamp(ns: int):
    return T.message("builtin_interfaces/msg/Time")(sec=ns // 10**9, nanosec=ns % 10**9)


def header(ns: int, frame: str = "map"):
    return T.message("std_msgs/msg/Header")(stamp=stamp(ns), frame_id=frame)


def pose(x: float, y: float, yaw: float):
    M = T.message
    return M("geometry_msgs/msg/Pose")(
        position=M("geometry_msgs/msg/Point")(x=x, y=y, z=0.0),
        orientation=M("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0):
    return T.message("geometry_msgs/msg/Vector3")(x=x, y=y, z=z)


def odometry_fields(ns: int, t: float, road: Road = ROAD) -> dict:
    M = T.message
    x, y, yaw = road.ego_at(t)
    twist = M("geometry_msgs/msg/Twist")(linear=_vector(road.ego_speed_mps), angular=_vector(z=road.yaw_rate()))
    return {
        "header": header(ns),
        "child_frame_id": "base_link",
        "pose": M("geometry_msgs/msg/PoseWithCovariance")(pose=pose(x, y, yaw), covariance=np.zeros(36)),
        "twist": M("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)),
    }


def _object(uid: int, label: int, x: float, y: float, yaw: float, speed: float, size: tuple[float, float]):
    M = T.message
    cov = np.zeros(36)
    kin = M("autoware_perception_msgs/msg/PredictedObjectKinematics")(
        initial_pose_with_covariance=M("geometry_msgs/msg/PoseWithCovariance")(pose=pose(x, y, yaw), covariance=cov),
        initial_twist_with_covariance=M("geometry_msgs/msg/TwistWithCovariance")(
            twist=M("geometry_msgs/msg/Twist")(linear=_vector(speed), angular=_vector()), covariance=cov
        ),
        initial_acceleration_with_covariance=M("geometry_msgs/msg/AccelWithCovariance")(
            accel=M("geometry_msgs/msg/Accel")(linear=_vector(), angular=_vector()), covariance=cov
        ),
        predicted_paths=[],
    )
    return M("autoware_perception_msgs/msg/PredictedObject")(
        object_id=M("unique_identifier_msgs/msg/UUID")(uuid=np.full(16, uid, np.uint8)),
        existence_probability=1.0,
        classification=[M("autoware_perception_msgs/msg/ObjectClassification")(label=label, probability=1.0)],
        kinematics=kin,
        shape=M("autoware_perception_msgs/msg/Shape")(
            type=0,
            footprint=M("geometry_msgs/msg/Polygon")(points=[]),
            dimensions=_vector(size[0], size[1], 1.5),
        ),
    )


def objects_fields(ns: int, t: float, road: Road = ROAD) -> dict:
    """A car 30 m ahead in the lane at the ego's speed, a pedestrian waiting by the crosswalk."""
    lead_s, walker_s = road.ego_s(t) + 30.0, CROSSWALK_S[0] + 2.0
    return {
        "header": header(ns),
        "objects": [
            _object(1, 1, *road.at(lead_s, EGO_LANE), road.heading(lead_s), road.ego_speed_mps, (4.5, 1.9)),
            _object(2, 7, *road.at(walker_s, -LANE_W - 1.5), road.heading(walker_s) + math.pi / 2, 0.0, (0.6, 0.6)),
        ],
    }


def route_fields(ns: int, lanelets: list[int], road: Road = ROAD) -> dict:
    M = T.message
    prim = lambda i: M("autoware_planning_msgs/msg/LaneletPrimitive")(id=i, primitive_type="lane")  # noqa: E731
    return {
        "header": header(ns),
        "start_pose": pose(*road.ego_at(0.0)),
        "goal_pose": pose(*road.at(190.0, EGO_LANE), road.heading(190.0)),
        "segments": [
            M("autoware_planning_msgs/msg/LaneletSegment")(preferred_primitive=prim(i), primitives=[prim(i)])
            for i in lanelets
        ],
        "uuid": M("unique_identifier_msgs/msg/UUID")(uuid=np.arange(16, dtype=np.uint8)),
        "allow_modification": False,
    }
