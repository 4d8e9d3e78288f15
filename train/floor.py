"""The all-way-stop floor: how much pull-away error no model with a 1.5 s history can remove.

The simulator lets a waiting car go after its dwell when no conflicting car is in the box and no
conflicting waiting car arrived first. When the ego and a conflicting car were both already
waiting at the start of the history (t - 1.5 s), the 4 frames show two stopped cars and nothing
of who stopped first. For each such window this rolls the simulator out twice from an exact copy
of its state: once with the ego first and once with the ego after those cars. One of the two is
the ground truth (checked). With p the share of such windows in which the ego came first, the
best any predictor can do per step is min(p, 1 - p) times the distance between the two futures
(the geometric median of two weighted points). That mean over all windows is the floor.

    python -m tiwm.train.floor [--scenes 200] [--out build/floor.json]

The rule planners: "privileged" replays the simulator with the true arrival order (its ADE is 0,
which also checks that the copies replay exactly), "blind" takes the better of the two fixed
guesses (always yield, always go) where the order is hidden. "observable" goes further: the
simulator's rules run from only what the history shows (desired speeds at their prior mean,
hidden orders as yield, no knowledge of cars yet to enter): one rule-based plan from the same
information the model has, an upper bound on the floor of every hidden quantity together.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np

from tiwm.io.host.progress import Progress
from tiwm.world import synthetic as sim_world
from tiwm.world.synthetic import FUTURE_DT, FUTURE_POINTS, SIM_HZ, Simulator, world_to_ego

from .evaluate import EVAL_FRAMES, EVAL_SEEDS_FROM, situations

HISTORY_FRAMES = 4
STRIDE_S = 0.5  # the spec's history stride: eval frames are 0.5 s apart
PRIOR_EGO_V0 = 10.5  # the means of the simulator's desired-speed draws (ego 9..12, others 8..13 m/s)
PRIOR_V0 = 10.5
EPSILON_S = 1e-3  # moves an arrival just before or after the ego's, keeping it before the history


def _rollout(sim: Simulator) -> np.ndarray:
    """The ego's 8 s future from this state, [80, 2] in the ego frame now (the sim is consumed)."""
    pose = sim.ego_pose()
    step = int(round(FUTURE_DT * SIM_HZ))
    pts = []
    for _ in range(FUTURE_POINTS):
        for _ in range(step):
            sim.step()
        pts.append(sim.ego_pose()[:2])
    return world_to_ego(np.array(pts), pose)


def _copy(sim: Simulator) -> Simulator:
    return copy.deepcopy(sim, memo={id(sim.map): sim.map})  # the map is read-only: share it


def _hidden(sim: Simulator, waiting_then: set[int]) -> list:
    """Conflicting cars waiting now that were, like the ego, already waiting at the history's start."""
    ego = sim.ego
    if ego.state != "wait" or ego.id not in waiting_then:
        return []
    conflicts = sim.map.conflicts
    assert conflicts is not None
    return [
        v
        for v in sim.vehicles
        if v is not ego and v.state == "wait" and v.id in waiting_then and conflicts[ego.path.index, v.path.index]
    ]


def _with_order(sim: Simulator, hidden: list, ego_first: bool) -> Simulator:
    """A copy in which the ego arrived just before (or just after) each of the hidden cars."""
    c = _copy(sim)
    ids = {v.id for v in hidden}
    for v in c.vehicles:
        if v.id in ids:
            v.arrival = c.ego.arrival + (EPSILON_S if ego_first else -EPSILON_S)
    return c


def _observable(sim: Simulator, hidden: list, seed: int) -> Simulator:
    """A copy holding only what the history shows: each driver's desired speed (never seen
    directly) at its prior's mean, hidden arrival orders as yield, future traffic unknown."""
    c = _copy(sim)
    ids = {v.id for v in hidden}
    for v in c.vehicles:
        v.v0 = PRIOR_EGO_V0 if v is c.ego else PRIOR_V0
        if v.id in ids:
            v.arrival = c.ego.arrival - EPSILON_S
    c.rng = np.random.default_rng(seed)  # the cars that will enter later are not in the scene
    return c


