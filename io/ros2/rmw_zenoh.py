"""rmw_zenoh's wire format, from its source (ros2/rmw_zenoh, rmw_zenoh_cpp/src/detail/), so that a ROS 2
node on rmw_zenoh and this process see each other's topics:

- data key (liveliness_utils.cpp, TopicInfo): `<domain>/<topic without leading or trailing />/<type>/<hash>`,
  the type as `pkg::msg::dds_::Name_` (type_support_common.cpp) and the hash `RIHS01_<64 hex>`;
- payload: CDR little-endian after the encapsulation header `00 01 00 00`;
- attachment on every put (attachment_helpers.cpp, AttachmentData::serialize_to_zbytes, Jazzy 0.2.4 and
  later, Kilted, Rolling): zenoh-ext serialization of int64 sequence number (from 1), int64 source
  timestamp (ns), and the 16-byte GID: 33 bytes. Jazzy 0.2.0..0.2.3 wrote a labelled form (each field
  preceded by its name, the GID reversed): ATTACHMENT_FORMATS;
- liveliness tokens (liveliness_utils.cpp, Entity): `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/
  <NN|MP|MS>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`, each part with `/` written
  `%`; the QoS part leaves defaults empty (qos_to_keyexpr);
- the GID of an entity is the XXH3-128 of its liveliness key (low 64 bits, then high, little-endian).
A subscriber drops a sample that has no attachment, as rmw_zenoh's does.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from .types import Ros2Error, dds_name, type_hash

ADMIN_SPACE = "@ros2_lv"
ATTACHMENT_FORMATS = ("jazzy", "jazzy-0.2.0")  # 0.2.4+ (Kilted, Rolling too) | Jazzy 0.2.0..0.2.3, labelled
GID_SIZE = 16


# --- keys ---------------------------------------------------------------------------------------
def data_key(domain: int, topic: str, type_name: str, hash_: str | None = None) -> str:
    """The key a topic's samples travel on; hash_ "*" matches any hash (to see a mismatch)."""
    return f"{domain}/{topic.strip('/')}/{dds_name(type_name)}/{hash_ or type_hash(type_name)}"


def mangle(name: str) -> str:
    return name.replace("/", "%")


@dataclass(frozen=True)
class Qos:
    """The QoS a token advertises; only what differs from rmw_zenoh's default is written."""

    depth: int = 10
    transient_local: bool = False
    best_effort: bool = False

    def keyexpr(self) -> str:
        reliability = "2" if self.best_effort else ""  # RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT
        durability = "1" if self.transient_local else ""  # RMW_QOS_POLICY_DURABILITY_TRANSIENT_LOCAL
        depth = "" if self.depth == 10 else str(self.depth)
        return f"{reliability}:{durability}:,{depth}:,:,:,,"


@dataclass(frozen=True)
class NodeName:
    domain: int = 0
    namespace: str = "/"
    name: str = "tiwm_runtime"
    enclave: str = "/"


def liveliness_key(
    zid: str, node_id: int, entity_id: int, kind: str, node: NodeName, topic: tuple | None = None
) -> str:
    """The token of a node (kind NN) or of a publisher or subscription (MP, MS) with (topic, type, qos)."""
    parts = [ADMIN_SPACE, str(node.domain), zid, str(node_id), str(entity_id), kind]
    parts += [mangle(node.enclave), mangle(node.namespace), mangle(node.name)]
    if topic is not None:
        name, type_name, qos = topic
        parts += [mangle(name), dds_name(type_name), type_hash(type_name), qos.keyexpr()]
    return "/".join(parts)


def gid(key: str) -> bytes:
    import xxhash

    return xxhash.xxh3_128_intdigest(key.encode()).to_bytes(GID_SIZE, "little")


# --- attachments ----------------------------------------------------------------------------------
def attachment(sequence: int, timestamp_ns: int, source_gid: bytes, fmt: str = "jazzy") -> bytes:
    from zenoh.ext import Int64, z_serialize

    if fmt == "jazzy":
        return z_serialize((Int64(sequence), Int64(timestamp_ns), bytes(source_gid))).to_bytes()
    if fmt == "jazzy-0.2.0":
        fields = ("sequence_number", Int64(sequence), "source_timestamp", Int64(timestamp_ns))
        return z_serialize((*fields, "source_gid", bytes(source_gid)[::-1])).to_bytes()
    raise ValueError(f"attachment format {fmt!r} is not one of {', '.join(ATTACHMENT_FORMATS)}")


