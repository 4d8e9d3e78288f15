"""What the view shows, built from the runtime's own messages: the raster as an image, the scene
and the plan as 3D entities in the ego frame, and plot-friendly timings."""

from __future__ import annotations

import math

import numpy as np

from tiwm.io.scene.schema import MapData, Scene, points_from_bytes

EGO_FRAME = "ego"
MAP_RADIUS_M = 70.0  # map features farther than this from the ego are not drawn
LAYER_COLOR = {
    "LANE": (0.6, 0.6, 0.6, 1.0),
    "INTERSECTION": (0.35, 0.35, 0.7, 1.0),
    "STOP_LINE": (1.0, 0.85, 0.0, 1.0),
    "CROSSWALK": (0.3, 0.6, 1.0, 1.0),
}


def to_ego(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, np.float64) - (x, y)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def scene_entities(scene: Scene, map_data: MapData | None, trail: np.ndarray | None = None):
    """The agents as boxes, the lanes and the route as lines, in the ego frame of the scene; `trail`
    [N, 2] (world) the ego's own recent positions, as the closed loop drove it."""
    from foxglove.messages import Color, CubePrimitive, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, Vector3

    e = scene.ego
    cubes = []
    for a in scene.agents:
        ((px, py),) = to_ego(np.array([[a.x, a.y]]), e.x, e.y, e.yaw)
        yaw = a.yaw - e.yaw
        color = Color(r=1.0, g=0.35, b=0.3, a=0.9) if a.type == "vehicle" else Color(r=1.0, g=0.8, b=0.3, a=0.9)
        cubes.append(
            CubePrimitive(
                pose=Pose(
                    position=Vector3(x=px, y=py, z=0.75),
                    orientation=Quaternion(x=0, y=0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
                ),
                size=Vector3(x=a.length, y=a.width, z=1.5),
                color=color,
            )
        )
    lines = []
    if map_data is not None:
        for f in map_data.features:
            pts = to_ego(points_from_bytes(f.points), e.x, e.y, e.yaw)
            if not len(pts) or np.hypot(pts[:, 0], pts[:, 1]).min() > MAP_RADIUS_M:
                continue
            r, g, b, al = LAYER_COLOR.get(f.layer, (0.7, 0.7, 0.7, 1.0))
            closed = list(pts) + ([pts[0]] if f.kind == "polygon" else [])
            lines.append(
                LinePrimitive(
                    points=[Point3(x=float(p[0]), y=float(p[1]), z=0.0) for p in closed],
                    thickness=0.1,
                    color=Color(r=r, g=g, b=b, a=al),
                )
            )
    route = to_ego(points_from_bytes(scene.route), e.x, e.y, e.yaw)
    if len(route):
        lines.append(
            LinePrimitive(
                points=[Point3(x=float(p[0]), y=float(p[1]), z=0.05) for p in route],
                thickness=0.3,
                color=Color(r=0.3, g=0.9, b=0.5, a=0.8),
            )
        )
    if trail is not None and len(trail) > 1:
        past = to_ego(trail, e.x, e.y, e.yaw)
        lines.append(
            LinePrimitive(
                points=[Point3(x=float(p[0]), y=float(p[1]), z=0.1) for p in past],
                thickness=0.2,
                color=Color(r=1.0, g=0.55, b=0.0, a=0.9),
            )
        )
    ego = CubePrimitive(
        pose=Pose(position=Vector3(x=1.46, y=0.0, z=0.75)),
        size=Vector3(x=5.18, y=2.3, z=1.5),
        color=Color(r=1.0, g=1.0, b=1.0, a=0.9),
    )
    return [SceneEntity(frame_id=EGO_FRAME, id="scene", cubes=[ego, *cubes], lines=lines)]


def usable(status: str) -> bool:
    """A plan sent for use (OK, or LATE: over budget but valid); the rest are drawn red."""
    return status in ("OK", "LATE")


def plan_entities(points: np.ndarray, status: str):
    """The plan as a line and its points, in the ego frame of its scene (red unless usable)."""
    from foxglove.messages import Color, LinePrimitive, Point3, Pose, SceneEntity, SpherePrimitive, Vector3

    ok = usable(status)
    color = Color(r=0.9, g=0.2, b=0.9, a=1.0) if ok else Color(r=1.0, g=0.1, b=0.1, a=1.0)
    xy = [(float(x), float(y)) for x, y in np.vstack([[0.0, 0.0], points])]
    pts = [Point3(x=x, y=y, z=0.3) for x, y in xy]
    spheres = [
        SpherePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=0.3)), size=Vector3(x=0.3, y=0.3, z=0.3), color=color)
        for x, y in xy[10::10]
    ]
    return [
        SceneEntity(
            frame_id=EGO_FRAME,
            id="plan",
            lines=[LinePrimitive(points=pts, thickness=0.25, color=color)],
            spheres=spheres,
        )
    ]


def timings(stages_ms: dict[str, float], latency_ms: float, frame_age_ms: float) -> dict[str, float]:
    """One flat record per plan, so that each field plots as a line."""
    return {"latency_ms": latency_ms, "frame_age_ms": frame_age_ms, **{f"{k}_ms": v for k, v in stages_ms.items()}}


def with_plan(rgb: np.ndarray, points: np.ndarray, raster, ok: bool, scale: int = 1) -> np.ndarray:
    """The raster the model saw with the plan it made drawn over it (magenta; red unless usable),
    enlarged `scale` times (nearest neighbour, so the raster's pixels stay visible)."""
    import cv2

    from tiwm.io.scene.raster import ego_to_pixel

    out = np.ascontiguousarray(rgb.repeat(scale, 0).repeat(scale, 1))
    shift = 4  # cv2's fixed-point sub-pixel bits
    pix = ego_to_pixel(np.vstack([[0.0, 0.0], points]), raster) + 0.5
    pix = np.round((pix * scale - 0.5) * (1 << shift)).astype(np.int32)
    color = (230, 50, 230) if ok else (255, 30, 30)
    cv2.polylines(out, [pix.reshape(-1, 1, 2)], False, color, scale, cv2.LINE_AA, shift)
    for p in pix[10::10]:
        cv2.circle(out, (int(p[0]), int(p[1])), (scale + 1) << shift, color, -1, cv2.LINE_AA, shift)
    return out
