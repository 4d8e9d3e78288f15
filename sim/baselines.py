"""The closed loop's baselines, on the same CAN wire as the runtime: each plans from the scene the
simulator publishes, in the simulator's process, and sends on its own python-can bus to the same
receiver and vehicle model: its plans' frames, control targets from the simulated control cycle
(tiwm.sim.lockstep.SimulatedSender, here on the wall clock: the command gate, a first target when the
plan is handed over, then one every control period) and the heartbeat, all through tiwm.io.can.bus's
FrameWriter. The runtime's own sender is the runtime's (nothing imports tiwm.runtime).

- expert: the world's own rule driver, privileged: the expert log's next 8 s (nuPlan's log-future
  planner), seen from where the ego is now;
- constant_velocity: the ego's speed from its last two scenes, held straight ahead;
- stand_still: every point at the ego (a stop, then standing).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from tiwm.io.can.bus import BusStats, FrameWriter, open_bus
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.host.process import named
from tiwm.io.plan import EngineKind, Plan, State, Status
from tiwm.io.scene.schema import Scene
from tiwm.safety.limits import load_limits
from tiwm.world.synthetic import FUTURE_DT, FUTURE_POINTS, SIM_HZ

from .lockstep import SimulatedSender
from .scenario import ExpertLog


@dataclass
class BaselineStats(BusStats):
    plans_sent: int = 0
    controls_sent: int = 0


class BaselineSender:
    """A baseline's CAN side: submit() sends the plan's frames at once; a thread sends its control
    targets as they come due and the heartbeat on the DBC's cycle."""

    def __init__(self, proto: Protocol, bus_kwargs: dict, heartbeat: Heartbeat, actuator_delay_s: float):
        self.proto, self.heartbeat, self.actuator_delay_ms = proto, heartbeat, actuator_delay_s * 1e3
        self.stats = BaselineStats()
        self.writer = FrameWriter(proto, lambda: open_bus(bus_kwargs), self.stats)
        self.cycle = SimulatedSender(proto.fd, latency_s=0.0)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._start = time.monotonic()
        self._thread = threading.Thread(target=named(self._run, "tiwm-sim-tx"), name="tiwm-sim-tx", daemon=True)
        self.writer.open()
        self._thread.start()

    def submit(self, plan: Plan, age_s: float) -> None:
        now = time.monotonic()
        with self._cond:
            if all(self.writer.send(f) for f in self.proto.pack_plan(plan)):
                self.stats.plans_sent += 1
            self.cycle.take(plan, now - age_s, ready_s=now)
            self._cond.notify()

    def stop(self, final_status: bool = True) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(timeout=0.25)
        if final_status:
            self._send_heartbeat()
        self.writer.close()

    def _send_heartbeat(self) -> None:
        clamps = self.cycle.gate.commands_clamped
        uptime_s = time.monotonic() - self._start
        for frame in self.proto.pack_heartbeat(
            self.heartbeat, plans_sent=self.stats.plans_sent, uptime_s=uptime_s, gate_clamps=clamps
        ):
            self.writer.send(frame)

    def _run(self) -> None:
        next_heartbeat = time.monotonic()
        with self._cond:  # one writer for both threads: submit() sends under it too
            while not self._stop.is_set():
                wake = min(self.cycle.next_due_s(), next_heartbeat)
                self._cond.wait(max(wake - time.monotonic(), 0.0))
                for t in self.cycle.due(time.monotonic()):
                    frame = self.proto.pack_control(
                        t.plan_seq, t.status, t.speed, t.accel, t.curvature, self.actuator_delay_ms, t.clamped
                    )
                    self.writer.send(frame)
                    self.stats.controls_sent += 1
                if time.monotonic() >= next_heartbeat:
                    self._send_heartbeat()
                    next_heartbeat = max(next_heartbeat + self.proto.heartbeat_cycle_s, time.monotonic())


class Baseline:
    """A planner fed scenes in-process, sending like the runtime does."""

    reports_status = False  # it plans every scene it is given

    def __init__(self, log: ExpertLog, group: str, fd: bool):
        self.log = log
        self.proto = Protocol(fd)
        limits = load_limits()
        self.heartbeat = Heartbeat(state=State.WARMING, engine=EngineKind.CPU, limits_hash=limits.short_hash)
        kw = {"interface": "udp_multicast", "channel": group, "fd": fd}
        self.sender = BaselineSender(self.proto, kw, self.heartbeat, limits.actuator.delay_s)
        self.plans = 0
        self._killed = False
        self._last: tuple[int, float, float] | None = None  # (step, x, y) of the previous scene

    def plan(self, scene: Scene, step: int) -> np.ndarray:
        raise NotImplementedError

    def on_scene(self, scene: Scene, step: int) -> None:
        if self._killed:
            return
        points = np.asarray(self.plan(scene, step), np.float64)
        self._last = (step, scene.ego.x, scene.ego.y)
        h = scene.header
        plan = Plan(self.plans, h.seq, h.capture_time_ns, Status.OK, points, FUTURE_DT, 0.1)
        age_s = (time.time_ns() - h.capture_time_ns) / 1e9  # as the runtime gives it: capture to ready
        self.sender.submit(plan, age_s)
        self.heartbeat.state = State.ACTIVE
        self.heartbeat.received += 1
        self.plans += 1

    def alive(self) -> bool:
        return not self._killed

    def kill(self) -> None:
        """As a killed process: nothing more, not even a last heartbeat."""
        self._killed = True
        self.sender.stop(final_status=False)

    def abort(self) -> None:
        if not self._killed:
            self._killed = True
            self.sender.stop(final_status=False)

    def finish(self) -> dict:
        if not self._killed:
            self._killed = True
            self.sender.stop()
        st = self.sender.stats
        return {
            "rc": 0,
            "plans": self.plans,
            "counters": {"plans_sent": st.plans_sent, "controls_sent": st.controls_sent},
        }


class Expert(Baseline):
    def plan(self, scene: Scene, step: int) -> np.ndarray:
        return self.log.expert_future(step, (scene.ego.x, scene.ego.y, scene.ego.yaw))


class ConstantVelocity(Baseline):
    def plan(self, scene: Scene, step: int) -> np.ndarray:
        if self._last is None:
            speed = float(self.log.ego[step, 3])  # the first scene: the logged speed, as a tracker would give
        else:
            k, x, y = self._last
            speed = math.hypot(scene.ego.x - x, scene.ego.y - y) / max((step - k) / SIM_HZ, 1e-3)
        t = np.arange(1, FUTURE_POINTS + 1) * FUTURE_DT
        return np.stack([speed * t, np.zeros_like(t)], axis=1)


class StandStill(Baseline):
    def plan(self, scene: Scene, step: int) -> np.ndarray:
        return np.zeros((FUTURE_POINTS, 2))


def make(name: str, log: ExpertLog, group: str, fd: bool) -> Baseline:
    kinds = {"expert": Expert, "constant_velocity": ConstantVelocity, "stand_still": StandStill}
    return kinds[name](log, group, fd)
