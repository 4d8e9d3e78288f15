"""The synthetic map as the closed-loop metrics query it: the drivable area, and the lane graph of
lanes and lane connectors with their polygons, baselines and successors (nuPlan's map API, for the
handful of questions its metrics ask). Built with shapely, as nuPlan's own maps are.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from tiwm.io.scene.schema import points_from_bytes
from tiwm.world.synthetic import WorldMap


@dataclass
class RouteObject:
    """A lane or a lane connector: where it is, its baseline in the direction of travel, what follows."""

    id: str
    kind: str  # "lane" or "connector"
    polygon: Polygon
    baseline: LineString
    speed_limit: float  # m/s: its arm's (a connector: the lower of the two arms')
    outgoing: set[str] = field(default_factory=set)


class MapGeometry:
    def __init__(self, world: WorldMap):
        w = world.lane_width
        area = [Polygon(points_from_bytes(f.points)) for f in world.features if f.layer in ("LANE", "INTERSECTION")]
        self.drivable = shapely.union_all([p.buffer(0) for p in area])
        self.intersection = shapely.union_all(
            [Polygon(points_from_bytes(f.points)) for f in world.features if f.layer == "INTERSECTION"]
        )
        objects: dict[str, RouteObject] = {}
        for path in world.paths:
            s_in, s_out = path.box_s
            lane_in, lane_out = (
                f"lane:in:{path.lane_in[0]}:{path.lane_in[1]}",
                f"lane:out:{path.lane_out[0]}:{path.lane_out[1]}",
            )
            conn = f"connector:{path.index}"
            limit_in, limit_out = (world.speed_limits[path.lane_in[0]], world.speed_limits[path.lane_out[0]])
            parts = {
                lane_in: ("lane", path.points[path.s <= s_in + 1e-6], limit_in),
                conn: (
                    "connector",
                    path.points[(path.s >= s_in - 1e-6) & (path.s <= s_out + 1e-6)],
                    min(limit_in, limit_out),
                ),
                lane_out: ("lane", path.points[path.s >= s_out - 1e-6], limit_out),
            }
            for oid, (kind, pts, limit) in parts.items():
                if oid not in objects and len(pts) >= 2:
                    line = LineString(pts)
                    objects[oid] = RouteObject(oid, kind, line.buffer(w / 2, cap_style="flat"), line, limit)
            objects[lane_in].outgoing.add(conn)
            objects[conn].outgoing.add(lane_out)
        self.objects = objects
        self._ids = list(objects)
        self._tree = shapely.STRtree([objects[i].polygon for i in self._ids])

    def objects_at(self, x: float, y: float) -> list[RouteObject]:
        """The lanes and lane connectors that contain the point (several inside the intersection)."""
        hits = self._tree.query(Point(x, y), predicate="within")
        return [self.objects[self._ids[i]] for i in sorted(hits)]

    def in_drivable(self, x: float, y: float) -> bool:
        return bool(self.drivable.covers(Point(x, y)))

    def distance_to_drivable(self, x: float, y: float) -> float:
        return float(self.drivable.distance(Point(x, y)))

    def in_intersection(self, x: float, y: float) -> bool:
        return bool(self.intersection.covers(Point(x, y)))

    def connected(self, a: str, b: str) -> bool:
        return b in self.objects[a].outgoing or a in self.objects[b].outgoing


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """[..., 4, 2] corners front-left, rear-left, rear-right, front-right (nuPlan's order) of boxes."""
    x, y, yaw = np.asarray(x, float), np.asarray(y, float), np.asarray(yaw, float)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([0.5, -0.5, -0.5, 0.5]) * np.asarray(length, float)[..., None]
    ly = np.array([0.5, 0.5, -0.5, -0.5]) * np.asarray(width, float)[..., None]
    return np.stack([x[..., None] + c * lx - s * ly, y[..., None] + s * lx + c * ly], axis=-1)


def boxes(x, y, yaw, length, width) -> np.ndarray:
    """Shapely polygons of boxes, vectorized."""
    return shapely.polygons(box_corners(x, y, yaw, length, width))
