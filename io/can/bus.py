"""CAN buses and the sender thread.

Bus selection follows python-can: -i/--interface, -c/--channel, --bitrate, --fd,
--data-bitrate; only the flags given are passed to can.Bus, so python-can's configuration
file (~/.canrc, can.ini) and environment (CAN_INTERFACE, CAN_CHANNEL, ...) fill the rest.
With neither, the bus is `virtual` channel `tiwm` (in-process only).

The sender never stalls the planning loop: the loop hands over packed frames without
waiting; a thread sends them with a bounded timeout per frame, produces heartbeats and
control targets on a fixed cycle with fresh counters and CRCs, counts every bus error,
and reopens the bus with backoff. Every control target passes the command gate it is given
(tiwm.safety.gate) between sampling the plan and packing the frame.
"""

from __future__ import annotations

import argparse
import collections
import threading
import time
from dataclasses import dataclass, field

import can

from tiwm.io.can.protocol import Frame, Protocol
from tiwm.io.host.process import named
from tiwm.io.plan import EngineKind, Plan, Precision, State

DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "tiwm"
MULTICAST_GROUP = "239.74.163.2"  # for udp_multicast, only inside a private network namespace


def add_can_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("CAN (python-can)")
    g.add_argument(
        "-i",
        "--interface",
        help="python-can interface (socketcan, udp_multicast, virtual, ...); "
        "default: python-can's config/environment, else virtual",
    )
    g.add_argument("-c", "--channel", help="channel (can0, vcan0, 239.74.163.2, ...)")
    g.add_argument("--bitrate", type=int, help="nominal bitrate in bit/s (e.g. 500000)")
    g.add_argument("--fd", action="store_true", help="CAN FD: use the 64-byte message set")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bitrate in bit/s (e.g. 2000000)")


def bus_kwargs(args) -> dict:
    kw: dict = {}
    if args.interface:
        kw["interface"] = args.interface
    if args.channel:
        kw["channel"] = args.channel
    if args.bitrate:
        kw["bitrate"] = args.bitrate
    if args.fd:
        kw["fd"] = True
    if args.data_bitrate:
        kw["data_bitrate"] = args.data_bitrate
    if "interface" not in kw:
        configured: dict
        try:
            configured = dict(can.util.load_config())
        except Exception:  # a malformed python-can configuration: as if there were none
            configured = {}
        if not configured.get("interface"):
            kw["interface"] = DEFAULT_INTERFACE
            kw.setdefault("channel", DEFAULT_CHANNEL)
    if kw.get("interface") == "udp_multicast":
        kw.setdefault("channel", MULTICAST_GROUP)
    return kw


def open_bus(kwargs: dict) -> can.BusABC:
    return can.Bus(**kwargs)


def to_message(frame: Frame, fd: bool) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False, is_fd=fd, bitrate_switch=fd
    )


@dataclass
class HeartbeatFigures:
    """What the heartbeat carries, kept current by whoever owns the figures (the runtime's loop)
    and read by the sender on its cycle: no call back into the loop."""

    state: State = State.INIT
    received: int = 0
    rejected: int = 0
    deadline_misses: int = 0
    bundle_hash: str = ""
    precision: Precision = Precision.FP32
    limits_hash: str = ""
    source_conflict: bool = False
    engine: EngineKind = EngineKind.CPU


@dataclass
class SenderStats:
    frames_sent: int = 0
    frames_failed: int = 0
    plans_sent: int = 0
    plans_superseded: int = 0  # a newer plan arrived before the older one was sent
    plans_expired: int = 0  # older than the hard limit before it could be sent: never sent
    plans_failed: int = 0  # the bus refused one of its frames: the rest is not sent (receivers drop it)
    heartbeats_sent: int = 0
    controls_sent: int = 0
    reopens: int = 0
    errors: dict = field(default_factory=dict)
    last_error: str = ""
    last_send_ms: float = 0.0
    control_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4096))  # sample+gate+pack

    def to_dict(self) -> dict:
        return {**self.__dict__, "control_ms": list(self.control_ms)}


@dataclass
class _PendingPlan:
    plan: Plan
    frames: list[Frame]
    ready_monotonic: float


