"""tiwm-runtime: plan from Zenoh scenes on the CPU and emit trajectory commands on CAN."""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from tiwm.engine import EngineError, add_engine_args, candidates
from tiwm.engine import config_from_args as engine_config
from tiwm.errors import TiwmError
from tiwm.io.bundle.manifest import BundleError, load_bundle
from tiwm.io.bundle.signing import verify_signature
from tiwm.io.can.bus import add_can_args, bus_kwargs, open_bus
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.host.process import named, normal_scheduling, realtime, stop_event
from tiwm.io.host.supervisor import Supervisor
from tiwm.io.zenoh.transport import (
    BoundedSubscriber,
    Keys,
    Publishers,
    TransportError,
    add_zenoh_args,
    config_from_args,
    open_session,
)
from tiwm.safety.control import speed_profile
from tiwm.safety.gate import command_gate
from tiwm.safety.limits import LimitsError, load_limits

from .invalid import DEFAULT_POLICY, POLICIES, WithholdInvalid
from .loop import BUDGET_AROUND_TICK_MS, BUDGET_TICK_FACTOR, QUEUE_CAPACITY, STAGES, Runtime, RuntimeConfig, reconcile
from .maps import MapCache
from .model import Model
from .sender import CanSender

DEFAULT_BUNDLE = Path("build/tiwm")
STOP_DEADLINE_S = 2.0  # SIGINT/SIGTERM end the process within this, in every state
SERVE_JOIN_S = 0.8  # the serving thread's time to stop by itself; the rest is for a bounded close
CLOSE_STEP_S = 0.35  # each part's close (status, final heartbeat, Zenoh session)
DEFAULT_REALTIME_PRIORITY = 0  # off: SCHED_FIFO measured worse, the GIL inverts priorities (docs/benchmark.md)


