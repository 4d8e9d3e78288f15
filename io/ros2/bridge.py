"""The runtime on an Autoware system over rmw_zenoh: Autoware's topics in as the loop's scenes and map,
the plan out as an Autoware Trajectory and the runtime's state as diagnostics.

In: `AutowareInput` subscribes to the objects, odometry, route and map topics (each with a hash
wildcard, so that a publisher of another type version is seen and refused by name, not missed) and
builds one scene per objects message, captured at its header stamp, with the ego pose of the
odometry message nearest in time (moved to the objects' stamp at its own speed and yaw rate) and the
route's centreline. The scenes go into the same bounded
queues the Zenoh input uses (SourceQueues), keyed by the objects publisher's GID, so the stream rules
(one source, freshness, stale) apply unchanged. What cannot become a scene is counted by reason.

Out: `AutowareOutput` publishes each plan as a Trajectory in the map frame and each status as a
DiagnosticArray, with rmw_zenoh's attachments and liveliness tokens, beside the CAN output.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tiwm.io.scene.schema import Pose, encode, points_from_bytes
from tiwm.io.zenoh.transport import SourceQueues

from . import autoware
from . import types as T
from .rmw_zenoh import Node, Qos, data_key, read_attachment
from .types import Ros2Error

MAX_POSE_GAP_S = 0.2  # an odometry message further than this from the objects' stamp is not the ego there
ODOMETRY_KEPT = 64  # the newest odometry messages, to find the one nearest an objects stamp


@dataclass(frozen=True)
class Topics:
    """Autoware's documented topics (autoware_launch's defaults), each configurable."""

    objects: str = "/perception/object_recognition/objects"
    odometry: str = "/localization/kinematic_state"
    route: str = "/planning/mission_planning/route"
    map: str = "/map/vector_map"
    trajectory: str = "/planning/scenario_planning/trajectory"
    diagnostics: str = "/diagnostics"
    tracked: bool = False  # objects as TrackedObjects instead of PredictedObjects


@dataclass
class InputCounts:
    scenes: int = 0
    refused: dict = field(default_factory=dict)  # by reason: type_hash, no_attachment, attachment, cdr, ...

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1


def add_ros2_args(parser) -> None:
    g = parser.add_argument_group("ROS 2 over Zenoh (--input ros2: Autoware's topics, rmw_zenoh's wire format)")
    d = Topics()
    g.add_argument("--ros2-domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    g.add_argument(
        "--ros2-attachment",
        choices=("jazzy", "jazzy-0.2.0"),
        default="jazzy",
        help="rmw_zenoh's attachment layout: jazzy (0.2.4 and later, Kilted, Rolling) or jazzy-0.2.0 (0.2.0..0.2.3)",
    )
    g.add_argument("--lanelet2-map", type=Path, metavar="FILE", help=f"a Lanelet2 OSM file instead of {d.map}")
    g.add_argument(
        "--lanelet2-origin",
        type=lambda v: tuple(float(x) for x in v.split(",")),
        default=(0.0, 0.0),
        metavar="LAT,LON",
        help="the OSM map's projection origin (a local Cartesian projection; default 0,0); "
        "a southern latitude takes the = form: --lanelet2-origin=-33.87,151.21",
    )
    g.add_argument("--ros2-objects", default=d.objects, help=f"PredictedObjects topic (default {d.objects})")
    g.add_argument("--ros2-tracked", action="store_true", help="the objects topic carries TrackedObjects")
    g.add_argument("--ros2-odometry", default=d.odometry, help=f"Odometry topic (default {d.odometry})")
    g.add_argument("--ros2-route", default=d.route, help=f"LaneletRoute topic (default {d.route})")
    g.add_argument("--ros2-map", default=d.map, help=f"LaneletMapBin topic (default {d.map})")
    g.add_argument("--ros2-trajectory", default=d.trajectory, help=f"Trajectory topic (default {d.trajectory})")
    g.add_argument("--ros2-diagnostics", default=d.diagnostics, help=f"DiagnosticArray topic (default {d.diagnostics})")


def topics_from_args(args) -> Topics:
    return Topics(
        args.ros2_objects,
        args.ros2_odometry,
        args.ros2_route,
        args.ros2_map,
        args.ros2_trajectory,
        args.ros2_diagnostics,
        args.ros2_tracked,
    )


class AutowareInput:
    """The loop's scene source (get, pending, prefer, received, dropped) and map source (get)."""

    def __init__(self, node: Node, topics: Topics, vehicle: str, lanelet2_map=None, capacity: int = 8, log=print):
        self.node, self.topics, self.vehicle, self.log = node, topics, vehicle, log
        self.queues = SourceQueues(capacity)
        self.counts_ = InputCounts()
        self.map: autoware.Lanelet2Map | None = lanelet2_map
        self._route_msg = None
        self._route: tuple[int, np.ndarray] | None = None  # (id of the route message, centreline)
        self._odometry: collections.deque = collections.deque(maxlen=ODOMETRY_KEPT)  # (stamp ns, Pose, motion)
        self._seq = 0
        self._lock = threading.Lock()
        self._warned: set = set()
        self.objects_type = T.TRACKED_OBJECTS if topics.tracked else T.PREDICTED_OBJECTS
        self._subs = [
            self._subscribe(topics.objects, self.objects_type, self._on_objects, Qos(depth=1)),
            self._subscribe(topics.odometry, T.ODOMETRY, self._on_odometry, Qos(depth=1)),
            self._subscribe(topics.route, T.ROUTE, self._on_route, Qos(depth=1, transient_local=True)),
        ]
        if lanelet2_map is None:
            self._subs.append(self._subscribe(topics.map, T.MAP_BIN, self._on_map, Qos(depth=1, transient_local=True)))

    # --- the loop's side --------------------------------------------------------------------------
    @property
    def received(self) -> int:
        return self.queues.received

    @property
    def dropped(self) -> int:
        return self.queues.dropped

    def get(self, timeout: float | None = None):
        return self.queues.get(timeout)

    def pending(self) -> int:
        return self.queues.pending()

    def prefer(self, source: str | None) -> None:
        self.queues.prefer(source)

    def counts(self) -> dict[str, int]:
        """For the status topic: scenes made, and what could not become one, by reason."""
        with self._lock:
            refused = dict(self.counts_.refused)
        return {"ros2_scenes": self.counts_.scenes, **{f"ros2_refused_{k}": v for k, v in sorted(refused.items())}}

    def get_map(self, key, wait: bool = False):
        m = self.map
        return m.data if m is not None and key == (m.map_id, autoware.MAP_VERSION) else None

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass

    # --- the subscriptions ------------------------------------------------------------------------
    def _subscribe(self, topic: str, type_name: str, handler, qos: Qos):
        self.node.token("MS", topic, type_name, qos)
        expected = T.type_hash(type_name)
        key = data_key(self.node.name.domain, topic, type_name, "*")

        def on_sample(sample) -> None:
            try:
                got = str(sample.key_expr).rsplit("/", 1)[-1]
                if got != expected:
                    raise Ros2Error("type_hash", f"{topic}: type hash {got}, but {type_name} is {expected}")
                att = read_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
                handler(T.deserialize(sample.payload.to_bytes(), type_name), att)
            except Ros2Error as exc:
                self._refuse(exc)
            except Exception as exc:  # a callback must never raise into Zenoh's thread
                self._refuse(Ros2Error("convert", f"{topic}: {type(exc).__name__}: {exc}"))

        if qos.transient_local:  # late joiners get the last sample, as rmw_zenoh's AdvancedSubscriber does
            from zenoh.ext import HistoryConfig, declare_advanced_subscriber

            return declare_advanced_subscriber(
                self.node.session, key, on_sample, history=HistoryConfig(detect_late_publishers=True)
            )
        return self.node.session.declare_subscriber(key, on_sample)

    def _refuse(self, exc: Ros2Error) -> None:
        with self._lock:
            self.counts_.refuse(exc.reason)
        first = (exc.reason, str(exc).split(":")[1] if ":" in str(exc) else "")
        if first not in self._warned:  # once per reason and topic: never a flood of lines
            self._warned.add(first)
            self.log(f"tiwm-runtime: ros2: refused: {exc}")

    def _on_odometry(self, msg, att) -> None:
        with self._lock:
            self._odometry.append(
                (autoware.stamp_ns(msg.header.stamp), autoware.ego_pose(msg), autoware.ego_motion(msg))
            )

    def _on_route(self, msg, att) -> None:
        with self._lock:
            self._route_msg, self._route = msg, None

    def _on_map(self, msg, att) -> None:
        threading.Thread(target=self._load_map, args=(msg,), name="tiwm-ros2-map", daemon=True).start()

    def _load_map(self, msg) -> None:
        try:
            loaded = autoware.Lanelet2Map.from_bin_message(msg)
        except Ros2Error as exc:
            return self._refuse(exc)
        self.map = loaded
        self.log(f"tiwm-runtime: ros2: map {loaded.map_id}: {len(loaded.data.features)} features")

    def _on_objects(self, msg, att) -> None:
        stamp = autoware.stamp_ns(msg.header.stamp)
        with self._lock:
            poses = list(self._odometry)
            route_msg, route = self._route_msg, self._route
        if not poses:
            raise Ros2Error("no_odometry", "no odometry yet")
        t, pose, motion = min(poses, key=lambda p: abs(p[0] - stamp))
        if abs(t - stamp) > MAX_POSE_GAP_S * 1e9:
            raise Ros2Error("odometry_gap", f"the nearest odometry is {abs(t - stamp) / 1e6:.0f} ms from the objects")
        ego = autoware.extrapolated(pose, motion, (stamp - t) / 1e9)  # the ego where the objects saw it
        m = self.map
        if m is None:
            raise Ros2Error("no_map", "no Lanelet2 map yet")
        if route_msg is None:
            raise Ros2Error("no_route", "no route yet")
        if route is None or route[0] != id(route_msg):
            route = (id(route_msg), m.route(route_msg))
            with self._lock:
                self._route = route
        agents = autoware.agents(msg, tracked=self.topics.tracked)
        scene = autoware.scene(self.vehicle, self._seq, stamp, ego, agents, route[1], m.map_id, motion)
        self._seq += 1
        self.counts_.scenes += 1
        self.queues.put(encode(scene), f"ros2:{att.gid.hex()}")