class CanSender:
    """Sends plans as they come, and heartbeat + control target every `cycle_s`.

    `figures` (HeartbeatFigures) is what the heartbeat says. `gate` has target(points, dt, t, now)
    -> a command with speed, accel, curvature and clamped (tiwm.safety.gate.CommandGate): it samples
    the plan and bounds every control target before it is packed.
    """

    def __init__(
        self,
        protocol: Protocol,
        bus_factory,
        figures: HeartbeatFigures,
        gate,
        cycle_s: float = 0.1,
        send_timeout_s: float = 0.005,
        max_plan_age_s: float = 1.0,
        actuator_delay_s: float = 0.2,
        reopen_after: int = 3,
        backoff_s: tuple[float, float] = (0.1, 2.0),
    ):
        self.proto = protocol
        self._bus_factory = bus_factory
        self.figures = figures
        self.gate = gate
        self.cycle_s, self.send_timeout_s = cycle_s, send_timeout_s
        self.max_plan_age_s, self.actuator_delay_s = max_plan_age_s, actuator_delay_s
        self.reopen_after, self.backoff_s = reopen_after, backoff_s
        self.stats = SenderStats()
        self.last_control: dict = {}  # the last control target sent, as the status topic shows it
        self._bus: can.BusABC | None = None
        self._failures_in_row = 0
        self._next_reopen = 0.0
        self._backoff = backoff_s[0]
        self._cond = threading.Condition()
        self._pending: _PendingPlan | None = None
        self._latest: _PendingPlan | None = None  # the last plan sent: source of control targets
        self._plan_send_ms: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=named(self._run, "tiwm-can-tx"), name="tiwm-can-tx", daemon=True)
        self._start = time.monotonic()

    # --- the planning loop's side: never blocks ---------------------------------------------
    def start(self, bus: can.BusABC | None = None) -> None:
        """Start sending, on `bus` if given (opened by the caller, who checked its configuration)."""
        if bus is not None:
            self._bus = bus
        else:
            self._open()
        self._thread.start()

    def submit(self, plan: Plan, frames: list[Frame], ready_monotonic: float) -> None:
        with self._cond:
            if self._pending is not None:
                self.stats.plans_superseded += 1
            self._pending = _PendingPlan(plan, frames, ready_monotonic)
            self._cond.notify()

    def withdraw(self) -> None:
        """Stop control targets from the latest plan (the runtime went stale or faulted)."""
        with self._cond:
            self._latest = None
            self._pending = None

    def send_ms(self, plan_seq: int) -> float | None:
        return self._plan_send_ms.pop(plan_seq, None)

    def stop(self, final_status: bool = True) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(timeout=0.25)
        if final_status:
            self._send_heartbeat()
        self._close()

    # --- the sender thread --------------------------------------------------------------------
    def _open(self) -> None:
        try:
            self._bus = self._bus_factory()
            self._failures_in_row = 0
            self._backoff = self.backoff_s[0]
        except Exception as exc:  # python-can raises many types when an interface is missing
            self._bus = None
            self._count_error(exc)
            self._next_reopen = time.monotonic() + self._backoff
            self._backoff = min(self._backoff * 2, self.backoff_s[1])

    def _close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:
                pass
            self._bus = None

    def _count_error(self, exc: Exception) -> None:
        kind = type(exc).__name__
        self.stats.errors[kind] = self.stats.errors.get(kind, 0) + 1
        self.stats.last_error = f"{kind}: {exc}"

    def _send(self, frame: Frame) -> bool:
        if self._bus is None:
            if time.monotonic() >= self._next_reopen:
                self.stats.reopens += 1
                self._open()
            if self._bus is None:
                self.stats.frames_failed += 1
                return False
        try:
            self._bus.send(to_message(frame, self.proto.fd), timeout=self.send_timeout_s)
        except Exception as exc:  # CanError, OSError, ValueError from a closed or full bus
            self.stats.frames_failed += 1
            self._count_error(exc)
            self._failures_in_row += 1
            if self._failures_in_row >= self.reopen_after:
                self._close()
                self._next_reopen = time.monotonic() + self._backoff
                self._backoff = min(self._backoff * 2, self.backoff_s[1])
            return False
        self._failures_in_row = 0
        self.stats.frames_sent += 1
        return True

    def _send_plan(self, p: _PendingPlan) -> None:
        if time.monotonic() - p.ready_monotonic > self.max_plan_age_s:
            self.stats.plans_expired += 1
            return
        t0 = time.perf_counter()
        ok = all(self._send(f) for f in p.frames)  # stops at the first refused frame
        self._plan_send_ms[p.plan.plan_seq] = (time.perf_counter() - t0) * 1e3
        if len(self._plan_send_ms) > 64:
            self._plan_send_ms.pop(next(iter(self._plan_send_ms)))
        if ok:
            self.stats.plans_sent += 1
        else:
            self.stats.plans_failed += 1
        self._latest = p

    def _send_heartbeat(self) -> None:
        f = self.figures
        frames = self.proto.pack_heartbeat(
            f.state,
            f.received,
            f.rejected,
            self.stats.plans_sent,
            f.deadline_misses,
            f.bundle_hash,
            f.precision,
            time.monotonic() - self._start,
            self.gate.commands_clamped,
            f.limits_hash,
            f.source_conflict,
            f.engine,
        )
        for frame in frames:
            self._send(frame)
        self.stats.heartbeats_sent += 1

    def _send_control(self) -> None:
        p = self._latest
        if p is None:
            return
        age = time.monotonic() - p.ready_monotonic
        if age > self.max_plan_age_s:  # never resend a plan older than the hard limit
            self._latest = None
            return
        since_capture = age + p.plan.latency_ms / 1e3
        t0 = time.perf_counter()
        cmd = self.gate.target(p.plan.points, p.plan.point_dt, since_capture + self.actuator_delay_s, time.monotonic())
        frame = self.proto.pack_control(
            p.plan.plan_seq,
            p.plan.status,
            cmd.speed,
            cmd.accel,
            cmd.curvature,
            self.actuator_delay_s * 1e3,
            clamped=bool(cmd.clamped),
        )
        self.stats.control_ms.append((time.perf_counter() - t0) * 1e3)
        self._send(frame)
        self.last_control = {
            "plan_seq": p.plan.plan_seq,
            "status": str(p.plan.status),
            "speed_mps": cmd.speed,
            "accel_mps2": cmd.accel,
            "curvature_per_m": cmd.curvature,
            "clamped": list(cmd.clamped),
            "sent_wall_ns": time.time_ns(),
        }
        self.stats.controls_sent += 1

    def _run(self) -> None:
        next_cycle = time.monotonic()
        while not self._stop.is_set():
            with self._cond:
                timeout = next_cycle - time.monotonic()
                if self._pending is None and timeout > 0:
                    self._cond.wait(timeout)
                pending, self._pending = self._pending, None
            try:
                if pending is not None:
                    self._send_plan(pending)
                if time.monotonic() >= next_cycle:
                    self._send_heartbeat()
                    self._send_control()
                    next_cycle += self.cycle_s
                    if time.monotonic() > next_cycle:  # fell behind (starved): resync, never burst
                        next_cycle = time.monotonic() + self.cycle_s
            except Exception as exc:  # the thread must survive anything the status callback raises
                self._count_error(exc)
