"""The ROS 2 message types we speak, from the .msg files shipped beside this module, registered with
rosbags (CDR serialization and the RIHS01 type hashes of REP 2011, as rosidl computes them)."""

from __future__ import annotations

import functools
from importlib import resources

from tiwm.errors import TiwmError

CDR_HEADER = b"\x00\x01\x00\x00"  # CDR, little-endian, no options: what rmw_zenoh writes before every payload

TRAJECTORY = "autoware_planning_msgs/msg/Trajectory"
PREDICTED_OBJECTS = "autoware_perception_msgs/msg/PredictedObjects"
TRACKED_OBJECTS = "autoware_perception_msgs/msg/TrackedObjects"
ODOMETRY = "nav_msgs/msg/Odometry"
ROUTE = "autoware_planning_msgs/msg/LaneletRoute"
MAP_BIN = "autoware_map_msgs/msg/LaneletMapBin"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
CONTROL = "autoware_control_msgs/msg/Control"


class Ros2Error(TiwmError, ValueError):
    """A ROS 2 sample we cannot take (wrong type hash, no attachment, undecodable CDR); `reason` counts it."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


def msg_root():
    return resources.files("tiwm.io.ros2") / "msg"


@functools.cache
def typestore():
    """A rosbags type store holding every shipped definition (and nothing else)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    types: dict = {}
    for pkg in msg_root().iterdir():
        folder = pkg / "msg"
        if not folder.is_dir():
            continue
        for f in folder.iterdir():
            if f.name.endswith(".msg"):
                types.update(get_types_from_msg(f.read_text(), f"{pkg.name}/msg/{f.name[:-4]}"))
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


@functools.cache
def type_hash(name: str) -> str:
    """RIHS01_<64 hex>: the type's hash as rmw_zenoh puts it in data keys and liveliness tokens."""
    return typestore().hash_rihs01(name)


def dds_name(name: str) -> str:
    """pkg/msg/Name -> pkg::msg::dds_::Name_ (the type part of rmw_zenoh's keys)."""
    pkg, kind, msg = name.split("/")
    return f"{pkg}::{kind}::dds_::{msg}_"


def message(name: str):
    """The rosbags class of a message, to build one by keyword."""
    return typestore().types[name]


def serialize(msg, name: str) -> bytes:
    """CDR little-endian with its encapsulation header, as rmw_zenoh publishes it."""
    return bytes(typestore().serialize_cdr(msg, name, little_endian=True))


def deserialize(data: bytes, name: str):
    if len(data) < 4 or data[:2] not in (b"\x00\x01", b"\x00\x00"):
        raise Ros2Error("cdr", f"{name}: no CDR encapsulation header")
    try:
        return typestore().deserialize_cdr(data, name)
    except Exception as exc:  # rosbags raises several types on short or malformed buffers
        raise Ros2Error("cdr", f"{name}: {type(exc).__name__}: {exc}") from None
