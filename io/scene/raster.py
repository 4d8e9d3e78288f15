"""Rasterize a scene by a spec: float32 [C, H, W] in [0, 1], nuPlan conventions.

Pixel mapping (ego frame: x forward, y left; res = metres_per_pixel):
    row = (H - 1) - (x + H*res/2) / res        col = (W*res/2 - y) / res
so at 224 px and 0.5 m/px a point 10 m ahead lands at (91, 112), 10 m left at (111, 92),
exactly as nuPlan's RasterFeatureBuilder (which draws, then flips rows). The ego box is
drawn as nuPlan's get_ego_raster does, centred on (ego_row, ego_col).

Drawing is sub-pixel (cv2 `shift`) and anti-aliased: OpenCV only anti-aliases 8-bit
images, so layers are drawn in uint8 and scaled to the channel's value.
The static map is drawn once per map into a world-frame layer stack (2x the raster's
resolution) and warped into each frame's ego frame with one cv2.warpAffine.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tiwm.errors import TiwmError
from tiwm.io.bundle.spec import MAP_LAYERS, RasterSpec, Spec
from tiwm.io.scene.schema import MapData, Scene, points_from_bytes

SHIFT = 4  # sub-pixel bits for cv2 drawing
_SCALE = float(1 << SHIFT)
MAP_SUPERSAMPLE = 2
MAX_MAP_PIXELS = 64 << 20  # per layer; bounds memory for a huge map


class RasterError(TiwmError, ValueError):
    pass


def ego_to_pixel(points: np.ndarray, raster: RasterSpec) -> np.ndarray:
    """Ego-frame metres [K, 2] (x fwd, y left) -> continuous pixel coordinates [K, 2] as (col, row)."""
    res = raster.metres_per_pixel
    col = (raster.width * res / 2 - points[:, 1]) / res
    row = (raster.height - 1) - (points[:, 0] + raster.height * res / 2) / res
    return np.stack([col, row], axis=1)


def _fixed(pix: np.ndarray) -> np.ndarray:
    return np.round(pix * _SCALE).astype(np.int32)


def _box_corners(x, y, yaw, length, width) -> np.ndarray:
    """[K, 4, 2] corners of oriented boxes."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
    dx = local[None, :, 0] * hl[:, None]
    dy = local[None, :, 1] * hw[:, None]
    return np.stack(
        [x[:, None] + c[:, None] * dx - s[:, None] * dy, y[:, None] + s[:, None] * dx + c[:, None] * dy], axis=2
    )


def _table(value: float) -> np.ndarray:
    """A 256-entry float32 table of v * value / 255, computed in float64 as numpy's product would be."""
    return (np.arange(256) * (value / 255.0)).astype(np.float32).reshape(1, 256)


def _scale(src: np.ndarray, table: np.ndarray, dst: np.ndarray) -> None:
    """dst = table[src]: a uint8 layer into its float32 channel (cv2.LUT, several times numpy's product)."""
    res = cv2.LUT(src, table, dst=dst)
    if res.ctypes.data != dst.ctypes.data:  # cv2 allocated: dst was not a contiguous [H, W] float32
        dst[...] = res


