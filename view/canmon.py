"""tiwm-canmon: decode plans and heartbeats live (or from a log) with the project's DBC.

Checks every frame's CRC and alive counter (AUTOSAR E2E Profile 11), accepts a plan only
when whole and intact, and reports losses and corruption as counts. With --vehicle-limits it
also checks every control target against the limits and their rates, independently of the
runtime's command gate, and counts each violation. It can record with python-can's log writers
(.blf, .asc, ...), decode such a log offline with --replay, and write the decoded plans,
controls and heartbeats to MCAP (--mcap) as JSON channels that Foxglove plots.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import can

from tiwm.errors import TiwmError, boundary
from tiwm.io.can.bus import add_can_args, bus_kwargs, open_bus
from tiwm.io.can.receiver import MAX_DELTA_COUNTER, PlanReceiver
from tiwm.io.host.process import stop_event


def _checker(path: Path | None, cycle_s: float):
    if path is None:
        return None
    from tiwm.safety.gate import ControlChecker
    from tiwm.safety.limits import load_limits

    return ControlChecker(load_limits(path), cycle_s)


def _summary(rx: PlanReceiver, heartbeats: int, controls: int, checker) -> dict:
    out = {
        "frames_ok": rx.frames_ok,
        "plans": rx.plans,
        "heartbeats": heartbeats,
        "controls": controls,
        "lost_frames": rx.lost_frames,
        "errors": dict(sorted(rx.errors.items())),
    }
    if checker is not None:
        out["limit_checks"] = checker.checked
        out["limit_violations"] = dict(sorted(checker.violations.items()))
    return out


def _mcap_log(path: Path, rx: PlanReceiver):
    """Decoded events as JSON channels /can/plan, /can/control and /can/heartbeat, schemas from the DBC."""
    from tiwm.io.recording import JsonLog

    def signals(names) -> dict:
        return {"type": "object", "properties": {n: {"type": "number"} for n in names}}

    roles = rx.proto.roles
    plan = {
        "type": "object",
        "properties": {
            "plan_seq": {"type": "integer"},
            "scene_seq": {"type": "integer"},
            "status": {"type": "string"},
            "latency_ms": {"type": "number"},
            "points": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        },
    }
    beat_signals = {s.name for m in roles["heartbeat"] for s in rx.proto.msgs[m].signals}
    control = signals(s.name for s in rx.proto.msgs[roles["control"]].signals)
    control["properties"].update(timestamp={"type": "number"}, violations={"type": "array"})
    heartbeat = signals(sorted(beat_signals))
    heartbeat["properties"]["message"] = {"type": "string"}
    return JsonLog(
        path,
        {
            "/can/plan": ("tiwm.can.Plan", plan),
            "/can/control": ("tiwm.can.Control", control),
            "/can/heartbeat": ("tiwm.can.Heartbeat", heartbeat),
        },
        {"source": "tiwm-canmon", "frame_format": "CAN FD" if rx.proto.fd else "classic CAN"},
    )


def _event(kind: str, value) -> dict:
    if kind == "plan":
        return {
            "plan_seq": value.plan_seq,
            "scene_seq": value.scene_seq,
            "status": value.status,
            "latency_ms": value.latency_ms,
            "points": value.points.round(3).tolist(),
        }
    return {k: (float(v) if isinstance(v, float) else v) for k, v in value.items()}


def _describe(kind: str, value, fmt_json: bool, rx: PlanReceiver) -> str:
    if fmt_json:
        return json.dumps({"event": kind, **_event(kind, value)})
    if kind == "control":
        return (
            f"control  plan {value['PLAN_SEQ']:5d} speed {value['TARGET_SPEED']:6.2f} m/s accel "
            f"{value['TARGET_ACCEL']:6.2f} m/s^2 curvature {value['TARGET_CURVATURE']:7.4f} 1/m"
            f"{'  CLAMPED' if value.get('CLAMPED') else ''}"
        )
    if kind == "plan":
        p = value.points
        return (
            f"plan {value.plan_seq:5d} scene {value.scene_seq} {value.status:<8} latency {value.latency_ms:6.1f} ms"
            f"  p[0]=({p[0, 0]:6.2f},{p[0, 1]:6.2f})  p[39]=({p[39, 0]:6.2f},{p[39, 1]:6.2f})"
            f"  p[79]=({p[-1, 0]:6.2f},{p[-1, 1]:6.2f}) m"
        )
    if kind == "heartbeat" and "STATE" in value:
        return (
            f"heartbeat {rx.proto.names['STATE'][int(value['STATE'])]:<8} received {value['SCENES_RECEIVED']} "
            f"rejected {value['SCENES_REJECTED']} plans {value['PLANS_SENT']}"
        )
    return ""


@boundary(
    "tiwm-canmon",
    also=(
        can.CanError,
        ValueError,
        ImportError,
    ),
)
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-canmon",
        description="Decode TIWM plans and heartbeats from a CAN bus "
        "or a log, checking E2E counters, CRCs and plan completeness.",
    )
    add_can_args(p)
    p.add_argument("--log", type=Path, help="also record every frame to FILE (.blf, .asc, .log, .csv)")
    p.add_argument("--replay", type=Path, help="decode a recorded log offline instead of a live bus")
    p.add_argument("--mcap", type=Path, help="write the decoded plans, controls and heartbeats to FILE (MCAP)")
    p.add_argument("--json", action="store_true", help="print one JSON object per event")
    p.add_argument("--quiet", action="store_true", help="print only the final summary")
    p.add_argument("--heartbeats", action="store_true", help="print heartbeats too")
    p.add_argument("--controls", action="store_true", help="print control targets too")
    p.add_argument(
        "--vehicle-limits",
        type=Path,
        metavar="FILE",
        help="check every control target against these limits (tiwm.safety), count violations",
    )
    p.add_argument(
        "--max-delta-counter",
        type=int,
        default=MAX_DELTA_COUNTER,
        metavar="N",
        help=f"AUTOSAR MaxDeltaCounter: a counter step above N is a wrong sequence, its frame dropped "
        f"(default {MAX_DELTA_COUNTER}; 1 makes every gap one)",
    )
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--count", type=int, help="stop after N plans")
    args = p.parse_args(argv)
    stop = stop_event()
    if not 1 <= args.max_delta_counter <= 14:
        raise TiwmError("--max-delta-counter must be 1..14 (the counter runs 0..14)")
    rx = PlanReceiver(fd=args.fd, max_delta_counter=args.max_delta_counter)
    heartbeats = controls = 0
    try:
        checker = _checker(args.vehicle_limits, rx.proto.control_cycle_s)
    except ValueError as exc:
        raise TiwmError(f"vehicle limits: {exc}") from None
    mcap = _mcap_log(args.mcap, rx) if args.mcap else None

    def handle(msg: can.Message) -> None:
        nonlocal heartbeats, controls
        if msg.is_error_frame or msg.is_remote_frame:
            return
        value: Any
        for kind, value in rx.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp):
            heartbeats += kind == "heartbeat"
            controls += kind == "control"
            if kind == "control":
                value["timestamp"] = msg.timestamp
                if checker is not None:
                    value["violations"] = checker.feed(
                        value["TARGET_SPEED"], value["TARGET_ACCEL"], value["TARGET_CURVATURE"], msg.timestamp
                    )
            if mcap is not None:
                mcap.log(f"/can/{kind}", int(msg.timestamp * 1e9), _event(kind, value))
            if args.quiet or (kind == "heartbeat" and not args.heartbeats) or (kind == "control" and not args.controls):
                continue
            line = _describe(kind, value, args.json, rx)
            if line:
                print(line, flush=True)

    try:
        if args.replay:
            for msg in can.LogReader(str(args.replay)):
                handle(msg)
        else:
            bus = open_bus(bus_kwargs(args))
            writer = can.Logger(str(args.log)) if args.log else None
            t0 = time.monotonic()
            try:
                while not stop.is_set():
                    if args.duration is not None and time.monotonic() - t0 >= args.duration:
                        break
                    if args.count is not None and rx.plans >= args.count:
                        break
                    received = bus.recv(timeout=0.1)
                    if received is None:
                        continue
                    msg = received
                    if writer is not None:
                        writer.on_message_received(msg)
                    handle(msg)
            finally:
                if writer is not None:
                    writer.stop()
                bus.shutdown()
    finally:
        if mcap is not None:
            mcap.close()
    summary = _summary(rx, heartbeats, controls, checker)
    print(
        json.dumps({"event": "summary", **summary}) if args.json else f"tiwm-canmon: summary {json.dumps(summary)}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
