"""Scene schema v1: round trips (hypothesis) and every class of malformed payload rejected with a reason."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tiwm.io.scene.schema import (
    AGENT_BOUNDS,
    MAX_AGENTS,
    MAX_SCENE_BYTES,
    Agent,
    Header,
    MapData,
    MapFeature,
    Pose,
    Scene,
    SceneError,
    decode_map,
    decode_scene,
    encode,
    points_to_bytes,
    speeds_to_bytes,
)

finite = st.floats(-1e5, 1e5, allow_nan=False, allow_infinity=False, width=32)
angle = st.floats(-6.0, 6.0, allow_nan=False, width=32)
agent = st.builds(
    Agent,
    id=st.integers(0, 2**40),
    type=st.sampled_from(["vehicle", "pedestrian", "cyclist", "other"]),
    x=finite,
    y=finite,
    yaw=angle,
    length=st.floats(0.125, 30, width=32),
    width=st.floats(0.125, 9, width=32),
    vx=st.floats(-90, 90, width=32),
    vy=st.floats(-90, 90, width=32),
)
points = st.lists(st.tuples(finite, finite), max_size=50).map(
    lambda p: points_to_bytes(np.array(p, "<f4").reshape(-1, 2))
)
header = st.builds(
    Header,
    schema_version=st.just(1),
    vehicle_id=st.text("abcdefgh-_0123", min_size=1, max_size=20),
    seq=st.integers(0, 2**62),
    capture_time_ns=st.integers(1, 2**62),
    map_id=st.text("abcdef0123", min_size=1, max_size=20),
    map_version=st.integers(0, 1000),
)
scene = st.builds(
    Scene,
    header=header,
    ego=st.builds(Pose, x=finite, y=finite, yaw=angle),
    agents=st.lists(agent, max_size=20),
    route=points,
)


def good_scene(**over) -> Scene:
    s = Scene(
        header=Header(1, "ego", 1, 10**18, "m", 1),
        ego=Pose(1.0, 2.0, 0.3),
        agents=[Agent(1, "vehicle", 5.0, 1.0, 0.0, 4.5, 2.0, 3.0, 0.0)],
        route=points_to_bytes(np.array([[0, 0], [10, 0]], "<f4")),
    )
    for k, v in over.items():
        setattr(s, k, v)
    return s


@settings(max_examples=200, deadline=None)
@given(scene)
def test_scene_round_trip(s):
    assert decode_scene(encode(s)) == s


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.builds(
            MapFeature,
            id=st.integers(0, 10**6),
            layer=st.sampled_from(["LANE", "INTERSECTION", "STOP_LINE", "CROSSWALK"]),
            kind=st.just("polygon"),
            points=st.lists(st.tuples(finite, finite), min_size=3, max_size=20).map(
                lambda p: points_to_bytes(np.array(p, "<f4"))
            ),
        ),
        max_size=10,
    )
)
def test_map_round_trip(features):
    m = MapData(1, "town", 3, features)
    assert decode_map(encode(m)) == m


def _reason(payload) -> SceneError:
    with pytest.raises(SceneError) as err:
        decode_scene(payload)
    return err.value


def test_truncated():
    data = encode(good_scene())
    for cut in (1, len(data) // 2, len(data) - 1):
        assert _reason(data[:cut]).reason in ("msgpack", "type")


def test_wrong_version():
    s = good_scene()
    s.header.schema_version = 2
    e = _reason(encode(s))
    assert e.reason == "version" and e.path == "$.header.schema_version"


def test_wrong_types_name_the_path():
    raw = msgspec.to_builtins(good_scene())
    raw["agents"][0]["length"] = "long"
    e = _reason(msgspec.msgpack.encode(raw))
    assert e.reason == "type" and e.path == "$.agents[0].length"
    raw = msgspec.to_builtins(good_scene())
    raw["surprise"] = 1
    assert _reason(msgspec.msgpack.encode(raw)).reason == "type"
    assert _reason(b"\x93\x01\x02\x03").reason == "type"  # an array, not a map
    # regression (found by fuzzing): a non-string map key has a clean path, not a fragment
    e = _reason(b"\x81\x01\x02")
    assert e.reason == "type" and e.path == "$" and "map key" in e.message
    assert _reason("text").reason == "type"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_inf(bad):
    s = good_scene()
    s.agents[0].vx = bad
    e = _reason(encode(s))
    assert e.reason == "nonfinite" and e.path == "$.agents[0].vx"
    s = good_scene(route=points_to_bytes(np.array([[0, 0], [bad, 1]], "<f4")))
    e = _reason(encode(s))
    assert e.reason == "nonfinite" and e.path == "$.route[1]"


@settings(max_examples=200, deadline=None)
@given(
    faults=st.lists(
        st.tuples(
            st.integers(0, 39),
            st.sampled_from([name for name, _, _ in AGENT_BOUNDS] + ["id"]),
            st.sampled_from([math.nan, math.inf, -math.inf, 1e7, -1e7, 0.0]),
        ),
        min_size=1,
        max_size=3,
    )
)
def test_a_bad_agent_field_is_named_first_in_agent_then_field_order(faults):
    """The agents are checked all at once; the error still names the first fault by agent, then by
    field in the schema's order, with its reason, as a one-by-one check does."""
    s = good_scene(agents=[Agent(i, "vehicle", 5.0 + i, 1.0, 0.0, 4.5, 2.0, 3.0, 0.0) for i in range(40)])
    order = [name for name, _, _ in AGENT_BOUNDS]
    for i, field, value in faults:
        if field == "id":
            s.agents[i].id = -1
        else:
            setattr(s.agents[i], field, value)
    expected = []  # (agent, field's place, reason) of every fault the scene now holds
    for i, a in enumerate(s.agents):
        if a.id < 0:
            expected.append((i, -1, "range"))
        for f, (name, lo, hi) in enumerate(AGENT_BOUNDS):
            v = getattr(a, name)
            if not math.isfinite(v):
                expected.append((i, f, "nonfinite"))
            elif not lo <= v <= hi:
                expected.append((i, f, "range"))
    if not expected:
        assert decode_scene(encode(s)) == s
        return
    i, f, reason = min(expected)
    e = _reason(encode(s))
    assert e.path == f"$.agents[{i}].{'id' if f < 0 else order[f]}" and e.reason == reason


