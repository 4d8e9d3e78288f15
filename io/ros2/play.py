"""tiwm-ros2-play: replay a ROS 2 bag (rosbag2, MCAP or SQLite, read with rosbags) onto Zenoh as
rmw_zenoh would publish it: each message's CDR on its topic's data key, with the attachment, and a
node's liveliness tokens, at the recorded pace. Topics of types we do not ship are left out, by name.

    tiwm-ros2-play drive_bag/ --zenoh tcp/127.0.0.1:7447 [--speed 1.0] [--ros2-domain 0]

A bag records CDR as it was on the wire, so the payloads go out byte for byte. Their header stamps
stay as recorded: run the runtime with --max-scene-age-ms 0 for a bag from the past.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tiwm.errors import TiwmError, boundary
from tiwm.io.host.process import stop_event
from tiwm.io.zenoh.transport import add_zenoh_args, config_from_args, open_session, with_timestamps

from . import types as T
from .rmw_zenoh import Node, NodeName, Qos

TRANSIENT_LOCAL = {T.ROUTE, T.MAP_BIN}


@boundary("tiwm-ros2-play")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tiwm-ros2-play", description=__doc__.splitlines()[0])
    add_zenoh_args(p)
    p.add_argument("bag", type=Path, help="a rosbag2 folder (MCAP or SQLite storage)")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor (default 1.0)")
    p.add_argument("--ros2-domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    p.add_argument("--linger", type=float, default=0.5, help="seconds to stay after the last message")
    args = p.parse_args(argv)
    stop = stop_event()
    from rosbags.rosbag2 import Reader, ReaderError

    shipped = set(T.typestore().types)
    try:
        reader = Reader(args.bag)
        reader.open()
    except (ReaderError, OSError) as exc:
        raise TiwmError(f"cannot read {args.bag}: {exc}") from None
    session = open_session(with_timestamps(config_from_args(args)))  # transient-local topics need it
    node = Node(session, NodeName(domain=args.ros2_domain, name="tiwm_ros2_play"))
    publishers, skipped = {}, set()
    for c in reader.connections:
        if c.msgtype in shipped:
            qos = Qos(depth=1, transient_local=c.msgtype in TRANSIENT_LOCAL)
            publishers[c.id] = node.publisher(c.topic, c.msgtype, qos)
        else:
            skipped.add(f"{c.topic} ({c.msgtype})")
    if skipped:
        print(f"tiwm-ros2-play: left out, types not shipped: {', '.join(sorted(skipped))}", flush=True)
    sent, t0, first = 0, time.monotonic(), None
    try:
        for conn, timestamp, data in reader.messages():
            if stop.is_set():
                break
            pub = publishers.get(conn.id)
            if pub is None:
                continue
            first = timestamp if first is None else first
            delay = t0 + (timestamp - first) / 1e9 / args.speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            pub.put(bytes(data))
            sent += 1
        stop.wait(args.linger)
    finally:
        for pub in publishers.values():
            pub.close()
        node.close()
        session.close()
        reader.close()
    print(f"tiwm-ros2-play: done, {sent} messages published", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
