"""The runtime's CAN sender: plans as they come, a control target after each and on the DBC's cycle,
and the heartbeat, on one thread that never stalls the planning loop.

Frames go to the bus through a tiwm.io.can.bus.FrameWriter (sealed, with a bounded timeout, reopened
with backoff), which one lock keeps to one thread at a time. The loop sends a packed plan's frames
itself (`send`) for at most a bounded time, so that no thread hand-over stands between a plan and the
bus driver; what is left then, or the whole plan while the bus is closed or held, goes to the thread
(`submit`), which never blocks its caller. Heartbeats go
out on the DBC's cycle. A control target goes out right after each new plan is sent (never sooner
than CONTROL_MIN_GAP_SHARE of the DBC's cycle after the last one), and on the cycle from the latest
plan while no new one comes. Every control target passes the command gate it is given
(tiwm.safety.gate) between sampling the plan and packing the frame. What an INVALID plan leaves the
targets to is the runtime's policy (tiwm.runtime.invalid), handed in with each plan.

Every plan handed to `submit` ends in exactly one count: sent, failed (the bus refused a frame),
superseded (a newer plan came before it was sent), expired (older than the hard limit), or
withdrawn (the runtime stopped serving plans, or the sender stopped, before it was sent).
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from tiwm.io.can.bus import BusStats, FrameWriter
from tiwm.io.can.protocol import Frame, Heartbeat, Protocol
from tiwm.io.host.process import named
from tiwm.io.plan import Plan

CONTROL_MIN_GAP_SHARE = 0.9  # a plan's control target waits until 0.9 cycles after the last one
SEND_RECORDS = 100_000  # per-plan send stamps kept (a preallocated ring: constant memory)
TARGETS = ("plan", "keep", "none")  # where control targets come from after a plan (CanSender.submit)
SEND_WITHIN_S = 0.05  # the most `send` spends handing a plan's frames to the bus driver on the caller's thread
#                     (a classic plan on a real 500 kbit/s bus takes about 20 ms); this thread sends what is left


@dataclass
class SenderStats(BusStats):
    plans_sent: int = 0
    plans_superseded: int = 0  # a newer plan arrived before the older one was sent
    plans_expired: int = 0  # older than the hard limit before it could be sent: never sent
    plans_failed: int = 0  # the bus refused one of its frames: the rest is not sent (receivers drop it)
    plans_withdrawn: int = 0  # the runtime stopped serving plans (STALE, FAULT, WARMING) or the sender stopped
    heartbeats_sent: int = 0
    controls_sent: int = 0
    control_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4096))  # sample+gate+pack

    def to_dict(self) -> dict:
        return {**self.__dict__, "control_ms": list(self.control_ms)}

    def plans_ended(self) -> int:
        """Plans that reached an end: each submitted plan lands in exactly one of these."""
        return self.plans_sent + self.plans_failed + self.plans_superseded + self.plans_expired + self.plans_withdrawn


class SendRecords:
    """Per sent plan: when its last frame was handed to the bus driver and when the first control
    target made from it was (wall clock, ns), in a preallocated ring."""

    def __init__(self, capacity: int = SEND_RECORDS):
        self._rows = np.zeros(capacity, dtype=[("plan_seq", "i8"), ("handed_ns", "i8"), ("control_ns", "i8")])
        self._next = 0

    def handed(self, plan_seq: int) -> None:
        row = self._rows[self._next % len(self._rows)]
        row["plan_seq"], row["handed_ns"], row["control_ns"] = plan_seq, time.time_ns(), 0
        self._next += 1

    def control(self, plan_seq: int) -> None:
        """The first control target from the newest sent plan (later ones from it are not stamped)."""
        if self._next:
            row = self._rows[(self._next - 1) % len(self._rows)]
            if row["plan_seq"] == plan_seq and not row["control_ns"]:
                row["control_ns"] = time.time_ns()

    def to_list(self) -> list[dict]:
        n = min(self._next, len(self._rows))
        idx = [i % len(self._rows) for i in range(self._next - n, self._next)]
        return [
            {"plan_seq": int(r["plan_seq"]), "handed_ns": int(r["handed_ns"]), "control_ns": int(r["control_ns"])}
            for r in self._rows[idx]
        ]


@dataclass
class _PendingPlan:
    plan: Plan
    frames: list[Frame]  # unsealed
    ready_monotonic: float
    age_at_ready_s: float  # capture time to ready: where the plan's time axis stood when it was made
    targets: str = "plan"  # where the control targets come from once it is sent (CanSender.submit)
    target_plan: Plan | None = None


class CanSender:
    """Sends plans as they come, a control target after each and on the DBC's cycle, and the heartbeat.

    `heartbeat` (Heartbeat) is what the heartbeat says. `gate` has target(points, dt, t, now) -> a
    command with speed, accel, curvature and clamped (tiwm.safety.gate.CommandGate): it samples the
    plan and bounds every control target before it is packed. The cycles come from the DBC
    (`protocol.control_cycle_s`, `protocol.heartbeat_cycle_s`).
    """

    def __init__(
        self,
        protocol: Protocol,
        bus_factory,
        heartbeat: Heartbeat,
        gate,
        send_timeout_s: float = 0.005,
        max_plan_age_s: float = 1.0,
        actuator_delay_s: float = 0.2,
        reopen_after: int = 3,
        backoff_s: tuple[float, float] = (0.1, 2.0),
    ):
        self.proto = protocol
        self.heartbeat = heartbeat
        self.gate = gate
        self.control_cycle_s, self.heartbeat_cycle_s = protocol.control_cycle_s, protocol.heartbeat_cycle_s
        self.max_plan_age_s, self.actuator_delay_s = max_plan_age_s, actuator_delay_s
        self.stats = SenderStats()
        self.writer = FrameWriter(protocol, bus_factory, self.stats, send_timeout_s, reopen_after, backoff_s)
        self._bus_lock = threading.Lock()  # the writer (its bus and its E2E counters) to one thread at a time
        self.sends = SendRecords()
        self.last_control: dict = {}  # the last control target sent, as the status topic shows it
        self._cond = threading.Condition()
        self._pending: _PendingPlan | None = None  # a whole plan not yet begun: a newer one supersedes it
        self._rest: _PendingPlan | None = None  # the frames left of a plan begun on the bus: always finished first
        self._latest: _PendingPlan | None = None  # the last plan sent: source of control targets
        self._plan_on_bus = False  # a plan's last frame was handed over: the thread makes its control target
        self._stop = threading.Event()
        self._thread = threading.Thread(target=named(self._run, "tiwm-can-tx"), name="tiwm-can-tx", daemon=True)
        self._start = time.monotonic()

    # --- the planning loop's side: bounded, or never blocks -----------------------------------
    def start(self, bus: can.BusABC | None = None) -> None:
        """Start sending, on `bus` if given (opened by the caller, who checked its configuration)."""
        self.writer.open(bus)
        self._thread.start()

    def send(
        self,
        plan: Plan,
        frames: list[Frame],
        ready_monotonic: float,
        age_at_ready_s: float = 0.0,
        targets: str = "plan",
        target_plan: Plan | None = None,
        within_s: float = SEND_WITHIN_S,
    ) -> None:
        """As `submit`, but the caller's thread hands the frames to the bus driver itself, for at most
        within_s; the thread then makes the plan's control target. Frames of a plan begun on the bus go
        first: receivers take whole plans. What is left after within_s (a slow bus), or the whole plan
        while the bus is closed (the thread reopens it) or held by the thread that long, the thread sends."""
        pending = self._pending_plan(plan, frames, ready_monotonic, age_at_ready_s, targets, target_plan)
        deadline = time.monotonic() + within_s
        if not self._bus_lock.acquire(timeout=within_s):
            self._hand_over(pending)
            return
        try:
            if not self.writer.is_open:  # reopening it is the thread's: it may block
                self._hand_over(pending)
                return
            with self._cond:
                begun, self._rest = self._rest, None
                if self._pending is not None:  # a whole plan the thread holds is older than this one
                    self.stats.plans_superseded += 1
                    self._pending = None
            if begun is not None and (left := self._send_frames(begun, deadline)):
                with self._cond:  # out of time on the older plan: the thread finishes it, then sends this one
                    self._rest = dataclasses.replace(begun, frames=left)
                    self._hand_over_locked(pending)
                return
            if left := self._send_frames(pending, deadline):
                with self._cond:
                    self._rest = dataclasses.replace(pending, frames=left)
                    self._cond.notify_all()
        finally:
            self._bus_lock.release()

    def submit(
        self,
        plan: Plan,
        frames: list[Frame],
        ready_monotonic: float,
        age_at_ready_s: float = 0.0,
        targets: str = "plan",
        target_plan: Plan | None = None,
    ) -> None:
        """Hand over a packed plan, to be sent by the thread. age_at_ready_s is the time from its scene's
        capture to ready (at least its latency): control targets are sampled at that age plus the time
        since, plus the actuator delay. Once it is sent, its control targets come from it (targets
        "plan", or from target_plan where given), stay with the plan before it ("keep": until that one's
        hard age limit), or stop ("none"): the runtime's INVALID policy (tiwm.runtime.invalid)."""
        self._hand_over(self._pending_plan(plan, frames, ready_monotonic, age_at_ready_s, targets, target_plan))

    @staticmethod
    def _pending_plan(plan, frames, ready_monotonic, age_at_ready_s, targets, target_plan) -> _PendingPlan:
        if targets not in TARGETS:
            raise ValueError(f"targets {targets!r} is not one of {', '.join(TARGETS)}")
        age = max(age_at_ready_s, plan.latency_ms / 1e3)
        return _PendingPlan(plan, frames, ready_monotonic, age, targets, target_plan)

    def _hand_over(self, pending: _PendingPlan) -> None:
        with self._cond:
            self._hand_over_locked(pending)

    def _hand_over_locked(self, pending: _PendingPlan) -> None:
        if self._pending is not None:
            self.stats.plans_superseded += 1
        self._pending = pending
        self._cond.notify_all()

    def withdraw(self) -> None:
        """Stop control targets from the latest plan, and drop (and count) one not yet sent: the
        runtime went stale, faulted or is warming up again."""
        with self._cond:
            self._latest = None
            self._plan_on_bus = False
            if self._pending is not None:
                self.stats.plans_withdrawn += 1
                self._pending = None
            if self._rest is not None:  # begun on the bus: finished there (receivers take whole plans), no targets
                self._rest.targets = "none"
            self._cond.notify_all()

    def stop(self, final_status: bool = True) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(timeout=0.25)
        with self._cond:
            for waiting in (self._rest, self._pending):  # never (wholly) sent: the sender stopped first
                if waiting is not None:
                    self.stats.plans_withdrawn += 1
            self._rest = self._pending = None
        if final_status:
            self._send_heartbeat()
        self.writer.close()

    # --- whichever thread holds the bus lock ----------------------------------------------------
    def _send_frames(self, p: _PendingPlan, deadline: float = float("inf")) -> list[Frame]:
        """The plan's frames to the bus until the deadline (the caller holds the bus lock): the frames
        left then, none once the plan has its count."""
        if time.monotonic() - p.ready_monotonic > self.max_plan_age_s:
            self.stats.plans_expired += 1
            return []
        for i, frame in enumerate(p.frames):
            if i and time.monotonic() > deadline:
                return p.frames[i:]
            if not self.writer.send(frame):  # stops at the first refused frame
                self._ended(p, False)
                return []
        self._ended(p, True)
        return []

    def _ended(self, p: _PendingPlan, ok: bool) -> None:
        """Every frame of the plan handed over (ok), or one refused: its count and its control targets."""
        if ok:
            self.stats.plans_sent += 1
            self.sends.handed(p.plan.plan_seq)
        else:
            self.stats.plans_failed += 1
        with self._cond:
            if p.targets == "none":
                self._latest = None
            elif p.targets == "plan":
                self._latest = (
                    p if p.target_plan is None else _PendingPlan(p.target_plan, [], p.ready_monotonic, p.age_at_ready_s)
                )
            if ok:
                self._plan_on_bus = True
                self._cond.notify_all()

    # --- the sender thread --------------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        frames = self.proto.pack_heartbeat(
            self.heartbeat,
            plans_sent=self.stats.plans_sent,
            uptime_s=time.monotonic() - self._start,
            gate_clamps=self.gate.commands_clamped,
        )
        with self._bus_lock:
            for frame in frames:
                self.writer.send(frame)
        self.stats.heartbeats_sent += 1

    def _send_control(self) -> bool:
        """A control target from the latest plan, if there is one fresh enough; True if one was made."""
        p = self._latest
        if p is None:
            return False
        age = time.monotonic() - p.ready_monotonic
        if age > self.max_plan_age_s:  # never resend a plan older than the hard limit
            self._latest = None
            return False
        since_capture = p.age_at_ready_s + age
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
        with self._bus_lock:
            sent = self.writer.send(frame)
        if sent:
            self.sends.control(p.plan.plan_seq)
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
        return True

    def _run(self) -> None:
        now = time.monotonic()
        next_heartbeat = next_control = now
        min_gap = CONTROL_MIN_GAP_SHARE * self.control_cycle_s
        last_control = -float("inf")
        while not self._stop.is_set():
            with self._cond:
                timeout = min(next_heartbeat, next_control) - time.monotonic()
                if self._pending is None and self._rest is None and not self._plan_on_bus and timeout > 0:
                    self._cond.wait(timeout)
            try:
                with self._bus_lock:  # taken under the lock, so a plan the caller sent meanwhile supersedes it
                    with self._cond:
                        rest, self._rest = self._rest, None
                    if rest is not None:
                        self._send_frames(rest)
                    with self._cond:
                        pending, self._pending = self._pending, None
                    if pending is not None:
                        self._send_frames(pending)
                with self._cond:
                    on_bus, self._plan_on_bus = self._plan_on_bus, False
                if on_bus:
                    next_control = max(time.monotonic(), last_control + min_gap)  # its target, at once or soon
                now = time.monotonic()
                if now >= next_heartbeat:
                    self._send_heartbeat()
                    next_heartbeat += self.heartbeat_cycle_s
                    if now > next_heartbeat:  # fell behind (starved): resync, never burst
                        next_heartbeat = now + self.heartbeat_cycle_s
                if time.monotonic() >= next_control:
                    if self._send_control():
                        last_control = time.monotonic()
                    next_control = time.monotonic() + self.control_cycle_s
            except Exception as exc:  # the thread must survive anything the status callback raises
                self.writer.count_error(exc)
