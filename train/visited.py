"""The states a policy visits (DAgger): training sequences from closed-loop runs of the runtime.

A `tiwm-sim` run keeps the ego's pose and speed at every world step (history.npz). Here each frame at
the history stride is drawn as the runtime saw it, the log's agents about the ego where the policy had
driven it (non-reactive runs only), and labelled with what the world's rule driver does from that
state: the run's world at that step, the ego handed back to its driver there
(`Simulator.take_over`), 8 s on. So the labels come from the policy's own mistakes, which expert data
never visits; the runs must come from seeds that only training uses (VISITED_SEEDS_FROM..).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import msgspec
import numpy as np

from tiwm.errors import TiwmError
from tiwm.io.bundle.spec import Spec
from tiwm.io.scene.raster import Rasterizer
from tiwm.io.scene.schema import Pose
from tiwm.sim.scenario import Scenario
from tiwm.world.dataset import RasterSequences
from tiwm.world.synthetic import FUTURE_DT, FUTURE_POINTS, SIM_HZ, Simulator, world_to_ego

VISITED_SEEDS_FROM = 9_000_000  # apart from every other set (the closed loop holds out 6e6.., recovery 8e6..)
RETURN_M = 20.0  # the driver's way back to the lane centre from where the policy left it
HISTORY_FRAMES = 3  # a sequence starts this many frames before the runtime took over, in the lead-in


class VisitedError(TiwmError, ValueError):
    """A run directory that cannot give training data, with the reason."""


def runs_in(out: Path) -> list[Path]:
    """The run directories of a `tiwm-sim --out` (each with result.json and history.npz)."""
    runs = sorted(p.parent for p in Path(out).glob("*/history.npz") if (p.parent / "result.json").is_file())
    if not runs:
        raise VisitedError(f"{out}: no closed-loop runs (*/result.json and history.npz)")
    return runs


def _scenario(run: Path) -> Scenario:
    sc = Scenario.from_dict(json.loads((run / "result.json").read_text())["scenario"])
    if sc.seed < VISITED_SEEDS_FROM:
        raise VisitedError(f"{run.name}: seed {sc.seed} is not a visited-states seed ({VISITED_SEEDS_FROM}..)")
    if sc.reactive or sc.fault or sc.planner != "runtime":
        raise VisitedError(f"{run.name}: only non-reactive runs of the runtime without faults are visited states")
    return sc


def label(sim: Simulator, pose: tuple[float, float, float], speed: float) -> tuple[np.ndarray, bool]:
    """The rule driver's 8 s from `pose` (rear axle) and `speed` in the world as `sim` has it now, in that
    pose's frame, and whether it is a real continuation (the ego kept its route)."""
    keep = {id(sim.map): sim.map, **{id(p): p for p in sim.map.paths}}  # the map is shared, not copied
    probe = copy.deepcopy(sim, keep)
    probe.take_over(*pose, speed, RETURN_M)
    epoch, every = probe.ego_epoch, int(round(FUTURE_DT * SIM_HZ))
    future = []
    for k in range(FUTURE_POINTS * every):
        probe.step()
        if (k + 1) % every == 0:
            future.append(probe.ego_pose()[:2])
    return world_to_ego(np.array(future), pose).astype(np.float32), probe.ego_epoch == epoch


def visited_sequences(spec: Spec, runs: list[Path], length: int, progress=None) -> RasterSequences:
    """Sequences of `length` frames at the spec's history stride from each run, from HISTORY_FRAMES
    before the runtime took over; a run's frames that do not fill a sequence are left out. The frames
    are uint8 (x255), as tiwm-train holds its data."""
    stride = int(round(spec.history.stride_s * SIM_HZ))
    frames, futures, valid, seeds, poses = [], [], [], [], []
    rz = Rasterizer(spec)
    for run in runs:
        sc = _scenario(run)
        rows = np.load(run / "history.npz")["rows"]  # per world step: t, x, y, yaw (rear axle), speed, ...
        first = sc.engage_step - HISTORY_FRAMES * stride
        steps = list(range(max(first, 0), len(rows), stride))
        count = len(steps) // length * length
        sim = sc.world()
        rz.set_map(sim.map.to_message())
        k = 0
        for j, step in enumerate(steps[:count]):
            while k < step:
                sim.step()
                k += 1
            t, x, y, yaw, speed = rows[step, :5]
            scene = sim.observe(seq=j, vehicle_id="ego")
            scene = msgspec.structs.replace(scene, ego=Pose(float(x), float(y), float(yaw)))
            frames.append(np.round(rz.rasterize(scene) * 255).astype(np.uint8))
            fut, ok = label(sim, (float(x), float(y), float(yaw)), float(speed))
            futures.append(fut[: spec.trajectory.points])
            valid.append(ok)
            poses.append((scene.header.capture_time_ns / 1e9, x, y, yaw))
        seeds += [sc.seed] * (count // length)
        if progress is not None:
            progress(1)
    n = len(seeds)
    if not n:
        return RasterSequences(
            np.zeros((0, length, *spec.raster_shape), np.uint8),
            np.zeros((0, length, spec.trajectory.points, 2), np.float32),
            np.zeros((0, length), bool),
            [],
        )
    return RasterSequences(
        np.stack(frames).reshape(n, length, *spec.raster_shape),
        np.stack(futures).reshape(n, length, spec.trajectory.points, 2),
        np.array(valid).reshape(n, length),
        seeds,
        np.array(poses).reshape(n, length, 4),
    )