class MapLayers:
    """A map's layers drawn once in the world frame (uint8, one channel per map layer)."""

    def __init__(self, map_data: MapData, metres_per_pixel: float, margin_m: float = 60.0):
        self.map_id, self.map_version = map_data.map_id, map_data.map_version
        feats = [(f, points_from_bytes(f.points).astype(np.float64)) for f in map_data.features]
        if feats:
            allpts = np.concatenate([p for _, p in feats])
            lo, hi = allpts.min(axis=0) - margin_m, allpts.max(axis=0) + margin_m
        else:
            lo, hi = np.array([-margin_m, -margin_m]), np.array([margin_m, margin_m])
        self.res = metres_per_pixel / MAP_SUPERSAMPLE
        self.origin = lo  # world (x, y) of pixel (0, 0) centre; image col = +x, row = +y
        w, h = (int(math.ceil(v)) + 1 for v in (hi - lo) / self.res)
        if w * h > MAX_MAP_PIXELS:
            raise RasterError(f"map {self.map_id} spans {w}x{h} px at {self.res} m/px, over the memory limit")
        planes = [np.zeros((h, w), np.uint8) for _ in MAP_LAYERS]
        for f, pts in feats:
            plane = planes[MAP_LAYERS.index(f.layer)]
            pix = _fixed((pts - lo) / self.res)
            if f.kind == "polygon":
                cv2.fillPoly(plane, [pix], 255, cv2.LINE_AA, SHIFT)
            else:
                thick = max(1, int(round(f.width_m / self.res)))
                cv2.polylines(plane, [pix], False, 255, thick, cv2.LINE_AA, SHIFT)
        self.layers = cv2.merge(planes)

    def warp(self, pose: tuple[float, float, float], raster: RasterSpec) -> np.ndarray:
        """[H, W, L] uint8: the map in the ego frame of `pose` (world x, y, yaw)."""
        ex, ey, yaw = pose
        res = raster.metres_per_pixel
        c, s = math.cos(yaw), math.sin(yaw)
        # ego pixel (col, row) -> ego metres: x = ((H-1) - row)*res - H*res/2, y = W*res/2 - col*res
        # ego metres -> world: X = ex + c*x - s*y, Y = ey + s*x + c*y; world -> map pixel: (X - ox)/mres
        a_x = np.array([0.0, -res, (raster.height - 1) * res - raster.height * res / 2])  # x = a_x . (col, row, 1)
        a_y = np.array([-res, 0.0, raster.width * res / 2])
        wx = c * a_x - s * a_y
        wy = s * a_x + c * a_y
        wx[2] += ex - self.origin[0]
        wy[2] += ey - self.origin[1]
        m = np.stack([wx, wy]) / self.res
        return cv2.warpAffine(
            self.layers,
            m.astype(np.float64),
            (raster.width, raster.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )


class Rasterizer:
    """rasterize(scene) -> float32 [C, H, W], by the spec's channel table."""

    def __init__(self, spec: Spec):
        self.spec = spec
        self.raster = r = spec.raster
        self._map: MapLayers | None = None
        # per channel, uint8 -> float32 * its value / 255 (the one layer's value for a map channel)
        self._tables = [
            _table(ch.layers[0].value if ch.source == "map" and ch.layers else ch.value) for ch in r.channels
        ]
        self._ego = np.zeros((r.height, r.width), np.uint8)
        # nuPlan get_ego_raster: a rectangle on integer pixels around the ego centre
        w_px = int(r.ego_width_m / r.metres_per_pixel)
        front_px = int((r.ego_length_m - r.ego_rear_m) / r.metres_per_pixel)
        rear_px = int(r.ego_rear_m / r.metres_per_pixel)
        cv2.rectangle(
            self._ego,
            (r.ego_col - w_px // 2, r.ego_row - front_px),
            (r.ego_col + w_px // 2, r.ego_row + rear_px),
            255,
            -1,
        )

    def set_map(self, map_data: MapData | None) -> None:
        if map_data is None:
            self._map = None
        elif self._map is None or (self._map.map_id, self._map.map_version) != (map_data.map_id, map_data.map_version):
            self._map = MapLayers(map_data, self.raster.metres_per_pixel)

    @property
    def map_key(self) -> tuple[str, int] | None:
        return None if self._map is None else (self._map.map_id, self._map.map_version)

    def _agents(self, scene: Scene, pose) -> np.ndarray:
        r = self.raster
        img = np.zeros((r.height, r.width), np.uint8)
        if not scene.agents:
            return img
        a = np.array([(g.x, g.y, g.yaw, g.length, g.width) for g in scene.agents], dtype=np.float64)
        ex, ey, eyaw = pose
        corners = _box_corners(a[:, 0], a[:, 1], a[:, 2] - eyaw, a[:, 3], a[:, 4])  # world-aligned offsets
        c, s = math.cos(eyaw), math.sin(eyaw)
        dx, dy = a[:, 0] - ex, a[:, 1] - ey
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # box centres in the ego frame
        corners = corners - a[:, None, :2] + np.stack([lx, ly], axis=1)[:, None, :]
        reach = max(r.height, r.width) * r.metres_per_pixel * 0.75 + 20.0
        keep = (np.abs(lx) < reach) & (np.abs(ly) < reach)
        pix = _fixed(ego_to_pixel(corners[keep].reshape(-1, 2), r)).reshape(-1, 4, 2)
        for quad in pix:
            cv2.fillConvexPoly(img, quad, 255, cv2.LINE_AA, SHIFT)
        return img

    def _route(self, scene: Scene, pose) -> np.ndarray:
        r = self.raster
        img = np.zeros((r.height, r.width), np.uint8)
        pts = points_from_bytes(scene.route)
        if len(pts) >= 2:
            ex, ey, eyaw = pose
            c, s = math.cos(eyaw), math.sin(eyaw)
            d = pts.astype(np.float64) - (ex, ey)
            local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
            cv2.polylines(img, [_fixed(ego_to_pixel(local, r))], False, 255, r.route_thickness_px, cv2.LINE_AA, SHIFT)
        return img

    def rasterize(self, scene: Scene, out: np.ndarray | None = None) -> np.ndarray:
        r = self.raster
        pose = (scene.ego.x, scene.ego.y, scene.ego.yaw)
        if out is None:
            out = np.empty(self.spec.raster_shape, np.float32)
        sources: dict[str, np.ndarray] = {"ego": self._ego}
        need = {ch.source for ch in r.channels}
        if "agents" in need:
            sources["agents"] = self._agents(scene, pose)
        if "route" in need:
            sources["route"] = self._route(scene, pose)
        mapped = self._map.warp(pose, r) if "map" in need and self._map is not None else None
        planes = cv2.split(mapped) if mapped is not None else None
        for i, ch in enumerate(r.channels):
            if ch.source != "map":
                _scale(sources[ch.source], self._tables[i], out[i])
                continue
            if planes is None:
                out[i] = 0.0
                continue
            if len(ch.layers) == 1:  # one layer over nothing: the painting below reduces to one product
                _scale(planes[MAP_LAYERS.index(ch.layers[0].layer)], self._tables[i], out[i])
                continue
            out[i] = 0.0
            for lv in ch.layers:  # paint in order: later layers over earlier, as nuPlan draws
                alpha = planes[MAP_LAYERS.index(lv.layer)] * (1.0 / 255.0)
                out[i] += alpha * (lv.value - out[i])
        return out


def rasterize(scene: Scene, spec: Spec, map_data: MapData | None = None) -> np.ndarray:
    """One-shot convenience; long-lived callers keep a Rasterizer so the map is drawn once."""
    rz = Rasterizer(spec)
    rz.set_map(map_data)
    return rz.rasterize(scene)
