from __future__ import annotations

import json

import pytest

from tiwm.io.bundle.spec import PRESETS, Spec, SpecError, preset


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_json(name):
    spec = preset(name)
    again = Spec.from_dict(json.loads(spec.to_json()))
    assert again == spec
    assert spec.raster.height == spec.raster.width == 224 and spec.raster.metres_per_pixel == 0.5
    assert spec.history.frames == 4 and spec.history.stride_s == 0.5
    assert spec.tokens.count == 16 and spec.trajectory.points == 80 and spec.trajectory.dt_s == 0.1


def test_preset_channel_tables():
    assert [c.name for c in preset("tiwm").raster.channels] == [
        "ego",
        "agents",
        "lane",
        "intersection",
        "stop_line",
        "crosswalk",
        "baseline",
    ]
    nuplan = preset("nuplan").raster.channels
    assert [c.name for c in nuplan] == ["ego", "agents", "roadmap", "baseline"]
    assert {lv.layer: lv.value for lv in nuplan[2].layers} == {
        "LANE": 1.0,
        "INTERSECTION": 1.0,
        "STOP_LINE": 0.5,
        "CROSSWALK": 0.5,
    }


def test_spec_is_immutable():
    with pytest.raises(AttributeError):
        preset("tiwm").tokens.count = 8


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["raster"].update(height="big"), "raster.height"),
        (lambda d: d["raster"]["channels"][0].update(source="lidar"), "channels[0].source"),
        (lambda d: d["tokens"].pop("dim"), "dim"),
        (lambda d: d.update(version=99), "spec.version"),
        (lambda d: d["history"].update(tolerance_s=1.0), "tolerance_s"),
    ],
)
def test_bad_spec_names_the_field(mutate, field):
    d = json.loads(preset("tiwm").to_json())
    mutate(d)
    with pytest.raises(SpecError, match=field.replace("[", r"\[").replace("]", r"\]")):
        Spec.from_dict(d)


def test_unknown_preset():
    with pytest.raises(SpecError, match="unknown spec preset"):
        preset("carla")