def test_out_of_range():
    s = good_scene()
    s.agents[0].length = -1.0
    assert _reason(encode(s)).path == "$.agents[0].length"
    s = good_scene()
    s.ego.x = 1e9
    assert _reason(encode(s)).reason == "range"
    s = good_scene()
    s.header.vehicle_id = ""
    assert _reason(encode(s)).path == "$.header.vehicle_id"
    s = good_scene(route=b"\x00" * 7)
    assert _reason(encode(s)).path == "$.route"


def test_route_speed_limits_one_per_route_point_each_a_speed():
    """The optional legal limits along the route round-trip, and each malformed form is rejected with
    its reason and the offending index."""
    limits = speeds_to_bytes(np.array([6.71, 13.41]))
    assert decode_scene(encode(good_scene(route_speed_limits=limits))).route_speed_limits == limits
    cases = [
        (speeds_to_bytes(np.array([6.71])), "count", "$.route_speed_limits"),
        (limits[:6], "type", "$.route_speed_limits"),
        (speeds_to_bytes(np.array([6.71, math.nan])), "nonfinite", "$.route_speed_limits[1]"),
        (speeds_to_bytes(np.array([0.0, 6.71])), "range", "$.route_speed_limits[0]"),
        (speeds_to_bytes(np.array([6.71, 101.0])), "range", "$.route_speed_limits[1]"),
    ]
    for data, reason, path in cases:
        e = _reason(encode(good_scene(route_speed_limits=data)))
        assert (e.reason, e.path) == (reason, path), data


def test_oversize_and_too_many_agents():
    assert _reason(b"\x00" * (MAX_SCENE_BYTES + 1)).reason == "size"
    s = good_scene(agents=[Agent(i, "vehicle", 1.0, 1.0, 0.0, 4.0, 2.0, 0.0, 0.0) for i in range(MAX_AGENTS + 1)])
    e = _reason(encode(s))
    assert e.reason == "count" and e.path == "$.agents"


def test_bad_map_feature():
    m = MapData(1, "m", 1, [MapFeature(1, "LANE", "polygon", points_to_bytes(np.zeros((2, 2), "<f4")))])
    with pytest.raises(SceneError, match="at least 3"):
        decode_map(encode(m))
    raw = msgspec.to_builtins(MapData(1, "m", 1, []))
    raw["features"] = [{"id": 1, "layer": "PARKING", "kind": "polygon", "points": b""}]
    with pytest.raises(SceneError) as err:
        decode_map(msgspec.msgpack.encode(raw))
    assert err.value.path == "$.features[0].layer"
