"""Pictures of closed-loop runs: the map from above, the expert's path, the ego's closed-loop trail
(red where the minimal-risk manoeuvre drove), the other agents at the moment that matters (the
first collision, else the end), and the ego's box there."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from tiwm.io.scene.schema import points_from_bytes
from tiwm.world.synthetic import EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, EGO_WIDTH_M

from .geometry import box_corners
from .metrics import MULTIPLIERS
from .results import finished_runs
from .scenario import ExpertLog, Scenario

PX_PER_M = 6.0
MARGIN_M = 25.0
COLORS = {  # BGR
    "LANE": (200, 200, 200),
    "INTERSECTION": (190, 170, 170),
    "STOP_LINE": (0, 200, 255),
    "CROSSWALK": (240, 200, 120),
}


def draw_run(run_dir: Path, out_png: Path) -> None:
    result = json.loads((run_dir / "result.json").read_text())
    scenario = Scenario.from_dict(result["scenario"])
    history = np.load(run_dir / "history.npz")
    rows, expert = history["rows"], history["expert"]
    log = ExpertLog.cached(scenario, run_dir.parent / "logs")
    engaged = rows[:, 8] > 0.5
    xy = rows[:, 1:3]
    lo = np.minimum(xy.min(axis=0), expert[:, :2].min(axis=0)) - MARGIN_M
    hi = np.maximum(xy.max(axis=0), expert[:, :2].max(axis=0)) + MARGIN_M
    size = np.ceil((hi - lo) * PX_PER_M).astype(int)

    def px(points) -> np.ndarray:
        p = (np.asarray(points, float) - lo) * PX_PER_M
        return np.stack([p[..., 0], size[1] - p[..., 1]], axis=-1).round().astype(np.int32)

    img = np.full((size[1], size[0], 3), 255, np.uint8)
    for layer in ("LANE", "INTERSECTION", "CROSSWALK", "STOP_LINE"):
        for f in log.world.features:
            if f.layer == layer:
                cv2.fillPoly(img, [px(points_from_bytes(f.points))], COLORS[layer], cv2.LINE_AA)
    cv2.polylines(img, [px(log.world.paths[log.route_index].points)], False, (150, 150, 150), 1, cv2.LINE_AA)
    cv2.polylines(img, [px(expert[engaged, :2])], False, (0, 160, 0), 2, cv2.LINE_AA)
    mrm = rows[:, 7] > 0.5
    for i in range(1, len(rows)):
        if engaged[i]:
            color = (0, 0, 230) if mrm[i] else (220, 80, 0)
            cv2.line(img, tuple(px(xy[i - 1])), tuple(px(xy[i])), color, 2, cv2.LINE_AA)
    t_mark = result["collisions"][0]["time_s"] if result["collisions"] else float(rows[-1, 0] - scenario.lead_in_s)
    step = int(round((t_mark + scenario.lead_in_s) * 20))
    step = min(max(step - step % 2, 0), len(rows) - 1)
    for a in log.agents[step] if not scenario.reactive else []:
        corners = box_corners(a.x, a.y, a.yaw, a.length, a.width)
        cv2.fillPoly(img, [px(corners)], (60, 60, 230) if a.type == "pedestrian" else (90, 90, 90), cv2.LINE_AA)
    c = EGO_REAR_AXLE_TO_CENTER_M  # the box centre ahead of the rear axle, the pose a row holds
    yaw = rows[step, 3]
    ego = box_corners(rows[step, 1] + c * np.cos(yaw), rows[step, 2] + c * np.sin(yaw), yaw, EGO_LENGTH_M, EGO_WIDTH_M)
    cv2.polylines(img, [px(ego)], True, (220, 80, 0), 2, cv2.LINE_AA)
    label = f"{result['name']}  CLS {result['score'] * 100:.0f}  t={t_mark:.1f} s"
    cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(out_png), img)


SHORT = {  # the metrics' columns
    "no_ego_at_fault_collisions": "no at-fault collision",
    "drivable_area_compliance": "drivable area",
    "ego_is_making_progress": "making progress",
    "driving_direction_compliance": "direction",
    "ego_progress_along_expert_route": "progress",
    "time_to_collision_within_bound": "TTC",
    "speed_limit_compliance": "speed limit",
    "ego_is_comfortable": "comfortable",
}


def markdown(summary: dict) -> str:
    """The summary's tables: each configuration's score (CLS x 100, nuPlan's scale) with its 95 %
    bootstrap interval, each metric's mean, collisions, minimal-risk manoeuvres and the runtime's states."""
    configs = {k: v for k, v in sorted(summary["configurations"].items()) if "score" in v}
    lines = [
        f"| configuration | scenarios | CLS | 95 % CI | {' | '.join(SHORT.values())} | at-fault collisions | MRMs |",
        "|---|" + "---|" * (len(SHORT) + 5),
    ]
    for name, g in configs.items():
        lo, hi = g["score_ci95"]
        metrics = " | ".join(f"{g['metrics'][m]:.2f}" for m in SHORT)
        errors = f" ({g['errors']} failed to run)" if g["errors"] else ""
        lines.append(
            f"| {name} | {g['scenarios']}{errors} | **{g['score'] * 100:.1f}** | {lo * 100:.1f}-{hi * 100:.1f} | "
            f"{metrics} | {g['at_fault_collisions']} | {g['mrm_events']} in {g['scenarios_with_mrm']} |"
        )
    log = summary.get("expert_log")
    if log:
        metrics = " | ".join(f"{log['metrics'][m]:.2f}" for m in SHORT)
        lines.append(
            f"| expert log (open loop, no vehicle model) | {log['scenarios']} | {log['score'] * 100:.1f} | "
            f"| {metrics} | | |"
        )
    situations = sorted({s for g in configs.values() for s in g["by_situation"]})
    lines += [
        "",
        "| configuration | " + " | ".join(situations) + " | runtime states (s) |",
        "|---|" + "---|" * (len(situations) + 1),
    ]
    for name, g in configs.items():
        cells = [
            f"{g['by_situation'][s]['score'] * 100:.1f} ({g['by_situation'][s]['n']})" if s in g["by_situation"] else ""
            for s in situations
        ]
        states = ", ".join(f"{k} {v:g}" for k, v in g["runtime_states_s"].items())
        lines.append(f"| {name} | {' | '.join(cells)} | {states} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """python -m tiwm.sim.report SUMMARY.json|OUT [RUN_DIR OUT.png ...]: the tables, and pictures of runs."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if not args:
        print("usage: python -m tiwm.sim.report SUMMARY.json|OUT [RUN_DIR OUT.png ...]", file=sys.stderr)
        return 2
    summary = Path(args[0]) / "summary.json" if Path(args[0]).is_dir() else Path(args[0])
    try:
        print(markdown(json.loads(summary.read_text())))
    except (OSError, ValueError, KeyError) as exc:
        print(f"tiwm.sim.report: {summary}: not a tiwm-sim summary ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 2
    for run_dir, png in zip(args[1::2], args[2::2]):
        draw_run(Path(run_dir), Path(png))
    return 0


MULTIPLIER_CAUSE = {  # each of metrics.MULTIPLIERS
    "no_ego_at_fault_collisions": "model: an at-fault collision",
    "drivable_area_compliance": "model: leaves the drivable area",
    "ego_is_making_progress": "model: does not pull away (under 20 % of the expert's progress)",
    "driving_direction_compliance": "model: drives against the lane",
}
LATE_SHARE = 0.1  # a run with more than a tenth of its plans over the budget


def classify(result: dict, expert: dict | None) -> str | None:
    """Why a runtime run failed a multiplier metric (None when it failed none), the first that holds:
    the expert failed one of them too in the same scenario (the world or the vehicle model), minimal-risk stops
    after plans the plan check flagged INVALID (the gate's side), plans over the budget (latency),
    else the model's own plans."""
    failed = [m for m in MULTIPLIERS if result["metrics"][m] < 1.0]
    if not failed:
        return None
    if expert is not None and any(expert["metrics"][m] < 1.0 for m in failed):
        return "shared with the expert: the world or the vehicle model"
    counters = result["planner"].get("counters") or {}
    if result["mrm"] and counters.get("plans_invalid", 0):
        return "plan check: INVALID plans ignored by the car, minimal-risk stops"
    if counters.get("planned") and counters.get("late", 0) > LATE_SHARE * counters["planned"]:
        return "latency: over a tenth of the plans late"
    return MULTIPLIER_CAUSE[failed[0]]


def failures(run_dir: Path, configuration: str = "runtime classic") -> dict:
    """The runtime's failed runs in run_dir by cause, with what each cause is measured by: plans flagged
    INVALID, minimal-risk stops, late plans and clamped control targets, in failed and passed runs."""
    results = finished_runs(run_dir)
    planner, cset = configuration.split()
    out: dict = {"causes": {}, "runs": {}}
    groups: dict[str, list[dict]] = {"failed": [], "passed": []}
    for name, r in sorted(results.items()):
        s = r["scenario"]
        sensitivity = s["fault"] or s["extra_latency_s"] or s["slow_actuator"]
        if s["planner"] != planner or s["fd"] != (cset == "FD") or sensitivity:
            continue
        expert = results.get(name.replace(f"-{planner}-", "-expert-"))
        cause = classify(r, expert)
        groups["passed" if cause is None else "failed"].append(r)
        if cause is not None:
            out["causes"][cause] = out["causes"].get(cause, 0) + 1
            out["runs"][name] = {"cause": cause, "score": r["score"]}
    for key, runs in groups.items():
        c = [r["planner"].get("counters") or {} for r in runs]
        planned = sum(x.get("planned", 0) for x in c) or 1
        controls = sum(x.get("controls_sent", 0) for x in c) or 1
        out[key] = {
            "runs": len(runs),
            "invalid_share": sum(x.get("plans_invalid", 0) for x in c) / planned,
            "late_share": sum(x.get("late", 0) for x in c) / planned,
            "clamped_share": sum(x.get("controls_clamped", 0) for x in c) / controls,
            "mrm_per_run": sum(len(r["mrm"]) for r in runs) / max(1, len(runs)),
        }
    return out


if __name__ == "__main__":
    raise SystemExit(main())
