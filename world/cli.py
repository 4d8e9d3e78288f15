"""tiwm-scenes (publish a synthetic or recorded scene stream and serve its map) and
tiwm-record (save a live scene stream to a file)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import zenoh

from tiwm.errors import TiwmError, boundary
from tiwm.io.host.process import stop_event
from tiwm.io.recording import RecordingError, RecordingWriter, read_recording
from tiwm.io.scene.schema import SceneError, decode_map, decode_scene, encode
from tiwm.io.zenoh.transport import (
    Keys,
    MapServer,
    add_zenoh_args,
    config_from_args,
    fetch_maps,
    open_session,
)


def _served_map(session, key_expr: str, key: tuple[str, int]) -> bytes | None:
    """The payload of the served map with this (map_id, version), if any server answers with it."""
    for data in fetch_maps(session, key_expr):
        try:
            m = decode_map(data)
        except SceneError as exc:
            print(f"tiwm-record: bad map: {exc}", file=sys.stderr)
            continue
        if (m.map_id, m.map_version) == key:
            return data
    return None


def _from_now(scenes):
    """The scenes with their capture times shifted so that the first is stamped as it is published:
    lazily, so a stream that waited for its subscriber (--wait) does not start seconds stale."""
    offset = None
    for scene in scenes:
        if offset is None:
            offset = time.time_ns() - scene.header.capture_time_ns
        scene.header.capture_time_ns += offset
        yield scene


def _retimed(payloads: list[bytes]):
    """The recorded scenes with their capture times shifted so that the first is now."""
    return (encode(scene) for scene in _from_now(decode_scene(p) for p in payloads))


def _wait_for_subscribers(pub, stop, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        if pub.matching_status.matching:
            return True
        time.sleep(0.02)
    return False


def _publish(session, keys: Keys, map_payload: bytes, items, args, stop) -> int:
    """items yields (offset_s, payload). Returns the number published."""
    server = MapServer(session, keys.map, map_payload)
    pub = session.declare_publisher(keys.scene)
    if args.wait > 0 and not _wait_for_subscribers(pub, stop, args.wait):
        print(
            f"tiwm-scenes: no subscriber on {keys.scene} after {args.wait:g} s; publishing anyway",
            file=sys.stderr,
            flush=True,
        )
    sent, t0 = 0, time.monotonic()
    try:
        for offset_s, payload in items:
            if stop.is_set() or (args.count is not None and sent >= args.count):
                break
            delay = t0 + offset_s - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            pub.put(payload, source_info=zenoh.SourceInfo(pub.id, sent))  # who published it, for subscribers
            sent += 1
            if not args.quiet and (sent == 1 or sent % 50 == 0):
                print(f"tiwm-scenes: published {sent} scenes on {keys.scene}", flush=True)
        if args.linger > 0:
            stop.wait(args.linger)  # let late map queries and in-flight samples finish
    finally:
        pub.undeclare()
        server.close()
    return sent


@boundary("tiwm-scenes")
def scenes_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-scenes",
        description="Publish a synthetic (or recorded) scene stream "
        "on tiwm/<vehicle>/scene and serve its map on tiwm/<vehicle>/map.",
    )
    add_zenoh_args(p)
    p.add_argument("--rate", type=float, default=10.0, help="scenes per second; must divide 20 (default 10)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--count", type=int, help="stop after N scenes (default: run until SIGINT/SIGTERM)")
    p.add_argument("--agents", type=int, default=22, help="vehicles + pedestrians in the world (default 22)")
    p.add_argument("--map-polygons", type=int, default=300, help="approximate map polygon count (default 300)")
    p.add_argument("--replay", type=Path, metavar="FILE", help="play a tiwm-record MCAP file instead of synthesizing")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor (default 1.0: recorded rate)")
    p.add_argument(
        "--retime",
        action="store_true",
        help="replay with capture times moved to now (each scene "
        "re-encoded), so that a runtime's --max-scene-age-ms accepts them; default: the payloads as recorded",
    )
    p.add_argument(
        "--wait",
        type=float,
        default=5.0,
        help="seconds to wait for a subscriber before the first scene (default 5; 0 disables)",
    )
    p.add_argument("--linger", type=float, default=0.5, help="seconds to keep serving the map after the last scene")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    stop = stop_event()
    keys = Keys(args.vehicle)
    if args.replay:
        if args.speed <= 0:
            raise TiwmError("--speed must be positive")
        header, records = read_recording(args.replay)
        maps = [r.payload for r in records if r.kind == "map"]
        if not maps:
            raise RecordingError(f"{args.replay} holds no map")
        scenes = [r for r in records if r.kind == "scene"]
        t_first = scenes[0].t_ns if scenes else 0
        payloads = _retimed([r.payload for r in scenes]) if args.retime else (r.payload for r in scenes)
        items = (((r.t_ns - t_first) / 1e9 / args.speed, payload) for r, payload in zip(scenes, payloads))
        map_payload = maps[-1]
    else:
        from tiwm.world.synthetic import iter_scenes

        vehicles = max(0, args.agents - args.agents // 4)
        world, gen = iter_scenes(
            args.seed,
            args.rate,
            args.vehicle,
            vehicles=vehicles,
            pedestrians=args.agents - vehicles,
            map_polygons=args.map_polygons,
        )
        map_payload = encode(world.to_message())
        items = ((i / args.rate, encode(scene)) for i, scene in enumerate(_from_now(gen)))
    session = open_session(config_from_args(args))
    try:
        sent = _publish(session, keys, map_payload, items, args, stop)
    finally:
        session.close()
    print(f"tiwm-scenes: done, {sent} scenes published", flush=True)
    return 0


@boundary("tiwm-record")
def record_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-record",
        description="Save the live scene stream of a vehicle, with its map (and on request the runtime's plans "
        "and status), to an MCAP file that tiwm-scenes --replay, calibration, tiwm-eval and Foxglove read.",
    )
    add_zenoh_args(p)
    p.add_argument("--out", type=Path, required=True, help="MCAP file to write (e.g. drive.mcap)")
    p.add_argument("--count", type=int, help="stop after N scenes")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--plans", action="store_true", help="also record the runtime's plans and status")
    args = p.parse_args(argv)
    stop = stop_event()
    keys = Keys(args.vehicle)
    session = open_session(config_from_args(args))
    from tiwm.io.zenoh.transport import BoundedSubscriber

    sub = BoundedSubscriber(session, keys.scene, capacity=1024)
    outputs = (
        {
            kind: BoundedSubscriber(session, key, capacity=1024)
            for kind, key in (("plan", keys.plan), ("status", keys.status))
        }
        if args.plans
        else {}
    )
    maps_seen: set[tuple[str, int]] = set()
    created_ns = time.time_ns()
    t0 = time.monotonic_ns()
    rejected = scenes = 0
    try:
        with RecordingWriter(args.out, args.vehicle, created_ns, ("scene", "map", *outputs)) as rec:
            while not stop.is_set():
                if args.count is not None and scenes >= args.count:
                    break
                if args.duration is not None and (time.monotonic_ns() - t0) / 1e9 >= args.duration:
                    break
                for kind, out in outputs.items():  # plans and status as they come, stamped with their arrival
                    while (item := out.get(timeout=0)) is not None:
                        rec.add(kind, item[2] - created_ns, item[0])
                item = sub.get(timeout=0.05)
                if item is None:
                    continue
                payload, _, arrival_wall_ns, _ = item
                try:
                    header = decode_scene(payload).header
                except SceneError as exc:
                    rejected += 1
                    print(f"tiwm-record: skipped a bad scene: {exc}", file=sys.stderr)
                    continue
                key = (header.map_id, header.map_version)
                if key not in maps_seen:
                    data = _served_map(session, keys.map, key)
                    if data is None:
                        print(f"tiwm-record: map {key[0]} v{key[1]} is not served yet; scene skipped", file=sys.stderr)
                        continue
                    maps_seen.add(key)
                    rec.add("map", arrival_wall_ns - created_ns, data)
                rec.add("scene", arrival_wall_ns - created_ns, payload, publish_ns=header.capture_time_ns)
                scenes += 1
    finally:
        sub.close()
        for out in outputs.values():
            out.close()
        session.close()
    print(
        f"tiwm-record: wrote {scenes} scenes and {len(maps_seen)} map(s) to {args.out} "
        f"({rejected} rejected, {sub.dropped} dropped)",
        flush=True,
    )
    return 0
