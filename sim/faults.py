"""The faults a closed-loop scenario injects from the simulator's side, FAULT_AT_SHARE into its scored
run: the runtime killed, the scene stream stalled for SCENE_STALL_S, the CAN bus refusing frames for
CAN_REFUSAL_S (the namespace's multicast route removed, as the benchmark's outage does)."""

from __future__ import annotations

import subprocess

from .scenario import CAN_REFUSAL_S, SCENE_STALL_S, Scenario

MULTICAST_ROUTE = "224.0.0.0/4"


def set_multicast_route(present: bool) -> None:
    subprocess.run(["ip", "route", "add" if present else "del", MULTICAST_ROUTE, "dev", "lo"], check=True)


class Faults:
    def __init__(self, scenario: Scenario, planner):
        self.sc, self.planner = scenario, planner
        self.log: list[str] = []  # what was done, in order

    def at(self, scored_s: float) -> bool:
        """Inject the scenario's fault due at scored_s; whether this step's scene is published."""
        fault, at = self.sc.fault, self.sc.fault_at_s
        if fault == "runtime_killed" and scored_s >= at and "killed" not in self.log:
            self.planner.kill()
            self.log.append("killed")
        elif fault == "can_refusal":
            if at <= scored_s < at + CAN_REFUSAL_S and "route_removed" not in self.log:
                set_multicast_route(False)
                self.log.append("route_removed")
            elif scored_s >= at + CAN_REFUSAL_S and "route_removed" in self.log and "route_back" not in self.log:
                set_multicast_route(True)
                self.log.append("route_back")
        elif fault == "scene_stall":
            return not (at <= scored_s < at + SCENE_STALL_S)
        return True

    def restore(self) -> None:
        """A run that ended inside the refusal gives the route back."""
        if "route_removed" in self.log and "route_back" not in self.log:
            set_multicast_route(True)
