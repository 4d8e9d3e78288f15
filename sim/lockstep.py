"""Lockstep: the closed loop on simulated time, as nuPlan steps its simulations (planner input, plan,
propagate) and openpilot's process replay feeds its processes.

- After publishing scene k, the world waits for what the planner made of it. tiwm-runtime says so on
  its status topic (`--lockstep`: its counters after every scene); a baseline plans every
  scene. The plan itself is taken off the CAN bus, as the car receives it.
- No answer within OUTCOME_TIMEOUT_S of wall time is a miss, and counted.
- The car's side of the control cycle runs here, on the simulated clock: the first control target from
  a plan at its capture + the declared latency, then one every control period (the DBC's), each from
  the same command gate the sender uses (tiwm.safety.gate). The targets the runtime's sender puts on
  the bus by the wall clock are not followed.

So the same scenario gives the same history, however loaded the machine: the wall clock decides
nothing but misses.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from tiwm.io.can.protocol import Protocol
from tiwm.io.plan import Plan, State, Status
from tiwm.safety.gate import command_gate
from tiwm.safety.limits import load_limits

from .mrm import FRESH_S

CLOCKS = ("lockstep", "wall")  # simulated time (the default for scoring), or real time
OUTCOME_TIMEOUT_S = 10.0  # the runtime answers a scene in tens of ms: seconds only when it hangs
PLAN_FRAMES_TIMEOUT_S = 0.5  # a plan's frames follow its status within ms: longer only when the bus refuses them
# the runtime's states in which its sender withdraws the last plan's targets (tiwm.runtime.state.SERVES_NO_PLAN)
SERVES_NO_PLAN = ("WARMING", "STALE", "FAULT")
# what tiwm-runtime's sender does with an INVALID plan (tiwm.runtime.invalid, --invalid-plan), mirrored here
INVALID_POLICY = "last_valid"
EPS_S = 1e-9


@dataclass(frozen=True)
class SimTarget:
    """A control target on the simulated clock, with the status of the plan it came from."""

    time_s: float
    status: Status
    speed: float
    accel: float
    curvature: float
    plan_seq: int = 0
    clamped: bool = False  # the command gate changed it


class SimulatedSender:
    """The control cycle of tiwm.runtime.sender.CanSender on simulated time. A plan takes over at its
    capture + latency_s (until then the one before keeps the car), and its targets follow every
    control period, sampled actuator_delay_s ahead and bounded by the command gate, until a newer plan
    takes over, a withdrawal, or the plan's hard age limit."""

    def __init__(self, fd: bool, latency_s: float, max_plan_age_s: float = 1.0, invalid_policy: str = INVALID_POLICY):
        proto, limits = Protocol(fd), load_limits()
        self.gate = command_gate(proto, limits)
        self.cycle_s, self.actuator_delay_s = proto.control_cycle_s, limits.actuator.delay_s
        self.latency_s, self.max_plan_age_s, self.invalid_policy = latency_s, max_plan_age_s, invalid_policy
        # (takes over at, plan or None for no targets, its capture), oldest first
        self._pending: collections.deque[tuple[float, Plan | None, float]] = collections.deque()
        self._plan: Plan | None = None
        self._capture_s = self._next_s = 0.0

    def take(self, plan: Plan, capture_s: float, ready_s: float | None = None) -> None:
        """A plan off the bus, captured at capture_s; it takes over at ready_s, or else capture_s + latency_s.
        An INVALID one as the runtime's sender treats it: the plan before keeps the car for its validity
        (last_valid), no more targets (stop), or a standstill's (stop_plan)."""
        taken: Plan | None = plan
        if plan.status == Status.INVALID:
            if self.invalid_policy == "last_valid":
                return
            taken = plan.standstill() if self.invalid_policy == "stop_plan" else None
        takeover = capture_s + self.latency_s if ready_s is None else ready_s
        self._pending.append((takeover, taken, capture_s))

    def withdraw(self) -> None:
        self._plan = None
        self._pending.clear()

    def _next_times(self) -> tuple[float, float]:
        """(the next takeover, the next target from the current plan), inf for none."""
        takeover = self._pending[0][0] if self._pending else math.inf
        return takeover, self._next_s if self._plan is not None else math.inf

    def next_due_s(self) -> float:
        """When the next target or takeover is due (inf when none is)."""
        return min(self._next_times())

    def due(self, now_s: float) -> list[SimTarget]:
        """The targets whose time has come by now_s, oldest first."""
        out: list[SimTarget] = []
        while True:
            takeover, target = self._next_times()
            if min(takeover, target) > now_s + EPS_S:
                return out
            if takeover <= target + EPS_S:  # a newer plan's first target, now
                _, self._plan, self._capture_s = self._pending.popleft()
                self._next_s = takeover
                continue
            p, t = self._plan, self._next_s
            assert p is not None
            since_capture = t - self._capture_s
            if since_capture > self.max_plan_age_s:  # never a target from a plan older than the hard limit
                self._plan = None
                continue
            cmd = self.gate.target(p.points, p.point_dt, since_capture + self.actuator_delay_s, t)
            out.append(SimTarget(t, p.status, cmd.speed, cmd.accel, cmd.curvature, p.plan_seq, bool(cmd.clamped)))
            self._next_s += self.cycle_s

    def gate_stats(self) -> dict:
        g = self.gate
        return {"commands": g.commands, "clamped": g.commands_clamped, "clamps": dict(g.clamps)}


