"""Zenoh transport: key expressions, session options shared by every CLI, a non-blocking
subscriber, and the static map served by a queryable.

Key expressions (per vehicle id):
    tiwm/<vehicle>/scene    Scene (msgpack), one per perception tick
    tiwm/<vehicle>/map      MapData (msgpack), served by a queryable; get it once per map id
    tiwm/<vehicle>/plan     the runtime's plans (msgpack)
    tiwm/<vehicle>/status   the runtime's state and counters (msgpack), ~10 Hz
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tiwm.errors import TiwmError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_VEHICLE = "ego"
DEFAULT_MODE = "peer"
RECONNECT = {
    "period_init_ms": 100,
    "period_max_ms": 500,
    "period_increase_factor": 1.5,
}  # a peer opens even when the router is not up yet, and connects once it is


class TransportError(TiwmError, RuntimeError):
    pass


@dataclass(frozen=True)
class Keys:
    vehicle: str

    @property
    def scene(self) -> str:
        return f"tiwm/{self.vehicle}/scene"

    @property
    def map(self) -> str:
        return f"tiwm/{self.vehicle}/map"

    @property
    def plan(self) -> str:
        return f"tiwm/{self.vehicle}/plan"

    @property
    def status(self) -> str:
        return f"tiwm/{self.vehicle}/status"


def add_zenoh_args(parser: argparse.ArgumentParser, endpoint_help: str = "connect to ENDPOINT") -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--zenoh",
        action="append",
        metavar="ENDPOINT",
        dest="zenoh_endpoints",
        help=f"{endpoint_help} (repeatable; default {DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        default=None,
        help=f"session mode (default {DEFAULT_MODE}; a client fails at start if no endpoint answers)",
    )
    g.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="a zenoh json5 config (TLS, access control, ...); flags given here override it",
    )
    g.add_argument("--zenoh-scouting", action="store_true", help="enable multicast scouting (off by default)")
    parser.add_argument(
        "--vehicle", default=DEFAULT_VEHICLE, help=f"vehicle id in the key expressions (default {DEFAULT_VEHICLE!r})"
    )


ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/[^/\s].*$")  # <protocol>/<address>[?<metadata>][#<config>]
ENDPOINT_HELP = "an endpoint is <protocol>/<address>, e.g. tcp/127.0.0.1:7447 or tls/router.local:7447"


def check_endpoints(endpoints: list[str] | None, flag: str = "--zenoh") -> None:
    for e in endpoints or []:
        if not ENDPOINT.match(e):
            raise TransportError(f"{flag} {e!r} is not a Zenoh endpoint: {ENDPOINT_HELP}")


def zenoh_message(exc: Exception) -> str:
    """Zenoh's error text without its Rust wrappers and source locations."""
    text = str(exc)
    found = re.search(r'msg: "(.*?)(?: at [^"]*\.rs:\d+\.)?"', text)
    if found:
        text = found.group(1)
    return re.sub(r" at \S+\.rs:\d+\.?", "", text).strip()


def make_config(
    endpoints: list[str] | None = None,
    mode: str | None = None,
    config_file: Path | None = None,
    scouting: bool = False,
    listen: list[str] | None = None,
):
    import zenoh

    check_endpoints(endpoints)
    check_endpoints(listen, "--listen")
    if config_file is not None:
        if not Path(config_file).is_file():
            raise TransportError(f"zenoh config {config_file} does not exist")
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own ZError
            raise TransportError(f"zenoh config {config_file} is invalid: {zenoh_message(exc)}") from None
    else:
        conf = zenoh.Config()
    try:
        if mode or config_file is None:
            conf.insert_json5("mode", json.dumps(mode or DEFAULT_MODE))
        if endpoints or (config_file is None and not listen):
            conf.insert_json5("connect/endpoints", json.dumps(endpoints or [DEFAULT_ENDPOINT]))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        elif (
            config_file is None
            and (mode or DEFAULT_MODE) == "peer"
            and all(_is_loopback(e) for e in (endpoints or [DEFAULT_ENDPOINT]))
        ):
            # A peer's default listener advertises every interface; where only loopback exists (a
            # network namespace) peers then fail to reach each other directly and lose data.
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        if config_file is None or scouting:
            conf.insert_json5("scouting/multicast/enabled", "true" if scouting else "false")
        if config_file is None:
            # Zenoh's shared memory needs POSIX shm segments that a non-root service user may not
            # create (EPERM at session open under systemd's User=); our traffic goes over TCP anyway.
            conf.insert_json5("transport/shared_memory/enabled", "false")
        if config_file is None and mode != "router":
            # reconnect quickly after a router restart (zenoh's default backs off to 4 s)
            conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    except Exception as exc:
        raise TransportError(f"invalid zenoh option: {zenoh_message(exc)}") from None
    return conf


