"""The closed loop's baselines, through the same CAN path as the runtime: each plans from the scene
the simulator publishes, and its plans go out through the project's CanSender (the command gate,
the control target after each plan, the heartbeat) on its own python-can bus, to the same receiver
and vehicle model. Only the planning happens in the simulator's process.

- expert: the world's own rule driver, privileged: the expert log's next 8 s (nuPlan's log-future
  planner), seen from where the ego is now;
- constant_velocity: the ego's speed from its last two scenes, held straight ahead;
- stand_still: every point at the ego (a stop, then standing).
"""

from __future__ import annotations

import math
import time

import numpy as np

from tiwm.io.can.bus import CanSender, command_gate, open_bus
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.plan import EngineKind, Plan, State, Status
from tiwm.io.scene.schema import Scene
from tiwm.safety.limits import load_limits
from tiwm.world.synthetic import FUTURE_DT, FUTURE_POINTS, SIM_HZ

from .scenario import ExpertLog


class Baseline:
    """A planner fed scenes in-process, sending like the runtime does."""

    reports_status = False  # it plans every scene it is given

    def __init__(self, log: ExpertLog, group: str, fd: bool):
        self.log = log
        self.proto = Protocol(fd)
        limits = load_limits()
        self.heartbeat = Heartbeat(state=State.WARMING, engine=EngineKind.CPU, limits_hash=limits.short_hash)
        kw = {"interface": "udp_multicast", "channel": group, "fd": fd}
        self.sender = CanSender(
            self.proto,
            lambda: open_bus(kw),
            self.heartbeat,
            command_gate(self.proto, limits),
            actuator_delay_s=limits.actuator.delay_s,
        )
        self.sender.start()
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
        self.sender.submit(plan, self.proto.pack_plan(plan), time.monotonic(), age_s)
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
