"""The closed loop on the wall clock (`tiwm-sim --clock wall`), as on a vehicle: each world step
sleeps until its time, a scene reaches Zenoh its extra latency after its capture, the car follows
the control targets as the bus delivers them, and the runtime's health is its heartbeat's. For
system tests; the load on the machine changes what happens, so runs do not repeat. Late steps are
measured from when each step really began."""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

import numpy as np

from tiwm.world.synthetic import SIM_DT

from .mrm import FRESH_S


class WallClock:
    kind = "wall"
    follows_bus_targets = True

    def __init__(self, t0: float, extra_latency_s: float, put: Callable):
        self.t0, self.extra_latency_s, self.put = t0, extra_latency_s, put
        self.step_starts: list[float] = []  # when each step began (s since t0)
        self._pending: collections.deque = collections.deque()  # (publish at s, payload, scene, step)
        self._heartbeat: tuple[float, str] | None = None

    def begin_step(self, now: float) -> None:
        delay = self.t0 + now - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self.step_starts.append(time.monotonic() - self.t0)
        self._flush()

    def due(self, now: float) -> list:
        return []  # the bus delivers them

    def heartbeat(self, arrival_s: float, state: str) -> None:
        self._heartbeat = (arrival_s, state)

    def on_plan(self, plan) -> None:
        pass

    def on_status(self, status) -> None:
        pass

    def publish(self, step: int, now: float, scene, payload: bytes) -> None:
        self._pending.append((now + self.extra_latency_s, payload, scene, step))
        self._flush()

    def runtime_state(self, now: float) -> str:
        if self._heartbeat is None or now - self._heartbeat[0] > FRESH_S:
            return "NO_HEARTBEAT"
        return self._heartbeat[1]

    def result(self, rows: np.ndarray) -> dict:
        nominal = rows[: len(self.step_starts), 0]
        late = int(np.sum(np.asarray(self.step_starts) - nominal > SIM_DT))
        return {"late_steps": late, "lockstep_misses": None, "sim_gate": None}

    def _flush(self) -> None:
        now = time.monotonic() - self.t0
        while self._pending and self._pending[0][0] <= now + 1e-4:
            _, payload, scene, step = self._pending.popleft()
            self.put(payload, scene, step)