def with_timestamps(conf):
    """Every put stamped by the session's clock (HLC), as rmw_zenoh's default config has it: zenoh-ext's
    AdvancedPublisher (transient-local topics) requires it."""
    try:
        conf.insert_json5("timestamping/enabled", json.dumps({"router": True, "peer": True, "client": True}))
    except Exception as exc:
        raise TransportError(f"invalid zenoh option: {zenoh_message(exc)}") from None
    return conf


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def config_from_args(args, listen: list[str] | None = None):
    return make_config(args.zenoh_endpoints, args.zenoh_mode, args.zenoh_config, args.zenoh_scouting, listen)


def open_session(conf):
    import zenoh

    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise TransportError(f"cannot open a zenoh session: {zenoh_message(exc)}") from None


def source_of(sample) -> str | None:
    """The publisher's entity id ("zid:eid") where it set source_info, else None."""
    info = sample.source_info
    if info is None:
        return None
    sid = info.source_id
    return f"{sid.zid}:{sid.eid}"


class SourceQueues:
    """Bounded queues of received payloads, one for the preferred source (the stream the runtime is
    bound to) and one for all others; get() serves the preferred one first, so a flood from another
    publisher can neither evict nor delay the live stream. put() never blocks (it runs on Zenoh's
    thread); when the consumer falls behind, a queue's oldest item is dropped and counted, so
    received == consumed + dropped + still queued, exactly."""

    def __init__(self, capacity: int = 8):
        self._preferred_q: collections.deque = collections.deque()
        self._other_q: collections.deque = collections.deque()
        self._capacity = capacity
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.preferred: str | None = None  # a source key as source_of() gives it ("anonymous" for None)
        self.received = 0
        self.dropped = 0

    def put(self, payload: bytes, source: str | None) -> None:
        item = (payload, time.monotonic_ns(), time.time_ns(), source)
        with self._lock:
            self.received += 1
            preferred = self.preferred is not None and (source or "anonymous") == self.preferred
            queue = self._preferred_q if preferred else self._other_q
            if len(queue) >= self._capacity:
                queue.popleft()
                self.dropped += 1
            queue.append(item)
        self._ready.set()

    def prefer(self, source: str | None) -> None:
        with self._lock:
            self.preferred = source

    def get(self, timeout: float | None = None):
        """The oldest queued (payload, arrival_monotonic_ns, arrival_wall_ns, source) of the preferred
        source, else of the others; None on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                if self._preferred_q:
                    return self._preferred_q.popleft()
                if self._other_q:
                    return self._other_q.popleft()
                self._ready.clear()
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            self._ready.wait(remaining)

    def pending(self) -> int:
        with self._lock:
            return len(self._preferred_q) + len(self._other_q)

    def counts(self) -> dict[str, int]:
        """Counts of the input's own, beside received and dropped, for the status topic (none here)."""
        return {}


class BoundedSubscriber(SourceQueues):
    """A callback subscriber on `key` that only appends to SourceQueues: Zenoh's thread never blocks."""

    def __init__(self, session, key: str, capacity: int = 8):
        super().__init__(capacity)
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        self.put(sample.payload.to_bytes(), source_of(sample))

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class Publishers:
    """The runtime's outputs: plans on tiwm/<vehicle>/plan and status on tiwm/<vehicle>/status (msgpack)."""

    def __init__(self, session, keys: Keys):
        self._plan = session.declare_publisher(keys.plan)
        self._status = session.declare_publisher(keys.status)

    def plan(self, message, ego) -> None:
        """A PlanMessage (tiwm.io.zenoh.messages); `ego` (the scene's pose) is for outputs in the map frame."""
        from tiwm.io.zenoh.messages import encode

        self._plan.put(encode(message))

    def status(self, message) -> None:
        from tiwm.io.zenoh.messages import encode

        self._status.put(encode(message))

    def close(self) -> None:
        for pub in (self._plan, self._status):
            try:
                pub.undeclare()
            except Exception:  # a session already closed
                pass


class MapServer:
    """Serves encoded MapData payloads on the map key; replies to every get with the current map."""

    def __init__(self, session, key: str, payload: bytes):
        self.payload = payload
        self.key = key
        self.queries = 0
        self._q = session.declare_queryable(key, self._on_query)

    def _on_query(self, query) -> None:
        self.queries += 1
        query.reply(self.key, self.payload)

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:
            pass


def fetch_maps(session, key: str, timeout: float = 2.0) -> list[bytes]:
    """One get on the map key: every good reply's payload (two servers may answer with two maps)."""
    try:
        return [reply.ok.payload.to_bytes() for reply in session.get(key, timeout=timeout) if reply.ok is not None]
    except Exception:
        return []
