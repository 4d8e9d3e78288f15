"""How often a model's plans fail the plan check and its control targets meet the gate, offline.

The runtime's path replayed on evaluation windows: each scene's plans in order, checked against
the last valid plan, and sampled for control targets on the sender's cycle until the next plan,
through one command gate per scene.
"""

from __future__ import annotations

import numpy as np

from tiwm.safety.control import control_target

from .gate import CommandGate, Resolution
from .limits import VehicleLimits
from .plan_check import DEVIATION_BASE_S, PlanPose, check_plan


def gate_report(
    plans: np.ndarray, poses: np.ndarray, dt: float, limits: VehicleLimits, resolution: Resolution, cycle_s: float
) -> dict:
    """plans [S, W, P, 2], poses [S, W, 4] (capture time s, x, y, yaw) of each window's newest frame; cycle_s the
    control target's cycle (the DBC's)."""
    failed: dict[str, int] = {}
    clamps: dict[str, int] = {}
    invalid = commands = clamped = 0
    for scene_plans, scene_poses in zip(plans, poses):
        gate = CommandGate(limits, resolution, cycle_s)
        last_valid = None
        for w, (points, (t, x, y, yaw)) in enumerate(zip(scene_plans, scene_poses)):
            pose = PlanPose(int(round(t * 1e9)), float(x), float(y), float(yaw))
            if last_valid is not None and t - last_valid[1].capture_time_ns / 1e9 > DEVIATION_BASE_S:
                last_valid = None
            found = check_plan(points, dt, limits.plan_check, pose, last_valid)
            for v in found:
                failed[v.check] = failed.get(v.check, 0) + 1
            invalid += bool(found)
            if not found:
                last_valid = (points, pose)
            until = scene_poses[w + 1][0] - t if w + 1 < len(scene_poses) else cycle_s
            for k in range(max(1, int(round(until / cycle_s)))):
                cmd = gate.command(*control_target(points, dt, k * cycle_s + limits.actuator.delay_s), t + k * cycle_s)
                commands += 1
                clamped += bool(cmd.clamped)
                for kind in cmd.clamped:
                    clamps[kind] = clamps.get(kind, 0) + 1
    plans_n = int(plans.shape[0] * plans.shape[1])
    return {
        "plans": plans_n,
        "plans_invalid": invalid,
        "invalid_share": invalid / max(1, plans_n),
        "failed_checks": dict(sorted(failed.items())),
        "control_targets": commands,
        "control_targets_clamped": clamped,
        "clamped_share": clamped / max(1, commands),
        "clamps": dict(sorted(clamps.items())),
        "limits_hash": limits.short_hash,
        "cycle_s": cycle_s,
        "actuator_delay_s": limits.actuator.delay_s,
    }