class MapsFrom:
    """The loop's map source (get(key, wait)) backed by the Autoware input."""

    def __init__(self, source: AutowareInput):
        self.source = source

    def get(self, key, wait: bool = False):
        return self.source.get_map(key, wait)


class AutowareOutput:
    """Plans as Trajectory, status as DiagnosticArray, beside the runtime's other outputs.
    `speed_profile(points, dt) -> (speeds, accels)` gives each point's velocity and acceleration: the
    runtime hands in the one its control targets are sampled with (tiwm.safety.control.speed_profile)."""

    def __init__(self, node: Node, topics: Topics, speed_profile: Callable):
        self.speed_profile = speed_profile
        self.trajectory = node.publisher(topics.trajectory, T.TRAJECTORY, Qos(depth=1))
        self.diagnostics = node.publisher(topics.diagnostics, T.DIAGNOSTICS, Qos(depth=10))
        self.published = 0

    def plan(self, message, ego: Pose) -> None:
        points = points_from_bytes(message.points).astype(np.float64)
        headings = np.frombuffer(message.headings, "<f4").astype(np.float64)
        speeds, accels = self.speed_profile(points, message.point_dt)
        msg = autoware.trajectory(points, headings, message.point_dt, ego, message.capture_time_ns, speeds, accels)
        self.trajectory.put(T.serialize(msg, T.TRAJECTORY))
        self.published += 1

    def status(self, message) -> None:
        values = {
            "state": message.state,
            **message.counters,
            **{f"gate_{k}": v for k, v in message.gate_clamps.items()},
        }
        msg = autoware.diagnostics(message.time_ns, message.state, values)
        self.diagnostics.put(T.serialize(msg, T.DIAGNOSTICS))

    def close(self) -> None:
        self.trajectory.close()
        self.diagnostics.close()


class Outputs:
    """Every output at once (Zenoh's tiwm topics and the Autoware ones); one failing leaves the others."""

    def __init__(self, *outputs):
        self.outputs = outputs

    def plan(self, message, ego: Pose) -> None:
        for out in self.outputs:
            try:
                out.plan(message, ego)
            except Exception:  # a closing session must not take the loop down
                pass

    def status(self, message) -> None:
        for out in self.outputs:
            try:
                out.status(message)
            except Exception:
                pass

    def close(self) -> None:
        for out in self.outputs:
            out.close()
