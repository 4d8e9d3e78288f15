"""Closed-loop scenarios: which world, which planner, which fault; and the expert's log of each.

A scenario is a seed of the synthetic world (from a range no training, validation or evaluation
set uses), the ego's start (anywhere on its approach, or close before its stop line so that the
stop, the wait and the pull-away fall inside the run), and what runs it. The expert's log is the
open-loop world run from the same seed with the world's own rule driver at the wheel: the other
agents replay it in non-reactive mode, the expert planner follows it, and progress is measured
against it. Every run has a lead-in (the vehicle follows the log while the runtime warms up on
the scenes, as nuPlan hands a planner the scenario's history) and then the scored closed loop.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiwm.safety.limits import load_limits
from tiwm.world.synthetic import FUTURE_DT, FUTURE_POINTS, SIM_DT, SIM_HZ, STOP_DWELL_S, Simulator, WorldMap

# apart from training (0.., stop lines 5e6.., recovery 8e6..), validation (1e6), evaluation (2e6), int8 (3e6, 4e6)
SEEDS_FROM = 6_000_000
DURATION_S = 20.0
LEAD_IN_S = 3.0  # the runtime's 1.5 s history, its first plan and the map fetch, with margin
WARMUP_S = 5.0  # as tiwm.world.synthetic.generate
NEAR_STOP_M = (60.0, 110.0)  # a "stop" start: this far before the stop line, at the end of the warm-up 8 s earlier
PLANNERS = ("runtime", "expert", "constant_velocity", "stand_still")
FAULTS = ("runtime_killed", "scene_stall", "can_refusal")
FAULT_AT_SHARE = 0.4  # a fault strikes this far into the scored run (8 s of 20)
SCENE_STALL_S, CAN_REFUSAL_S = 1.0, 2.0
EXPERT_LOOKAHEAD_M, EXPERT_LOOKAHEAD_S = 4.0, 1.0  # the expert's pure pursuit: max(4 m, 1 s of travel) ahead
EXPERT_CURVATURE_MAX = load_limits().steering.curvature_max  # no tighter than the car can steer


@dataclass(frozen=True)
class Scenario:
    seed: int
    start: str = "approach"  # "approach" or "stop"
    reactive: bool = False
    planner: str = "runtime"
    fd: bool = False
    fault: str | None = None
    extra_latency_s: float = 0.0  # scenes reach Zenoh this long after their capture
    slow_actuator: bool = False
    duration_s: float = DURATION_S
    lead_in_s: float = LEAD_IN_S
    agents: int = 22  # tiwm-scenes' default: three vehicles to a pedestrian
    map_polygons: int = 300

    def __post_init__(self):
        if self.planner not in PLANNERS:
            raise ValueError(f"planner {self.planner!r} is not one of {', '.join(PLANNERS)}")
        if self.fault is not None and self.fault not in FAULTS:
            raise ValueError(f"fault {self.fault!r} is not one of {', '.join(FAULTS)}")
        if self.start not in ("approach", "stop"):
            raise ValueError(f"start {self.start!r} is not approach or stop")

    @property
    def name(self) -> str:
        parts = [
            f"{self.seed}",
            self.start,
            "R" if self.reactive else "NR",
            self.planner,
            "fd" if self.fd else "classic",
        ]
        if self.fault:
            parts.append(self.fault)
        if self.extra_latency_s:
            parts.append(f"+{self.extra_latency_s * 1e3:.0f}ms")
        if self.slow_actuator:
            parts.append("slow-actuator")
        return "-".join(parts)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        return cls(**d)

    def world(self) -> Simulator:
        """The world at the start of the lead-in (after the usual warm-up), deterministic by seed."""
        vehicles = max(0, self.agents - self.agents // 4)
        near = NEAR_STOP_M if self.start == "stop" else None
        sim = Simulator(self.seed, vehicles, self.agents - vehicles, self.map_polygons, ego_before_stop_m=near)
        for _ in range(int(WARMUP_S * SIM_HZ)):
            sim.step()
        return sim

    @property
    def steps(self) -> int:
        """World steps of the whole run, lead-in and scored part."""
        return int(round((self.lead_in_s + self.duration_s) * SIM_HZ))

    @property
    def engage_step(self) -> int:
        return int(round(self.lead_in_s * SIM_HZ))

    @property
    def fault_at_s(self) -> float:
        return FAULT_AT_SHARE * self.duration_s


@dataclass
class ExpertLog:
    """The open-loop world, one row per world step from the start of the lead-in: the ego (its rear
    axle, and its box centre's arc length along its route), its route state, and every other agent
    as the scenes carry them."""

    world: WorldMap
    ego: np.ndarray  # [T, 5] x, y, yaw (the rear axle), speed, arc length of the box centre along its route
    ego_state: list[str]  # approach, wait, cross, free
    agents: list[list]  # [T] lists of tiwm.io.scene.schema.Agent
    route_index: int  # the ego's lane path in world.paths
    valid: bool  # the ego kept one route for the run and the 8 s after it

    @classmethod
    def record(cls, scenario: Scenario) -> ExpertLog:
        sim = scenario.world()
        extra = int(round(FUTURE_POINTS * FUTURE_DT * SIM_HZ)) + 1  # the expert planner looks 8 s ahead
        ego, states, agents = [], [], []
        route = sim.ego.path.index
        for _ in range(scenario.steps + extra):
            x, y, yaw = sim.ego_pose()
            ego.append((x, y, yaw, sim.ego.v, sim.ego.s))
            states.append(sim.ego.state)
            agents.append(sim.agents())
            sim.step()
        return cls(sim.map, np.array(ego), states, agents, route, sim.ego_epoch == 0)

    @classmethod
    def cached(cls, scenario: Scenario, logs: Path | None) -> ExpertLog:
        """record(), kept in the directory `logs` (one run's own) for every other run of the same world:
        recording takes seconds, and a run scores the same world up to eight times."""
        if logs is None:
            return cls.record(scenario)
        s = scenario
        path = logs / f"{s.seed}-{s.start}-{s.lead_in_s:g}-{s.duration_s:g}-{s.agents}-{s.map_polygons}.pickle"
        if path.is_file():
            with path.open("rb") as f:
                return pickle.load(f)
        log = cls.record(scenario)
        logs.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        with tmp.open("wb") as f:
            pickle.dump(log, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)  # atomic: parallel runs of the same world never read half a file
        return log

    def situation(self, scenario: Scenario) -> str:
        """What the expert does at the all-way stop in the scored part: approach (never reaches its stop
        line), stop (stops, then pulls away after the dwell), yield (waits longer, giving way), wait
        (still waiting at the end), or cross / beyond (already in or past the intersection)."""
        lo, hi = scenario.engage_step, scenario.steps
        seen = self.ego_state[lo:hi]
        if seen[0] in ("cross", "free"):
            return "beyond"
        if "wait" not in seen:
            return "cross" if "cross" in seen else "approach"
        waited = seen.count("wait") * SIM_DT
        if "cross" not in seen and "free" not in seen:
            return "wait"
        return "yield" if waited > STOP_DWELL_S + 0.6 else "stop"

    def expert_future(self, step: float, pose: tuple[float, float, float]) -> np.ndarray:
        """The rule driver's next 8 s from where the ego is, in the frame of `pose` (rear axle): the
        log's own advance along the route from `step` on (its stops, waits and starts), steered back
        onto the lane centre by pure pursuit from the ego's rear axle and heading, so that the plan
        starts where and as the ego points."""
        path = self.world.paths[self.route_index]
        idx = np.arange(len(self.ego))
        tau = np.arange(0, FUTURE_POINTS + 1) * FUTURE_DT
        advance = np.interp(step + tau * SIM_HZ, idx, self.ego[:, 4])
        x0, y0, yaw0 = pose
        x, y, heading = x0, y0, yaw0
        s, _ = path.project(x, y, float(np.interp(step, idx, self.ego[:, 4])))
        out = np.empty((FUTURE_POINTS, 2))
        for k in range(FUTURE_POINTS):
            d = max(0.0, float(advance[k + 1] - advance[k]))
            lookahead = max(EXPERT_LOOKAHEAD_M, EXPERT_LOOKAHEAD_S * d / FUTURE_DT)
            tx, ty, _ = path.at(s + lookahead)
            alpha = math.atan2(ty - y, tx - x) - heading
            kappa = min(max(2.0 * math.sin(alpha) / lookahead, -EXPERT_CURVATURE_MAX), EXPERT_CURVATURE_MAX)
            mid = heading + 0.5 * kappa * d
            x, y, heading = x + d * math.cos(mid), y + d * math.sin(mid), heading + kappa * d
            s, _ = path.project(x, y, s)
            out[k] = (x, y)
        c, sn = math.cos(yaw0), math.sin(yaw0)
        dx, dy = out[:, 0] - x0, out[:, 1] - y0
        return np.stack([c * dx + sn * dy, -sn * dx + c * dy], axis=1)


def held_out(
    count: int,
    start_from: int = SEEDS_FROM,
    stop_share: float = 0.5,
    logs: Path | None = None,
    map_fn: Callable = map,
    **kw,
) -> list[Scenario]:
    """`count` scenarios from consecutive seeds whose expert keeps one route for the whole run: the
    first stop_share of them start close before the stop line, the rest anywhere on the approach.
    Each expert log is kept in `logs` if given (ExpertLog.cached). `map_fn(fn, scenarios)` records
    the candidates' logs: the builtin map one by one, a cluster's map (tiwm.sim.cluster) in batches;
    the scenarios chosen are the same."""
    n_stop = int(round(count * stop_share))
    out: list[Scenario] = []
    seed = start_from
    for start, wanted in (("stop", n_stop), ("approach", count - n_stop)):
        chosen = 0
        while chosen < wanted:
            need = wanted - chosen
            batch = [Scenario(seed + i, start=start, **kw) for i in range(need + need // 4 + 2)]
            for scenario, valid in zip(batch, map_fn(functools.partial(has_valid_log, logs=logs), batch)):
                seed = scenario.seed + 1
                if valid:
                    out.append(scenario)
                    chosen += 1
                    if chosen == wanted:
                        break
    return out


def has_valid_log(scenario: Scenario, logs: Path | None) -> bool:
    """Whether the expert keeps one route for the scenario's run (its log recorded into `logs`)."""
    return ExpertLog.cached(scenario, logs).valid
