"""Scene schema v1: the runtime's input, msgpack on the wire (documented in docs/scene-schema.md).

A tick's Scene is small: header, ego pose, agents, route. The static map travels once as a
MapData message (served by a Zenoh queryable) and is cached by map id and version.
Decoding validates types (msgspec), then finiteness, ranges, counts and order; every failure
raises one SceneError carrying a reason code and the path of the bad field.
"""

from __future__ import annotations

import math
import operator
import re
from typing import Literal

import msgspec
import numpy as np

from tiwm.errors import TiwmError

SCHEMA_VERSION = 1

# Limits (also in docs/scene-schema.md). Generous for a real stack, tight enough to bound memory.
MAX_SCENE_BYTES = 1 << 20  # 1 MiB
MAX_MAP_BYTES = 32 << 20  # 32 MiB
MAX_AGENTS = 512
MAX_ROUTE_POINTS = 4096
MAX_MAP_FEATURES = 20000
MAX_FEATURE_POINTS = 4096
MAX_ID_LEN = 64
MAX_WORLD_M = 1.0e6  # |x|, |y| in the world frame
MAX_YAW_RAD = 4 * math.pi
MAX_SPEED_MPS = 100.0
MAX_YAW_RATE_RPS = 10.0
MAX_LENGTH_M = 40.0
MAX_WIDTH_M = 10.0
MAX_STROKE_M = 20.0

AgentType = Literal["vehicle", "pedestrian", "cyclist", "other"]
MapLayer = Literal["LANE", "INTERSECTION", "STOP_LINE", "CROSSWALK"]


class SceneError(TiwmError, ValueError):
    """A rejected payload. `reason` is a short code for counting; `path` names the bad field."""

    def __init__(self, reason: str, message: str, path: str = "$"):
        super().__init__(f"{reason}: {message} (at {path})")
        self.reason, self.message, self.path = reason, message, path


class Header(msgspec.Struct, forbid_unknown_fields=True):
    schema_version: int
    vehicle_id: str
    seq: int  # strictly increasing per stream
    capture_time_ns: int  # sensor capture time, ns since the Unix epoch
    map_id: str
    map_version: int


class Pose(msgspec.Struct, forbid_unknown_fields=True):
    x: float  # m, world frame
    y: float
    yaw: float  # rad, counter-clockwise from world +x


class Agent(msgspec.Struct, forbid_unknown_fields=True):
    id: int
    type: AgentType
    x: float  # box centre, m, world frame
    y: float
    yaw: float
    length: float  # m
    width: float
    vx: float  # m/s, world frame
    vy: float


class Twist(msgspec.Struct, forbid_unknown_fields=True):
    speed_mps: float  # the ego's measured speed along its heading (odometry's twist.linear.x)
    yaw_rate_rps: float = 0.0  # rad/s, counter-clockwise


