"""tiwm-view: the runtime's scene, plan, control target, state and timings, live in Foxglove.

    tiwm-view --zenoh tcp/127.0.0.1:7447 [--port 8765] [--host 127.0.0.1] [--mcap drive.mcap]

Then, in Foxglove (or Lichtblick): Open connection -> Foxglove WebSocket -> ws://HOST:PORT.
Channels: /view/raster (the raster the model sees, rasterized by the bundle's spec),
/view/planned (that raster with the plan made from it drawn over it), /view/scene
(agents, lanes, route), /view/plan (the plan and its points), /view/control, /view/status and
/view/timings (JSON, one field a line in a plot), all in the ego frame of the newest scene; and
the runtime's own messages as recorded (/tiwm/scene, /tiwm/map, /tiwm/plan, /tiwm/status), so an
MCAP from --mcap is also a tiwm recording that replays.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from collections import OrderedDict
from pathlib import Path

import msgspec
import numpy as np

from tiwm.errors import TiwmError, boundary
from tiwm.io.bundle.manifest import load_bundle
from tiwm.io.bundle.spec import PRESETS, preset
from tiwm.io.host.process import stop_event
from tiwm.io.recording import FORMAT, TOPICS, schema_of
from tiwm.io.scene.picture import composite_rgb8
from tiwm.io.scene.raster import Rasterizer
from tiwm.io.scene.schema import SceneError, decode_map, decode_scene, points_from_bytes
from tiwm.io.zenoh import messages
from tiwm.io.zenoh.messages import STAGES
from tiwm.io.zenoh.transport import (
    BoundedSubscriber,
    Keys,
    add_zenoh_args,
    config_from_args,
    fetch_maps,
    open_session,
)

from . import draw

DEFAULT_PORT = 8765  # Foxglove's default
SNAPSHOT_SCALE = 3  # the PNG enlarged, so the plan reads at a glance
KEPT_RASTERS = 8  # scenes kept to draw their plan on (a plan comes one tick after its scene)
TRAIL_S = 20.0  # the ego's trail: where it drove in the last 20 s (tiwm-sim's closed loop, or a live car)
# the status counters and rejection reasons Foxglove lists by name (others still arrive, unnamed)
STATUS_COUNTERS = (
    "received", "dropped", "pending", "rejected", "unplanned", "planned", "late", "plans_sent", "plans_failed",
    "plans_superseded", "plans_expired", "plans_withdrawn", "plans_invalid", "controls_sent", "controls_clamped",
    "outliers_replaced", "resets", "faults", "binds", "rebinds", "resyncs", "restarts", "can_frames_failed",
    "can_reopens",
)  # fmt: skip
REJECTION_REASONS = (
    "type", "version", "msgpack", "size", "count", "nonfinite", "range", "order", "vehicle", "map_unavailable",
    "foreign_source", "replay", "sequence", "stale",
)  # fmt: skip
JSON_SCHEMAS = {  # the JSON channels' schemas, with items and properties, which Foxglove's parser needs
    "/view/control": {
        "type": "object",
        "title": "tiwm.ControlTarget",
        "properties": {
            "plan_seq": {"type": "integer"},
            "status": {"type": "string"},
            "speed_mps": {"type": "number"},
            "accel_mps2": {"type": "number"},
            "curvature_per_m": {"type": "number"},
            "clamped": {"type": "array", "items": {"type": "string"}},
        },
    },
    "/view/status": {
        "type": "object",
        "title": "tiwm.Status",
        "properties": {
            "state": {"type": "string"},
            "engine": {"type": "string"},
            "source": {"type": "string"},
            "source_conflicts": {"type": "array", "items": {"type": "string"}},
            "counters": {
                "type": "object",
                "properties": {name: {"type": "integer"} for name in STATUS_COUNTERS},
                "additionalProperties": {"type": "integer"},
            },
            "rejected": {
                "type": "object",
                "properties": {name: {"type": "integer"} for name in REJECTION_REASONS},
                "additionalProperties": {"type": "integer"},
            },
        },
    },
    "/view/timings": {
        "type": "object",
        "title": "tiwm.Timings",
        "properties": {
            name: {"type": "number"} for name in ("latency_ms", "frame_age_ms", *(f"{s}_ms" for s in STAGES))
        },
    },
}


class View:
    def __init__(self, ctx, spec):
        import foxglove
        from foxglove.channels import RawImageChannel, SceneUpdateChannel

        self.spec = spec
        self.image = RawImageChannel("/view/raster", context=ctx)
        self.planned = RawImageChannel("/view/planned", context=ctx)
        self.rasters: OrderedDict[int, tuple[np.ndarray, int]] = OrderedDict()  # scene seq -> (rgb, capture ns)
        self.last_planned: tuple | None = None  # (rgb, points, ok): the snapshot's input
        self.scene = SceneUpdateChannel("/view/scene", context=ctx)
        self.plan = SceneUpdateChannel("/view/plan", context=ctx)
        self.json = {
            topic: foxglove.Channel(topic, schema=schema, context=ctx) for topic, schema in JSON_SCHEMAS.items()
        }
        self.raw = {}
        for kind, topic in TOPICS.items():
            name, data = schema_of(kind)
            self.raw[kind] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="msgpack",
                context=ctx,
            )
        self.rasterizer = Rasterizer(spec)
        self.maps: dict = {}
        self.trail: collections.deque = collections.deque()  # (capture ns, x, y) of the ego, oldest first
        self.counts = {"scene": 0, "plan": 0, "status": 0, "rejected": 0}

    def on_scene(self, payload: bytes, wall_ns: int, session, map_key_expr: str) -> None:
        from foxglove.messages import SceneUpdate

        try:
            scene = decode_scene(payload)
        except SceneError:
            self.counts["rejected"] += 1
            return
        self.raw["scene"].log(payload, log_time=wall_ns)
        key = (scene.header.map_id, scene.header.map_version)
        if key not in self.maps:
            for data in fetch_maps(session, map_key_expr, timeout=0.5):
                try:
                    m = decode_map(data)
                except SceneError:
                    continue
                self.maps[(m.map_id, m.map_version)] = m
                self.raw["map"].log(data, log_time=wall_ns)
        map_data = self.maps.get(key)
        if map_data is not None and self.rasterizer.map_key != key:
            self.rasterizer.set_map(map_data)
        rgb = composite_rgb8(self.rasterizer.rasterize(scene), self.spec)
        self.rasters[scene.header.seq] = (rgb, scene.header.capture_time_ns)
        while len(self.rasters) > KEPT_RASTERS:
            self.rasters.popitem(last=False)
        self.image.log(_image(rgb, scene.header.capture_time_ns), log_time=wall_ns)
        now = scene.header.capture_time_ns
        if self.trail and (now < self.trail[-1][0] or self.trail[-1][0] < now - int(TRAIL_S * 1e9)):
            self.trail.clear()  # a new stream or a clock step: a trail from elsewhere means nothing here
        self.trail.append((now, scene.ego.x, scene.ego.y))
        while self.trail[0][0] < now - int(TRAIL_S * 1e9):
            self.trail.popleft()
        trail = np.array([(x, y) for _, x, y in self.trail])
        self.scene.log(SceneUpdate(entities=draw.scene_entities(scene, map_data, trail)), log_time=wall_ns)
        self.counts["scene"] += 1

    def on_plan(self, payload: bytes, wall_ns: int) -> None:
        from foxglove.messages import SceneUpdate

        try:
            plan = messages.decode_plan(payload)
        except msgspec.MsgspecError:
            self.counts["rejected"] += 1
            return
        self.raw["plan"].log(payload, log_time=wall_ns)
        points = points_from_bytes(plan.points)
        self.plan.log(SceneUpdate(entities=draw.plan_entities(points, plan.status)), log_time=wall_ns)
        seen = self.rasters.get(plan.scene_seq)
        if seen is not None:
            usable = draw.usable(plan.status)
            self.last_planned = (seen[0], points, usable)
            image = draw.with_plan(seen[0], points, self.spec.raster, usable)
            self.planned.log(_image(image, seen[1]), log_time=wall_ns)
        self.json["/view/timings"].log(
            draw.timings(plan.stages_ms, plan.latency_ms, plan.frame_age_ms), log_time=wall_ns
        )
        self.counts["plan"] += 1

    def on_status(self, payload: bytes, wall_ns: int) -> None:
        try:
            status = messages.decode_status(payload)
        except msgspec.MsgspecError:
            self.counts["rejected"] += 1
            return
        self.raw["status"].log(payload, log_time=wall_ns)
        self.json["/view/status"].log(
            {
                "state": status.state,
                "engine": status.engine,
                "source": status.source,
                "source_conflicts": status.source_conflicts,
                "counters": status.counters,
                "rejected": status.rejected,
            },
            log_time=wall_ns,
        )
        if status.control:
            self.json["/view/control"].log(status.control, log_time=wall_ns)
        self.counts["status"] += 1


def _not_raw(channel) -> bool:
    """The WebSocket server's filter: the view's channels, not the msgpack ones (an app could not decode them)."""
    return channel.topic not in RAW_TOPICS


RAW_TOPICS = frozenset(TOPICS.values())


def _image(rgb: np.ndarray, capture_ns: int):
    from foxglove.messages import RawImage, Timestamp

    return RawImage(
        timestamp=Timestamp(sec=capture_ns // 10**9, nsec=capture_ns % 10**9),
        frame_id=draw.EGO_FRAME,
        width=rgb.shape[1],
        height=rgb.shape[0],
        encoding="rgb8",
        step=3 * rgb.shape[1],
        data=rgb.tobytes(),
    )


def _spec(args):
    if args.model:
        return load_bundle(args.model, verify=False).spec
    return preset(args.spec)


@boundary("tiwm-view")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tiwm-view", description=__doc__.splitlines()[0])
    add_zenoh_args(p)
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default loopback)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"WebSocket port (default {DEFAULT_PORT})")
    p.add_argument("--mcap", type=Path, help="also record every channel to this MCAP file")
    p.add_argument("--model", type=Path, help="the bundle whose spec the raster follows (default: --spec)")
    p.add_argument("--spec", choices=sorted(PRESETS), default="tiwm", help="raster preset without --model")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--snapshot", type=Path, metavar="PNG", help="at exit, save the last planned raster as a PNG")
    p.add_argument(
        "--raw-channels",
        action="store_true",
        help="also offer the runtime's own msgpack channels (/tiwm/*) to WebSocket clients; Foxglove cannot "
        "decode msgpack, so by default they go to the --mcap recording only, byte for byte",
    )
    args = p.parse_args(argv)
    stop = stop_event()
    try:
        import foxglove
    except ImportError:
        raise TiwmError("the viewer needs foxglove-sdk: pip install 'tiwm-edge[view]'") from None
    spec = _spec(args)
    session = open_session(config_from_args(args))
    ctx = foxglove.Context()
    writer = None
    try:
        server = foxglove.start_server(
            name="tiwm-view",
            host=args.host,
            port=args.port,
            context=ctx,
            channel_filter=None if args.raw_channels else _not_raw,
        )
        if args.mcap:
            writer = foxglove.open_mcap(str(args.mcap), allow_overwrite=True, context=ctx)
            writer.write_metadata(
                "tiwm", {"format": FORMAT, "vehicle": args.vehicle, "created_ns": str(time.time_ns())}
            )
    except Exception as exc:  # a port in use, a path that cannot be written
        session.close()
        raise TiwmError(str(exc)) from None
    view = View(ctx, spec)
    keys = Keys(args.vehicle)
    subs = {
        "scene": BoundedSubscriber(session, keys.scene, 2),
        "plan": BoundedSubscriber(session, keys.plan, 8),
        "status": BoundedSubscriber(session, keys.status, 8),
    }
    print(
        f"tiwm-view: Foxglove WebSocket on ws://{args.host}:{server.port} (Foxglove or Lichtblick: Open connection "
        f"-> Foxglove WebSocket){f', recording to {args.mcap}' if args.mcap else ''}",
        flush=True,
    )
    ends = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop.is_set() and (ends is None or time.monotonic() < ends):
            idle = True
            for kind, sub in subs.items():
                item = sub.get(timeout=0)
                if item is None:
                    continue
                idle = False
                payload, _, wall_ns, _ = item
                if kind == "scene":
                    view.on_scene(payload, wall_ns, session, keys.map)
                elif kind == "plan":
                    view.on_plan(payload, wall_ns)
                else:
                    view.on_status(payload, wall_ns)
            if idle:
                stop.wait(0.01)
    finally:
        for sub in subs.values():
            sub.close()
        server.stop()
        if writer is not None:
            writer.close()
        session.close()
    if args.snapshot and view.last_planned is not None:
        import cv2

        rgb, points, ok = view.last_planned
        image = draw.with_plan(rgb, points, spec.raster, ok, scale=SNAPSHOT_SCALE)
        cv2.imwrite(str(args.snapshot), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    print(f"tiwm-view: done {json.dumps(view.counts)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
