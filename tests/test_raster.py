"""Raster conventions against nuPlan's pixel positions, for both presets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiwm.io.bundle.spec import MAP_LAYERS, preset
from tiwm.io.scene.raster import Rasterizer, ego_to_pixel
from tiwm.io.scene.schema import Agent, Header, MapData, MapFeature, Pose, Scene, points_to_bytes

PRESETS = ["tiwm", "nuplan"]


def _scene(pose=(0.0, 0.0, 0.0), agents=(), route=()) -> Scene:
    return Scene(
        Header(1, "ego", 1, 10**18, "m", 1),
        Pose(*pose),
        list(agents),
        points_to_bytes(np.array(route, "<f4").reshape(-1, 2)),
    )


def _world(pose, x, y):
    ex, ey, yaw = pose
    return ex + math.cos(yaw) * x - math.sin(yaw) * y, ey + math.sin(yaw) * x + math.cos(yaw) * y


def _centroid(img):
    rows, cols = np.indices(img.shape)
    return (rows * img).sum() / img.sum(), (cols * img).sum() / img.sum()


def _channel(spec, source):
    return [i for i, c in enumerate(spec.raster.channels) if c.source == source][0]


@pytest.mark.parametrize("name", PRESETS)
def test_pixel_mapping_matches_nuplan(name):
    r = preset(name).raster
    pix = ego_to_pixel(np.array([[10.0, 0.0], [0.0, 10.0]]), r)
    assert pix[0].tolist() == [112, 91]  # (col, row): 10 m ahead
    assert pix[1].tolist() == [92, 111]  # 10 m left


@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize("yaw", [0.0, 0.9, -2.5])
@pytest.mark.parametrize("ahead, left, row, col", [(10, 0, 91, 112), (0, 10, 111, 92), (-20, -6, 151, 124)])
def test_agents_land_on_nuplan_pixels(name, yaw, ahead, left, row, col):
    spec = preset(name)
    pose = (120.0, -40.0, yaw)
    x, y = _world(pose, ahead, left)
    scene = _scene(pose, [Agent(7, "vehicle", x, y, yaw, 1.0, 1.0, 0.0, 0.0)])
    img = Rasterizer(spec).rasterize(scene)[_channel(spec, "agents")]
    r, c = _centroid(img)
    assert abs(r - row) < 0.05 and abs(c - col) < 0.05
    assert img.max() == pytest.approx(1.0) and img.dtype == np.float32
    # anti-aliased: a box whose edges fall between pixel centres leaves partial values
    assert ((img > 0.01) & (img < 0.99)).any()


@pytest.mark.parametrize("name", PRESETS)
def test_ego_box_is_nuplans(name):
    spec = preset(name)
    img = Rasterizer(spec).rasterize(_scene())[_channel(spec, "ego")]
    assert img[112, 112] == 1.0
    rows = np.flatnonzero(img[:, 112])
    cols = np.flatnonzero(img[112])
    assert rows.min() == 112 - 8 and rows.max() == 112 + 2  # front 4.05 m ahead, rear 1.13 m behind the axle
    assert cols.min() == 110 and cols.max() == 114


@pytest.mark.parametrize("name", PRESETS)
def test_route_drawn_in_ego_frame(name):
    spec = preset(name)
    pose = (5.0, 7.0, 1.2)
    route = [_world(pose, 0, 0), _world(pose, 20, 0)]
    img = Rasterizer(spec).rasterize(_scene(pose, route=route))[_channel(spec, "route")]
    lit = np.argwhere(img > 0.5)
    assert set(lit[:, 1]) <= {111, 112, 113}
    assert lit[:, 0].min() == 71 and lit[:, 0].max() == 111


def _square(layer, cx, cy, half, fid):
    pts = np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])
    return MapFeature(fid, layer, "polygon", points_to_bytes(pts))


@pytest.mark.parametrize("name", PRESETS)
def test_map_warped_into_each_ego_frame(name):
    spec = preset(name)
    rz = Rasterizer(spec)
    rz.set_map(MapData(1, "m", 1, [_square("CROSSWALK", 30.0, 40.0, 2.0, 1)]))
    ch = [i for i, c in enumerate(spec.raster.channels) if any(lv.layer == "CROSSWALK" for lv in c.layers)][0]
    for pose in [(30.0, 30.0, math.pi / 2), (10.0, 45.0, 0.3), (35.0, 42.0, -2.0)]:
        img = rz.rasterize(_scene(pose))[ch]
        ex, ey, yaw = pose
        dx, dy = 30.0 - ex, 40.0 - ey
        local = np.array([[math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy]])
        col, row = ego_to_pixel(local, spec.raster)[0]
        r, c = _centroid(img)
        assert abs(r - row) < 0.3 and abs(c - col) < 0.3
        value = {lv.layer: lv.value for lv in spec.raster.channels[ch].layers}["CROSSWALK"]
        assert img.max() == pytest.approx(value, abs=0.02)


def test_nuplan_roadmap_paints_layers_in_order():
    spec = preset("nuplan")
    rz = Rasterizer(spec)
    rz.set_map(MapData(1, "m", 1, [_square("LANE", 10.0, 0.0, 6.0, 1), _square("STOP_LINE", 10.0, 0.0, 1.5, 2)]))
    img = rz.rasterize(_scene())[_channel(spec, "map")]
    (c0, r0), (c1, r1) = ego_to_pixel(np.array([[10.0, 0.0], [14.0, 4.0]]), spec.raster).round().astype(int)
    assert img[r0, c0] == pytest.approx(0.5, abs=0.01)  # the stop line over the lane
    assert img[r1, c1] == pytest.approx(1.0, abs=0.01)  # lane only


def test_separate_map_channels_in_tiwm_preset():
    spec = preset("tiwm")
    rz = Rasterizer(spec)
    rz.set_map(MapData(1, "m", 1, [_square("LANE", 10.0, 0.0, 6.0, 1), _square("STOP_LINE", 10.0, 0.0, 1.5, 2)]))
    out = rz.rasterize(_scene())
    names = [c.name for c in spec.raster.channels]
    assert out[names.index("lane"), 91, 112] == pytest.approx(1.0)
    assert out[names.index("stop_line"), 91, 112] == pytest.approx(1.0)
    assert out[names.index("intersection")].max() == 0.0


@pytest.mark.parametrize("name", PRESETS)
def test_rasterizing_into_any_float32_buffer_gives_the_same_values_as_a_product_in_float64(name):
    """The channels come from per-channel tables (cv2.LUT); they equal numpy's uint8 * value / 255 in
    float64 bit for bit, and a strided buffer gets the same values as a contiguous one."""
    spec = preset(name)
    rz = Rasterizer(spec)
    rz.set_map(MapData(1, "m", 1, [_square(layer, 8.0 * k, 3.0, 2.5, k) for k, layer in enumerate(MAP_LAYERS)]))
    agent = Agent(7, "vehicle", 12.0, -3.0, 0.4, 4.5, 1.9, 1.0, 0.0)
    scene = _scene((1.0, 2.0, 0.2), agents=[agent], route=[(0.0, 0.0), (40.0, 3.0)])
    fresh = rz.rasterize(scene)
    c, h, w = spec.raster_shape
    strided = np.zeros((c, h * 2, w), np.float32)[:, ::2]  # each channel's rows apart: no plane is contiguous
    rz.rasterize(scene, out=strided)
    assert np.array_equal(fresh, strided)
    for i, ch in enumerate(spec.raster.channels):
        if ch.source == "map" and len(ch.layers) != 1:
            continue
        value = ch.layers[0].value if ch.source == "map" else ch.value
        levels = np.rint(fresh[i] * 255.0 / value).astype(np.uint8)  # the uint8 layer each value came from
        expect = np.empty_like(fresh[i])
        np.multiply(levels, value / 255.0, out=expect, casting="unsafe")
        assert np.array_equal(fresh[i], expect), ch.name
        assert fresh[i].max() > 0, ch.name  # the check saw something drawn