def measure(scenes: int, seeds_from: int = EVAL_SEEDS_FROM, progress=None) -> dict:
    stride = int(round(STRIDE_S * SIM_HZ))
    warmup = int(5.0 * SIM_HZ)  # as tiwm.world.synthetic.generate
    gt_all, ambiguous, pairs, truth_first, replay_err, observable = [], [], [], [], [], []
    for seed in range(seeds_from, seeds_from + scenes):
        _, samples = sim_world.generate(seed=seed, count=EVAL_FRAMES, rate_hz=1 / STRIDE_S)
        sim = Simulator(seed)
        for _ in range(warmup):
            sim.step()
        waiting: list[set[int]] = []
        for j in range(EVAL_FRAMES):
            waiting.append({v.id for v in sim.vehicles if v.state == "wait"})
            if j >= HISTORY_FRAMES - 1 and samples[j].future_valid:
                gt = samples[j].future.astype(np.float64)
                gt_all.append(gt)
                hidden = _hidden(sim, waiting[j - HISTORY_FRAMES + 1])
                observable.append(_rollout(_observable(sim, hidden, seed + 7_000_000)))
                if hidden:
                    first, after = _rollout(_with_order(sim, hidden, True)), _rollout(_with_order(sim, hidden, False))
                    came_first = all(sim.ego.arrival < v.arrival for v in hidden)
                    came_after = all(sim.ego.arrival > v.arrival for v in hidden)
                    if came_first or came_after:  # mixed orders (ego between two cars) are left out
                        replay_err.append(float(np.abs((first if came_first else after) - gt).max()))
                        ambiguous.append(len(gt_all) - 1)
                        pairs.append((first, after))
                        truth_first.append(came_first)
                elif len(replay_err) < 200:  # a sample of plain windows checks the replay too
                    replay_err.append(float(np.abs(_rollout(_copy(sim)) - gt).max()))
            for _ in range(stride):
                sim.step()
        if progress is not None:
            progress(1)
    gt_arr = np.stack(gt_all)
    p = float(np.mean(truth_first)) if truth_first else 0.0
    floor = np.zeros(len(gt_arr))
    blind_yield = np.zeros(len(gt_arr))
    blind_go = np.zeros(len(gt_arr))
    for w, (first, after), came_first in zip(ambiguous, pairs, truth_first):
        gap = np.linalg.norm(first - after, axis=-1)  # [80]
        floor[w] = min(p, 1 - p) * gap.mean()
        blind_yield[w] = 0.0 if not came_first else gap.mean()
        blind_go[w] = 0.0 if came_first else gap.mean()
    sit = situations(gt_arr, FUTURE_DT)
    obs_err = np.linalg.norm(np.stack(observable) - gt_arr, axis=-1)  # [W, 80]
    driving_windows = sit["driving"]
    best_blind = min(blind_yield.mean(), blind_go.mean())
    return {
        "scenes": scenes,
        "windows": int(len(gt_arr)),
        "hidden_order_windows": len(ambiguous),
        "ego_first_share": p,
        "replay_max_error_m": max(replay_err) if replay_err else None,
        "replay_checked_windows": len(replay_err),
        "floor_ade_m": float(floor.mean()),
        "floor_ade_in_hidden_windows_m": float(floor[ambiguous].mean()) if ambiguous else 0.0,
        "mean_gap_between_futures_m": float(
            np.mean([np.linalg.norm(a - b, axis=-1).mean() for a, b in pairs]) if pairs else 0.0
        ),
        "privileged_rule_ade_m": 0.0,  # the replay with the true order: replay_max_error_m bounds it
        "blind_rule_ade_m": {
            "always_yield": float(blind_yield.mean()),
            "always_go": float(blind_go.mean()),
            "best": float(best_blind),
        },
        "observable_rule_ade_m": float(obs_err.mean()),
        "observable_rule_fde_m": float(obs_err[:, -1].mean()),
        "by_situation_observable_rule_ade_m": {
            name: float(obs_err[m].mean()) if m.any() else 0.0 for name, m in sit.items()
        },
        "by_situation_floor_ade_m": {name: float(floor[m].mean()) if m.any() else 0.0 for name, m in sit.items()},
        "driving_windows": int(driving_windows.sum()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tiwm.train.floor", description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=200, help="held-out scenes, as tiwm-eval (default 200)")
    p.add_argument("--out", type=Path, default=Path("build/floor.json"))
    args = p.parse_args(argv)
    with Progress(total=args.scenes, desc="rolling out") as bar:
        result = measure(args.scenes, progress=bar.update)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