def _number(kind, low: float, high: float | None = None, low_open: bool = True):
    """An argparse type: a number in (low, high] (or [low, high]), else one line that says so."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if value < low or (low_open and value == low) or (high is not None and value > high):
            bound = f"{'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}" if high is not None else "")
            raise argparse.ArgumentTypeError(f"{text} must be {bound}")
        return value

    return parse


def _cpu_list(text: str) -> list[int]:
    try:
        cpus = [int(c) for c in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of CPU numbers") from None
    available = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    if not cpus or any(c not in available for c in cpus):
        raise argparse.ArgumentTypeError(f"CPUs {text} are not all of this process's {sorted(available)}")
    return cpus


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tiwm-runtime",
        description="Receive scenes over Zenoh, plan with a TIWM "
        "bundle on the CPU within a latency budget, and send plans on CAN.",
    )
    add_zenoh_args(p)
    add_can_args(p)
    add_engine_args(p)
    p.add_argument(
        "--input",
        choices=("zenoh", "ros2"),
        default="zenoh",
        help="zenoh: the tiwm scene schema on tiwm/<vehicle>/scene (default); ros2: Autoware's topics over "
        "rmw_zenoh, and an Autoware Trajectory out (the 'ros2' extra; docs/ros2.md)",
    )
    _add_ros2_args(p)
    p.add_argument("--model", type=Path, default=DEFAULT_BUNDLE, help=f"bundle directory (default {DEFAULT_BUNDLE})")
    p.add_argument(
        "--trusted-key",
        type=Path,
        help="Ed25519 public key (PEM): refuse a bundle whose "
        "manifest.json.sig it did not sign (tiwm-sign; needs the 'signing' extra)",
    )
    p.add_argument(
        "--budget-ms",
        type=_number(float, 0.0),
        default=None,
        help="latency budget from scene arrival to plan ready; default: "
        f"{BUDGET_TICK_FACTOR:g} x the warm tick's median, measured at start, + {BUDGET_AROUND_TICK_MS:g} ms",
    )
    p.add_argument(
        "--vehicle-limits",
        type=Path,
        metavar="FILE",
        help="vehicle limits (.toml or .json) for the plan check and the command gate; "
        "default: the packaged conservative passenger-car limits (docs/safety.md)",
    )
    p.add_argument(
        "--invalid-plan",
        choices=POLICIES,
        default=DEFAULT_POLICY,
        help="what every output does with a plan that fails the plan check (it is always marked INVALID): "
        "last_valid (default) keeps CAN's targets and ROS 2's Trajectory on the last valid plan for its "
        "validity; stop withholds both; stop_plan serves a standstill (docs/safety.md)",
    )
    p.add_argument(
        "--velocity-smoother",
        choices=("on", "off"),
        default="on",
        help="on (default): the model's path is re-timed from the ego's measured speed within the vehicle "
        "limits' [smoother], as Autoware's velocity smoother starts from it; off: the model's own timing, "
        "which the plan check's velocity deviation judges (docs/safety.md)",
    )
    p.add_argument(
        "--speed-limits",
        choices=("on", "off"),
        default="on",
        help="on (default): the velocity smoother keeps each plan to the legal limits the scene carries "
        "along its route (route_speed_limits; the model never sees them); off: they are ignored",
    )
    p.add_argument(
        "--max-plan-age-ms",
        type=_number(float, 0.0),
        default=1000.0,
        help="never send a control target from a plan older than this (default 1000 ms)",
    )
    p.add_argument(
        "--max-rate", type=_number(float, 0.0), default=20.0, help="highest scene rate the ring is sized for (Hz)"
    )
    p.add_argument(
        "--max-scene-age-ms",
        type=_number(float, 0.0, low_open=False),
        default=1000.0,
        help="reject a scene captured longer ago than this by the wall clock as stale (default 1000 ms; "
        "0 disables it, e.g. to replay a recording with its original capture times)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="a simulator's scenes are the clock (tiwm-sim): the status after every scene as well as every 100 ms "
        "(its counters say what became of each scene), no staleness check and no silence watchdog against the "
        "wall clock; a gap in the capture times still resets the ring",
    )
    p.add_argument(
        "--realtime",
        type=_number(int, 0, 99, low_open=False),
        default=DEFAULT_REALTIME_PRIORITY,
        metavar="PRIORITY",
        help="run the loop, the inference threads and the CAN sender under SCHED_FIFO at this priority "
        "(1..99; needs CAP_SYS_NICE, else the default scheduler with a note), as openpilot does; "
        "default 0, off: measured, it made the tail worse (docs/benchmark.md)",
    )
    p.add_argument(
        "--cpus",
        type=_cpu_list,
        metavar="LIST",
        help="pin the loop, inference and CAN threads to these CPUs (e.g. 0,1); default: all",
    )
    p.add_argument("--duration", type=_number(float, 0.0), help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--stats-json", type=Path, help="write every plan's stage timings and the counters at exit")
    p.add_argument("--quiet", action="store_true", help="no state-change lines")
    return p


def _add_ros2_args(p: argparse.ArgumentParser) -> None:
    try:
        from tiwm.io.ros2.bridge import add_ros2_args
    except ImportError:  # the runtime without the ros2 extra: --input ros2 says what to install
        return
    add_ros2_args(p)


def _ros2_io(args, session, keys: Keys, log):
    """Autoware's topics in, a Trajectory and diagnostics out (beside the tiwm topics and CAN)."""
    try:
        import lanelet2  # noqa: F401  (the ros2 extra: imported where used, checked here, at start)
        import rosbags  # noqa: F401
        import xxhash  # noqa: F401

        from tiwm.io.ros2.autoware import Lanelet2Map
        from tiwm.io.ros2.bridge import AutowareInput, AutowareOutput, MapsFrom, Outputs, topics_from_args
        from tiwm.io.ros2.rmw_zenoh import Node, NodeName
    except ImportError as exc:
        raise ValueError(f"--input ros2 needs the ros2 extra (pip install 'tiwm-edge[ros2]'): {exc}") from None
    lanelet = Lanelet2Map.from_file(args.lanelet2_map, args.lanelet2_origin) if args.lanelet2_map else None
    if lanelet is not None:
        log(f"tiwm-runtime: ros2: map {lanelet.map_id} from {args.lanelet2_map}: {len(lanelet.data.features)} features")
    node = Node(session, NodeName(domain=args.ros2_domain), args.ros2_attachment)
    topics = topics_from_args(args)
    source = AutowareInput(node, topics, args.vehicle, lanelet, QUEUE_CAPACITY, log)
    autoware = AutowareOutput(node, topics, speed_profile)
    trajectory = WithholdInvalid(autoware, args.invalid_plan, args.max_plan_age_ms / 1e3)
    publish = Outputs(Publishers(session, keys), trajectory)
    return source, publish, MapsFrom(source), node


def latency_summary(records) -> str:
    if not records:
        return "no plans"
    lines = [f"{'stage':<9}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}"]
    for stage in (*STAGES, "latency_ms"):
        v = np.array([r[stage] for r in records if stage in r])
        if len(v):
            name = "latency" if stage == "latency_ms" else stage
            lines.append(f"{name:<9}{np.percentile(v, 50):9.2f}{np.percentile(v, 99):9.2f}{v.max():9.2f}")
    return "\n".join(lines)


