"""How a raster is shown to people: its channels composited in one palette, the map below and
the ego on top. tiwm-viz and tiwm-view draw with it, so the two pictures agree."""

from __future__ import annotations

import numpy as np

LAYER_COLOURS = {
    "ego": (1.0, 0.25, 0.25),
    "agents": (0.2, 0.6, 1.0),
    "lane": (0.35, 0.35, 0.35),
    "roadmap": (0.35, 0.35, 0.35),
    "intersection": (0.5, 0.45, 0.25),
    "stop_line": (1.0, 0.9, 0.1),
    "crosswalk": (0.8, 0.8, 0.8),
    "baseline": (0.2, 0.9, 0.3),
}


PAINT_ORDER = {"map": 0, "route": 1, "agents": 2, "ego": 3}  # the map below, the ego on top


def composite(raster: np.ndarray, spec) -> np.ndarray:
    """[C, H, W] -> RGB [H, W, 3]: map layers first, then route, agents and ego, over black."""
    rgb = np.zeros((*raster.shape[1:], 3), np.float32)
    order = sorted(range(len(spec.raster.channels)), key=lambda i: PAINT_ORDER[spec.raster.channels[i].source])
    for ch, plane in ((spec.raster.channels[i], raster[i]) for i in order):
        colour = np.array(LAYER_COLOURS.get(ch.name, (0.7, 0.3, 0.9)), np.float32)
        a = np.clip(plane, 0, 1)[..., None]
        rgb = rgb * (1 - a) + colour * a
    return rgb


def composite_rgb8(raster: np.ndarray, spec) -> np.ndarray:
    """composite() as an 8-bit RGB image [H, W, 3]."""
    return np.round(composite(raster, spec) * 255).astype(np.uint8)