class Scene(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    header: Header
    ego: Pose
    agents: list[Agent]
    route: bytes  # little-endian float32 (x, y) pairs, world frame: the route/baseline polyline
    twist: Twist | None = None  # optional: the ego's measured motion, where the source has it (never rastered)
    # optional: little-endian float32, m/s, one per route point: the legal limit from there on (never rastered)
    route_speed_limits: bytes | None = None


class MapFeature(msgspec.Struct, forbid_unknown_fields=True):
    id: int
    layer: MapLayer
    kind: Literal["polygon", "polyline"]
    points: bytes  # little-endian float32 (x, y) pairs, world frame
    width_m: float = 0.0  # stroke width for polylines


class MapData(msgspec.Struct, forbid_unknown_fields=True):
    schema_version: int
    map_id: str
    map_version: int
    features: list[MapFeature]


_scene_decoder = msgspec.msgpack.Decoder(Scene)
_map_decoder = msgspec.msgpack.Decoder(MapData)
_encoder = msgspec.msgpack.Encoder()


def points_to_bytes(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f4").reshape(-1, 2).tobytes()


def points_from_bytes(data: bytes) -> np.ndarray:
    return np.frombuffer(data, dtype="<f4").reshape(-1, 2)


def speeds_to_bytes(speeds: np.ndarray) -> bytes:
    return np.ascontiguousarray(speeds, dtype="<f4").ravel().tobytes()


def speeds_from_bytes(data: bytes) -> np.ndarray:
    return np.frombuffer(data, dtype="<f4")


def encode(msg: Scene | MapData) -> bytes:
    return _encoder.encode(msg)


def _typed_decode(decoder, payload: bytes, limit: int):
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise SceneError("type", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > limit:
        raise SceneError("size", f"payload of {len(payload)} bytes exceeds the {limit}-byte limit")
    try:
        return decoder.decode(payload)
    except msgspec.ValidationError as exc:
        message, path = _split_location(str(exc))
        reason = "version" if path.endswith("schema_version") else "type"
        raise SceneError(reason, message, path) from None
    except msgspec.DecodeError as exc:
        raise SceneError("msgpack", f"not a valid msgpack document: {exc}") from None


def _split_location(text: str) -> tuple[str, str]:
    """msgspec says "... - at `$.a[0].b`" or "... - at `key` in `$.a`"; return (message, path)."""
    message, sep, where = text.rpartition(" - at ")
    if not sep:
        return text, "$"
    parts = re.findall(r"`([^`]*)`", where)
    path = parts[-1] if parts else "$"
    return (f"{message} (a map key)" if where.startswith("`key`") else message), path


def _finite_in(value: float, lo: float, hi: float, path: str) -> None:
    if not math.isfinite(value):
        raise SceneError("nonfinite", f"{value} is not finite", path)
    if not lo <= value <= hi:
        raise SceneError("range", f"{value} outside [{lo}, {hi}]", path)


def _check_points(data: bytes, max_points: int, min_points: int, path: str) -> np.ndarray:
    if len(data) % 8:
        raise SceneError("type", f"{len(data)} bytes is not a whole number of float32 (x, y) pairs", path)
    n = len(data) // 8
    if n > max_points:
        raise SceneError("count", f"{n} points exceed the limit of {max_points}", path)
    if n < min_points:
        raise SceneError("count", f"{n} points; at least {min_points} needed", path)
    pts = points_from_bytes(data)
    if not np.isfinite(pts).all():
        i = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise SceneError("nonfinite", "a point is not finite", f"{path}[{i}]")
    if n and np.abs(pts).max() > MAX_WORLD_M:
        i = int(np.flatnonzero((np.abs(pts) > MAX_WORLD_M).any(axis=1))[0])
        raise SceneError("range", f"a point lies beyond {MAX_WORLD_M} m", f"{path}[{i}]")
    return pts


def _check_speed_limits(data: bytes, route_points: int) -> None:
    path = "$.route_speed_limits"
    if len(data) % 4:
        raise SceneError("type", f"{len(data)} bytes is not a whole number of float32 speeds", path)
    if len(data) // 4 != route_points:
        raise SceneError("count", f"{len(data) // 4} speed limits for {route_points} route points", path)
    limits = speeds_from_bytes(data)
    bad = np.flatnonzero(~np.isfinite(limits) | (limits <= 0.0) | (limits > MAX_SPEED_MPS))
    if len(bad):
        i = int(bad[0])
        if not math.isfinite(limits[i]):
            raise SceneError("nonfinite", "a speed limit is not finite", f"{path}[{i}]")
        raise SceneError("range", f"{float(limits[i])} outside (0, {MAX_SPEED_MPS}]", f"{path}[{i}]")


def _check_id(value: str, path: str) -> None:
    if not 0 < len(value) <= MAX_ID_LEN or not value.isprintable():
        raise SceneError("range", f"id must be 1..{MAX_ID_LEN} printable characters", path)


def _check_version(version: int, path: str) -> None:
    if version != SCHEMA_VERSION:
        raise SceneError("version", f"schema_version {version}; this build reads {SCHEMA_VERSION}", path)


# an agent's fields in the order they are checked, with their bounds
AGENT_BOUNDS = (
    ("x", -MAX_WORLD_M, MAX_WORLD_M),
    ("y", -MAX_WORLD_M, MAX_WORLD_M),
    ("yaw", -MAX_YAW_RAD, MAX_YAW_RAD),
    ("length", 0.05, MAX_LENGTH_M),
    ("width", 0.05, MAX_WIDTH_M),
    ("vx", -MAX_SPEED_MPS, MAX_SPEED_MPS),
    ("vy", -MAX_SPEED_MPS, MAX_SPEED_MPS),
)
_AGENT_LO, _AGENT_HI = (np.array([b[k] for b in AGENT_BOUNDS]) for k in (1, 2))
_agent_values = operator.attrgetter(*(name for name, _, _ in AGENT_BOUNDS))


def _check_agent(i: int, a: Agent) -> None:
    p = f"$.agents[{i}]"
    if not 0 <= a.id < 1 << 63:
        raise SceneError("range", "id outside [0, 2^63)", f"{p}.id")
    for name, lo, hi in AGENT_BOUNDS:
        _finite_in(getattr(a, name), lo, hi, f"{p}.{name}")


def _check_agents(agents: list[Agent]) -> None:
    """Every agent's fields at once (a NaN fails both bounds); where one fails, agent by agent, so that
    the error names the first fault exactly as the one-by-one checks do."""
    if not agents:
        return
    try:
        values = np.array([_agent_values(a) for a in agents], np.float64)
        if ((values >= _AGENT_LO) & (values <= _AGENT_HI)).all() and all(0 <= a.id < 1 << 63 for a in agents):
            return
    except (TypeError, ValueError):  # a scene built in code with a field of another type
        pass
    for i, a in enumerate(agents):
        _check_agent(i, a)


def validate_scene(scene: Scene) -> Scene:
    h = scene.header
    _check_version(h.schema_version, "$.header.schema_version")
    _check_id(h.vehicle_id, "$.header.vehicle_id")
    _check_id(h.map_id, "$.header.map_id")
    if not 0 <= h.seq < 1 << 63:
        raise SceneError("range", f"seq {h.seq} outside [0, 2^63)", "$.header.seq")
    if not 0 < h.capture_time_ns < 1 << 63:
        raise SceneError("range", f"capture_time_ns {h.capture_time_ns} outside (0, 2^63)", "$.header.capture_time_ns")
    if not 0 <= h.map_version < 1 << 31:
        raise SceneError("range", "map_version outside [0, 2^31)", "$.header.map_version")
    _finite_in(scene.ego.x, -MAX_WORLD_M, MAX_WORLD_M, "$.ego.x")
    _finite_in(scene.ego.y, -MAX_WORLD_M, MAX_WORLD_M, "$.ego.y")
    _finite_in(scene.ego.yaw, -MAX_YAW_RAD, MAX_YAW_RAD, "$.ego.yaw")
    if len(scene.agents) > MAX_AGENTS:
        raise SceneError("count", f"{len(scene.agents)} agents exceed the limit of {MAX_AGENTS}", "$.agents")
    _check_agents(scene.agents)
    route = _check_points(scene.route, MAX_ROUTE_POINTS, 0, "$.route")
    if scene.route_speed_limits is not None:
        _check_speed_limits(scene.route_speed_limits, len(route))
    if scene.twist is not None:
        _finite_in(scene.twist.speed_mps, -MAX_SPEED_MPS, MAX_SPEED_MPS, "$.twist.speed_mps")
        _finite_in(scene.twist.yaw_rate_rps, -MAX_YAW_RATE_RPS, MAX_YAW_RATE_RPS, "$.twist.yaw_rate_rps")
    return scene


def decode_scene(payload: bytes) -> Scene:
    """Decode and validate one scene payload (stateless; order and source are the runtime's stream rules)."""
    return validate_scene(_typed_decode(_scene_decoder, payload, MAX_SCENE_BYTES))


def decode_map(payload: bytes) -> MapData:
    m = _typed_decode(_map_decoder, payload, MAX_MAP_BYTES)
    _check_version(m.schema_version, "$.schema_version")
    _check_id(m.map_id, "$.map_id")
    if len(m.features) > MAX_MAP_FEATURES:
        raise SceneError("count", f"{len(m.features)} features exceed {MAX_MAP_FEATURES}", "$.features")
    for i, f in enumerate(m.features):
        p = f"$.features[{i}]"
        _check_points(f.points, MAX_FEATURE_POINTS, 3 if f.kind == "polygon" else 2, f"{p}.points")
        _finite_in(f.width_m, 0.0, MAX_STROKE_M, f"{p}.width_m")
    return m