class Parts:
    """What the serving thread has opened, closed once and within bounds by whichever thread gets there."""

    def __init__(self, log=print):
        self.log = log
        self.runtime: Runtime | None = None
        self.sender: CanSender | None = None
        self.session = None
        self.io: list = []  # the subscriber and publishers, closed after the runtime's last status
        self.rc = 1
        self.closing = threading.Event()
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            if self.closing.is_set():
                return
            self.closing.set()
        if self.runtime is not None:
            _bounded(self.runtime.close, CLOSE_STEP_S)  # STOPPED on the status topic
        else:  # stopped while starting (timing the engines, say): the state machine never began
            self.log("tiwm-runtime: state INIT -> STOPPED")
        for part in self.io:
            _bounded(part.close, CLOSE_STEP_S)
        if self.sender is not None:
            _bounded(lambda: self.sender.stop(final_status=True), CLOSE_STEP_S)  # STOPPED on CAN
        if self.session is not None:
            _bounded(self.session.close, CLOSE_STEP_S)  # a router that is gone must not hold us


def _bounded(fn, timeout_s: float) -> bool:
    """Run fn on a daemon thread; True if it finished within timeout_s."""
    t = threading.Thread(target=fn, name=f"tiwm-close-{getattr(fn, '__name__', 'part')}", daemon=True)
    t.start()
    t.join(timeout_s)
    return not t.is_alive()


def _open_first_bus(kw: dict):
    """The bus, opened once at start: an interface python-can does not know or a channel it cannot
    use is a configuration error (None and the reason), not a fault to retry forever."""
    can_log = logging.getLogger("can")
    level = can_log.level
    can_log.setLevel(logging.CRITICAL)  # a half-built bus complains at collection that it was not shut down
    try:
        return open_bus(kw), None
    except Exception as exc:  # python-can raises CanInterfaceNotImplementedError, OSError, ValueError, ...
        return None, f"{type(exc).__name__}: {exc}"
    finally:
        gc.collect()
        can_log.setLevel(level)


class StartError(TiwmError):
    """A foreseeable mistake in what the runtime was given: one line and exit code 2."""


def _open(args, log, parts: Parts) -> Runtime:
    """Everything the loop is handed, opened and checked; StartError says what is wrong."""
    try:
        bundle = load_bundle(args.model)
        if args.trusted_key:
            verify_signature(bundle.root, args.trusted_key)
    except BundleError as exc:
        raise StartError(f"refusing bundle: {exc}") from None
    engine = engine_config(args)
    try:
        measured = [e.name for e in candidates(engine)]
        if len(measured) > 1:  # a second or two: say why the start pauses
            log(f"tiwm-runtime: engine auto: timing {' and '.join(measured)} on this bundle's graphs")
        model = Model(bundle, engine)
    except EngineError as exc:
        raise StartError(f"engine: {exc}") from None
    except BundleError as exc:
        raise StartError(f"refusing bundle: {exc}") from None
    try:
        limits = load_limits(args.vehicle_limits)
    except LimitsError as exc:
        raise StartError(f"vehicle limits: {exc}") from None
    kw = bus_kwargs(args)
    bus, why = _open_first_bus(kw)
    if bus is None:
        raise StartError(
            f"CAN: cannot open interface {kw.get('interface', '(configured)')!r} channel "
            f"{kw.get('channel', '(configured)')!r}: {why}"
        )
    try:
        normal_scheduling()  # Zenoh's own threads keep the default scheduler
        parts.session = open_session(config_from_args(args))
    except TransportError as exc:
        bus.shutdown()
        raise StartError(str(exc)) from None
    proto = Protocol(fd=args.fd)
    heartbeat = Heartbeat()
    parts.sender = sender = CanSender(
        proto,
        lambda: open_bus(kw),
        heartbeat,
        command_gate(proto, limits),
        actuator_delay_s=limits.actuator.delay_s,
        max_plan_age_s=args.max_plan_age_ms / 1e3,
    )
    keys = Keys(args.vehicle)
    if args.input == "ros2":
        try:
            scenes, publish, maps, node = _ros2_io(args, parts.session, keys, log)
        except ValueError as exc:
            bus.shutdown()
            raise StartError(f"ros2: {exc}") from None
        parts.io = [scenes, publish, node]
    else:
        scenes = BoundedSubscriber(parts.session, keys.scene, QUEUE_CAPACITY)
        publish = Publishers(parts.session, keys)
        parts.io = [scenes, publish]
        maps = MapCache(parts.session, keys.map, log)  # fetched off the loop's thread: never stalls a tick
    max_age = args.max_scene_age_ms / 1e3 if args.max_scene_age_ms > 0 and not args.lockstep else None
    config = RuntimeConfig(
        vehicle=args.vehicle,
        budget_ms=args.budget_ms,
        max_rate_hz=args.max_rate,
        limits=limits,
        max_scene_age_s=max_age,
        lockstep=args.lockstep,
        invalid_policy=args.invalid_plan,
        velocity_smoother=args.velocity_smoother == "on",
        speed_limits=args.speed_limits == "on",
    )
    supervisor = Supervisor()  # systemd's READY, watchdog and STOPPING where NOTIFY_SOCKET is set
    parts.runtime = Runtime(
        model,
        sender,
        proto,
        config,
        scenes=scenes,
        publish=publish,
        maps=maps,
        heartbeat=heartbeat,
        supervisor=supervisor,
        log=log,
    )
    sender.start(bus)
    log(f"tiwm-runtime: {model.describe()}")
    log(
        f"tiwm-runtime: bundle {bundle.root} ({bundle.precision}, {bundle.short_hash}"
        f"{', signature valid' if args.trusted_key else ''}), "
        f"CAN {kw.get('interface', 'configured')} {'FD' if args.fd else 'classic'}, "
        f"budget {_budget_words(args.budget_ms)}, "
        f"vehicle limits {limits.name!r} ({limits.short_hash}), velocity smoother {args.velocity_smoother}, "
        f"speed limits {args.speed_limits if args.velocity_smoother == 'on' else 'off (no smoother)'}"
    )
    return parts.runtime


