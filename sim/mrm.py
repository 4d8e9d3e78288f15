"""The car's side of the commands: which control targets it follows, and when it runs its
minimal-risk manoeuvre (tiwm.sim.vehicle).

A target is followed when its status is OK, DEGRADED or LATE. The manoeuvre starts when no followed
target arrived within FRESH_S (Autoware's vehicle_cmd_gate heartbeat timeout) or the runtime's state
is STALE, FAULT or gone, and ends when a fresh target and a healthy state return; each is counted.
"""

from __future__ import annotations

import math

from tiwm.io.plan import Status

from .vehicle import Target, Vehicle

FRESH_S = 0.5  # Autoware vehicle_cmd_gate: a command older than this is a timeout
FOLLOWED = (Status.OK, Status.DEGRADED, Status.LATE)
UNHEALTHY = ("STALE", "FAULT", "NO_HEARTBEAT")


class Supervisor:
    def __init__(self, lead_in_s: float):
        self.lead_in_s = lead_in_s
        self.last_target: tuple[float, float] | None = None  # (time s, speed) of the last followed target
        self.events: list[dict] = []  # each manoeuvre: start and end (scored s) and why
        self.followed = self.ignored = 0

    @property
    def target_speed(self) -> float:
        return float(self.last_target[1]) if self.last_target else math.nan

    def follow(self, vehicle: Vehicle | None, time_s: float, status, speed: float, accel: float, kappa: float) -> None:
        """A control target as the car takes it: followed when its status allows."""
        if status not in FOLLOWED:
            self.ignored += 1
            return
        self.followed += 1
        self.last_target = (time_s, speed)
        if vehicle is not None:
            vehicle.command(Target(time_s, speed, accel, kappa))

    def check(self, vehicle: Vehicle, now: float, state: str) -> None:
        """Enter the manoeuvre on a stale target or an unhealthy runtime; leave it when both recover."""
        arrived = self.last_target[0] if self.last_target is not None else -math.inf
        fresh = now - arrived <= FRESH_S
        healthy = state not in UNHEALTHY
        if vehicle.mrm_since is None and not (fresh and healthy):
            why = "no fresh target" if not fresh else f"heartbeat {state}"
            vehicle.start_mrm()
            self.events.append({"start_s": now - self.lead_in_s, "why": why, "end_s": None})
        elif vehicle.mrm_since is not None and fresh and healthy and arrived > vehicle.mrm_since:
            vehicle.end_mrm()
            self.events[-1]["end_s"] = now - self.lead_in_s