@dataclass(frozen=True)
class Attachment:
    sequence: int
    timestamp_ns: int
    gid: bytes


def read_attachment(data: bytes | None) -> Attachment:
    """Either format, as a subscriber takes it (independent implementations write the length prefix too)."""
    from zenoh import ZBytes
    from zenoh.ext import Int64, z_deserialize

    if not data:
        raise Ros2Error("no_attachment", "a sample without rmw_zenoh's attachment (dropped, as rmw_zenoh drops it)")
    try:
        if data[:1] == b"\x0f" and data[1:16] == b"sequence_number":
            _, seq, _, ts, _, g = z_deserialize(tuple[str, Int64, str, Int64, str, bytes], ZBytes(data))
            g = g[::-1]
        else:
            seq, ts, g = z_deserialize(tuple[Int64, Int64, bytes], ZBytes(data))
    except Exception as exc:  # zenoh raises ZDeserializeError and others on short input
        raise Ros2Error("attachment", f"not an rmw_zenoh attachment: {exc}") from None
    if len(g) != GID_SIZE:
        raise Ros2Error("attachment", f"a GID of {len(g)} bytes, not {GID_SIZE}")
    return Attachment(int(seq), int(ts), bytes(g))


# --- a node -----------------------------------------------------------------------------------------------
class Node:
    """A ROS 2 node as rmw_zenoh announces one: its liveliness token and those of its publishers and
    subscriptions, on an open Zenoh session."""

    def __init__(self, session, node: NodeName = NodeName(), attachment_format: str = "jazzy"):
        if attachment_format not in ATTACHMENT_FORMATS:
            raise ValueError(f"--ros2-attachment {attachment_format!r} is not one of {', '.join(ATTACHMENT_FORMATS)}")
        self.session, self.name, self.attachment_format = session, node, attachment_format
        self.zid = str(session.info.zid())
        self._next_id = 0
        self.node_id = self._entity_id()
        self._tokens = [
            session.liveliness().declare_token(liveliness_key(self.zid, self.node_id, self.node_id, "NN", node))
        ]

    def _entity_id(self) -> int:
        i = self._next_id
        self._next_id += 1
        return i

    def token(self, kind: str, topic: str, type_name: str, qos: Qos) -> tuple[int, str]:
        eid = self._entity_id()
        key = liveliness_key(self.zid, self.node_id, eid, kind, self.name, (topic, type_name, qos))
        self._tokens.append(self.session.liveliness().declare_token(key))
        return eid, key

    def publisher(self, topic: str, type_name: str, qos: Qos = Qos()) -> Publisher:
        return Publisher(self, topic, type_name, qos)

    def close(self) -> None:
        for tok in self._tokens:
            try:
                tok.undeclare()
            except Exception:  # a session already closed
                pass
        self._tokens.clear()


class Publisher:
    """Puts CDR payloads on the topic's data key, each with its attachment; transient-local topics
    keep the last sample for late subscribers (zenoh-ext's AdvancedPublisher, as rmw_zenoh does)."""

    def __init__(self, node: Node, topic: str, type_name: str, qos: Qos):
        self.node, self.type_name = node, type_name
        self.key = data_key(node.name.domain, topic, type_name)
        self.entity_id, token = node.token("MP", topic, type_name, qos)
        self.gid = gid(token)
        self._seq = 0
        self._lock = threading.Lock()
        if qos.transient_local:
            from zenoh.ext import CacheConfig, declare_advanced_publisher

            self._pub = declare_advanced_publisher(node.session, self.key, cache=CacheConfig(max_samples=qos.depth))
        else:
            self._pub = node.session.declare_publisher(self.key)

    def put(self, payload: bytes) -> int:
        """Publish one serialized message; its sequence number."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        self._pub.put(payload, attachment=attachment(seq, time.time_ns(), self.gid, self.node.attachment_format))
        return seq

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:
            pass