def _budget_words(budget_ms: float | None) -> str:
    return "auto (from the warm tick)" if budget_ms is None else f"{budget_ms:g} ms"


def _serve(args, stop: threading.Event, log, parts: Parts) -> None:
    log("tiwm-runtime: state INIT")
    scheduling = realtime(args.realtime, args.cpus) if args.realtime or args.cpus else None  # before any thread
    try:
        runtime = _open(args, log, parts)
    except TiwmError as exc:  # the one boundary: what the user gave is wrong, say so in a line
        print(f"tiwm-runtime: error: {exc}", file=sys.stderr)
        parts.rc = 2
        return
    if scheduling is not None:
        log(f"tiwm-runtime: {scheduling}")  # the loop and what it starts (warm-up, sender) inherit it
    try:
        runtime.run(stop)
    finally:
        parts.close()
    _report(args, runtime, parts)
    parts.rc = 0


def _report(args, runtime: Runtime, parts: Parts) -> None:
    """The counters, whether they reconcile, the latency by stage, and --stats-json."""
    sender = parts.sender
    assert sender is not None
    counters = runtime.counter_snapshot()
    unreconciled = reconcile(counters)
    print(f"tiwm-runtime: counters {json.dumps(counters)}", flush=True)
    if unreconciled:  # a bookkeeping defect: say so, never hide it
        print(f"tiwm-runtime: error: counters do not reconcile: {'; '.join(unreconciled)}", file=sys.stderr, flush=True)
    else:
        print("tiwm-runtime: counters reconcile: every scene and every plan in exactly one bucket", flush=True)
    print(
        "tiwm-runtime: latency summary (scene arrival to plan ready, by stage)\n"
        + latency_summary(list(runtime.records)),
        flush=True,
    )
    if args.stats_json:
        args.stats_json.write_text(
            json.dumps(
                {
                    "budget_ms": runtime.budget_ms,
                    "warm_tick": dataclasses.asdict(runtime.warm_tick),
                    "engine": runtime.model.describe(),
                    "counters": counters,
                    "unreconciled": unreconciled,
                    "rejected": runtime.counters.rejected,
                    "unplanned": runtime.counters.unplanned,
                    "plan_check": runtime.counters.plan_check,
                    "gate_clamps": sender.gate.clamps,
                    "sender": sender.stats.to_dict(),
                    "sends": sender.sends.to_list(),
                    "records": list(runtime.records),
                }
            )
        )


def main(argv: list[str] | None = None) -> int:
    """The serving thread does the work; this one waits for SIGINT/SIGTERM (or --duration) and makes
    sure the process ends within STOP_DEADLINE_S of it, whatever the serving thread is stuck in."""
    args = build_parser().parse_args(argv)
    stop = stop_event()
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, flush=True))
    parts = Parts(log)
    worker = threading.Thread(
        target=named(_serve, "tiwm-loop"), args=(args, stop, log, parts), name="tiwm-loop", daemon=True
    )
    worker.start()
    ends = time.monotonic() + args.duration if args.duration else None
    while worker.is_alive() and not stop.wait(0.05):
        if ends is not None and time.monotonic() >= ends:
            stop.set()
    worker.join(SERVE_JOIN_S)
    if worker.is_alive() and parts.closing.is_set():  # closing by itself: each step is bounded
        worker.join(STOP_DEADLINE_S - SERVE_JOIN_S - 0.1)
    if worker.is_alive():  # stuck in a long call (inference, a close): end from here, within the deadline
        print(
            f"tiwm-runtime: the serving thread did not stop within {SERVE_JOIN_S:g} s; closing from the main thread",
            file=sys.stderr,
            flush=True,
        )
        parts.close()
        _exit_now(0)
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        _exit_now(parts.rc)  # a library's non-daemon thread must not hold the interpreter at exit
    return parts.rc


def _exit_now(rc: int) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    sys.exit(main())