class LockstepClock:
    """The closed loop's clock in lockstep: a step begins when the one before has ended; a scene is
    put on Zenoh at once and its plan awaited (`poll(wait_s)` takes the bus's events and the
    runtime's outputs meanwhile); the targets come from the SimulatedSender. The runtime's health is
    what its status said after the newest scene; a dead planner's heartbeat stops, which the car
    notices FRESH_S of simulated time later."""

    kind = "lockstep"
    follows_bus_targets = False

    def __init__(self, sender: SimulatedSender, planner, put: Callable, poll: Callable[[float], None]):
        self.sender, self.planner, self.put, self.poll = sender, planner, put, poll
        self.plans_by_seq: dict[int, Plan] = {}  # the plans off the bus, by scene
        self.status = None  # the runtime's newest
        self.scenes_published = self.planned_seen = self.misses = 0
        self.died_at: float | None = None  # when the planner was first seen dead (simulated s)

    def begin_step(self, now: float) -> None:
        pass

    def due(self, now: float) -> list[SimTarget]:
        return self.sender.due(now)

    def heartbeat(self, arrival_s: float, state: str) -> None:
        pass  # the status after each scene says it

    def on_plan(self, plan: Plan) -> None:
        self.plans_by_seq[plan.scene_seq] = plan

    def on_status(self, status) -> None:
        self.status = status

    def publish(self, step: int, now: float, scene, payload: bytes) -> None:
        """The scene, then what the planner made of it, handed to the simulated control cycle."""
        self.put(payload, scene, step)
        self.scenes_published += 1
        plan = self._await_plan(scene.header.seq)
        if plan is not None:
            self.sender.take(plan, now)
        if not self.planner.alive() or self.runtime_state(now) in SERVES_NO_PLAN:  # as its sender would
            self.sender.withdraw()

    def runtime_state(self, now: float) -> str:
        if not self.planner.alive():
            self.died_at = now if self.died_at is None else self.died_at
            if now - self.died_at > FRESH_S:
                return "NO_HEARTBEAT"
        if self.planner.reports_status:
            return self.status.state if self.status is not None else str(State.INIT)
        return str(State.ACTIVE)

    def result(self, rows) -> dict:
        # the gate that bounded the targets the car followed (the runtime's own, in planner.gate_clamps,
        # bounded its wall-clock targets, which the car did not follow)
        return {"late_steps": None, "lockstep_misses": self.misses, "sim_gate": self.sender.gate_stats()}

    def _await_plan(self, seq: int) -> Plan | None:
        """The plan the planner made of scene seq, as the bus delivered it; None when it made none
        (warming, a rejected scene, dead) or missed (no answer in time: counted)."""
        if not self.planner.alive():
            return None
        if self.planner.reports_status:
            deadline = time.monotonic() + OUTCOME_TIMEOUT_S
            while not self._runtime_done(self.scenes_published):
                if not self.planner.alive():
                    return None
                if time.monotonic() > deadline:
                    self.misses += 1
                    return None
                self.poll(0.01)
            assert self.status is not None  # _runtime_done read it
            planned = self.status.counters["planned"]
            made, self.planned_seen = planned > self.planned_seen, planned
            if not made:
                return None
        deadline = time.monotonic() + PLAN_FRAMES_TIMEOUT_S
        while seq not in self.plans_by_seq:
            if time.monotonic() > deadline:
                self.misses += 1
                return None
            time.sleep(0.001)
            self.poll(0.0)
        plan = self.plans_by_seq[seq]
        self.plans_by_seq = {k: p for k, p in self.plans_by_seq.items() if k > seq}
        return plan

    def _runtime_done(self, scenes: int) -> bool:
        """Whether the runtime's newest status counts `scenes` scenes taken and finished."""
        c = self.status.counters if self.status is not None else None
        return c is not None and c["received"] - c["pending"] >= scenes
