"""Pictures of closed-loop runs: the map from above, the expert's path, the ego's closed-loop trail
(red where the minimal-risk manoeuvre drove), the other agents at the moment that matters (the
first collision, else the end), and the ego's box there."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from tiwm.io.scene.schema import points_from_bytes

from .geometry import box_corners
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
    log = ExpertLog.record(scenario)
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
    c = 1.461  # the box centre ahead of the rear axle, the pose a row holds
    yaw = rows[step, 3]
    ego = box_corners(rows[step, 1] + c * np.cos(yaw), rows[step, 2] + c * np.sin(yaw), yaw, 5.176, 2.297)
    cv2.polylines(img, [px(ego)], True, (220, 80, 0), 2, cv2.LINE_AA)
    label = f"{result['name']}  CLS {result['score'] * 100:.0f}  t={t_mark:.1f} s"
    cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(out_png), img)
