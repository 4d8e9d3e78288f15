"""A small Autoware world for the ROS 2 tests: a Lanelet2 map made with lanelet2's own API and writer
(a straight two-lane road in three lanelets each way, a stop line and a crosswalk), and the messages
an Autoware stack publishes over it (odometry, predicted objects, the route), built from the shipped
.msg types."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tiwm.io.ros2 import types as T

ORIGIN = (49.0, 8.4)  # lat, lon of the map's local Cartesian projection
LANE_W = 3.5
SEGMENTS = ((-100.0, 0.0), (0.0, 100.0), (100.0, 200.0))  # the eastbound lanelets' x extents
STOP_X = 60.0
CROSSWALK_X = (64.0, 68.0)
EGO_Y = -LANE_W / 2  # the eastbound lane's centre
EGO_SPEED = 8.0


def write_map(path: Path) -> dict:
    """The map as OSM (lanelet2's writer); the eastbound lanelet ids in route order."""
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
    for x0, x1 in SEGMENTS:
        xs = np.linspace(x0, x1, 21)
        left = line([(x, 0.0) for x in xs], type="line_thin", subtype="dashed")
        right = line([(x, -LANE_W) for x in xs], type="road_border")
        ll = Lanelet(getId(), left, right)
        ll.attributes["subtype"] = "road"
        m.add(ll)
        east.append(ll.id)
        back = Lanelet(getId(), line([(x, 0.0) for x in xs[::-1]]), line([(x, LANE_W) for x in xs[::-1]]))
        back.attributes["subtype"] = "road"
        m.add(back)
    m.add(line([(STOP_X, 0.0), (STOP_X, -LANE_W)], type="stop_line"))
    a, b = CROSSWALK_X
    cw = Lanelet(getId(), line([(a, -LANE_W), (a, LANE_W)]), line([(b, -LANE_W), (b, LANE_W)]))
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


def ego_at(t: float) -> tuple[float, float, float]:
    return -20.0 + EGO_SPEED * t, EGO_Y, 0.0


def odometry_fields(ns: int, t: float) -> dict:
    M = T.message
    x, y, yaw = ego_at(t)
    return {
        "header": header(ns),
        "child_frame_id": "base_link",
        "pose": M("geometry_msgs/msg/PoseWithCovariance")(pose=pose(x, y, yaw), covariance=np.zeros(36)),
        "twist": M("geometry_msgs/msg/TwistWithCovariance")(
            twist=M("geometry_msgs/msg/Twist")(linear=_vector(EGO_SPEED), angular=_vector()), covariance=np.zeros(36)
        ),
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


def objects_fields(ns: int, t: float) -> dict:
    """A car 30 m ahead in the lane at the ego's speed, a pedestrian waiting by the crosswalk."""
    ex, _, _ = ego_at(t)
    return {
        "header": header(ns),
        "objects": [
            _object(1, 1, ex + 30.0, EGO_Y, 0.0, EGO_SPEED, (4.5, 1.9)),
            _object(2, 7, CROSSWALK_X[0] + 2.0, -LANE_W - 1.5, math.pi / 2, 0.0, (0.6, 0.6)),
        ],
    }


def route_fields(ns: int, lanelets: list[int]) -> dict:
    M = T.message
    prim = lambda i: M("autoware_planning_msgs/msg/LaneletPrimitive")(id=i, primitive_type="lane")  # noqa: E731
    return {
        "header": header(ns),
        "start_pose": pose(*ego_at(0.0)),
        "goal_pose": pose(190.0, EGO_Y, 0.0),
        "segments": [
            M("autoware_planning_msgs/msg/LaneletSegment")(preferred_primitive=prim(i), primitives=[prim(i)])
            for i in lanelets
        ],
        "uuid": M("unique_identifier_msgs/msg/UUID")(uuid=np.arange(16, dtype=np.uint8)),
        "allow_modification": False,
    }
