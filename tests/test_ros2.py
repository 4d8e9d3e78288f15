"""ROS 2 over Zenoh: the type hashes against ROS's reference generator, rmw_zenoh's attachment, keys and
tokens in golden bytes, a Lanelet2 map written with lanelet2's own writer rasterized where it says, and
then the runtime in an Autoware system: an independent rmw_zenoh peer (zenoh-ros2-sdk) drives it and
receives a Trajectory that matches the CAN plan; a ROS 2 MCAP bag replays into it."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("lanelet2")

import autoware_world as W  # noqa: E402

from tiwm.io.ros2 import autoware  # noqa: E402
from tiwm.io.ros2 import rmw_zenoh as R  # noqa: E402
from tiwm.io.ros2 import types as T  # noqa: E402
from tiwm.io.scene.schema import decode_scene, encode, speeds_from_bytes  # noqa: E402

HERE = Path(__file__).parent
MSG_ROOT = Path(str(T.msg_root()))
SHIPPED = sorted(f"{p.parent.parent.name}/msg/{p.stem}" for p in MSG_ROOT.glob("*/msg/*.msg"))


def _reference_hashes() -> dict[str, str]:
    """Every shipped type's RIHS01 by rosidl's own generator (ros-rosidl-generator-type-description):
    each .msg converted to IDL by rosidl_adapter, parsed by rosidl_parser, hashed as generate_type_hash does."""
    import tempfile

    from rosidl_adapter.msg import convert_msg_to_idl
    from rosidl_generator_type_description import (
        add_msg,
        calculate_type_hash,
        extract_full_type_description,
        serialize_individual_type_description,
    )
    from rosidl_parser.definition import IdlLocator, Message
    from rosidl_parser.parser import parse_idl_file

    root = MSG_ROOT
    individual: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for msg in root.glob("*/msg/*.msg"):
            pkg = msg.parent.parent.name
            out = Path(tmp) / pkg
            idl = convert_msg_to_idl(root / pkg, pkg, Path("msg") / msg.name, out)
            tree = parse_idl_file(IdlLocator(out, idl.relative_to(out)))
            for el in tree.content.elements:
                if isinstance(el, Message):
                    add_msg(el, individual)
    lookup = {k: serialize_individual_type_description(v.namespaced_type, v.members) for k, v in individual.items()}
    return {k: calculate_type_hash(extract_full_type_description(k, lookup)) for k in individual}


def test_type_hashes_equal_rosidls_reference_generator():
    pytest.importorskip("rosidl_generator_type_description")
    reference = _reference_hashes()
    assert set(reference) == set(SHIPPED) and len(SHIPPED) >= 30
    assert {n: T.type_hash(n) for n in SHIPPED} == reference
    # and the figures checked on this machine for the issue (autoware_msgs 1.12)
    assert T.type_hash(T.TRAJECTORY).startswith("RIHS01_8259168a") and T.type_hash(T.TRAJECTORY).endswith("61b2")
    assert T.type_hash(T.PREDICTED_OBJECTS).startswith("RIHS01_b6315130") and T.type_hash(T.PREDICTED_OBJECTS).endswith(
        "0a08"
    )
    assert T.type_hash(T.ODOMETRY).startswith("RIHS01_3cc97dc7") and T.type_hash(T.CONTROL).startswith(
        "RIHS01_7818be59"
    )


def test_data_keys_and_attachments_in_rmw_zenohs_bytes():
    key = R.data_key(0, "/planning/scenario_planning/trajectory", T.TRAJECTORY)
    assert key == (
        "0/planning/scenario_planning/trajectory/autoware_planning_msgs::msg::dds_::Trajectory_/"
        "RIHS01_8259168af0abd0d3fa8297048f83aae4dad0955bd2d4e0904bcdc4f6f99a61b2"
    )
    gid = bytes(range(16))
    att = R.attachment(1, 1_767_225_600_000_000_000, gid)
    # int64 LE sequence | int64 LE source timestamp (ns) | 0x10 | the 16-byte GID
    assert att.hex() == "01000000000000000000faed5172861810000102030405060708090a0b0c0d0e0f"
    assert R.read_attachment(att) == R.Attachment(1, 1_767_225_600_000_000_000, gid)
    old = R.attachment(7, 9, gid, "jazzy-0.2.0")  # Jazzy 0.2.0..0.2.3: labelled, the GID reversed
    assert old[:16] == b"\x0fsequence_number" and old[-16:] == gid[::-1]
    assert R.read_attachment(old) == R.Attachment(7, 9, gid)
    sdk = (5).to_bytes(8, "little") + (6).to_bytes(8, "little") + bytes([16]) + gid  # zenoh-ros2-sdk's own writer
    assert R.read_attachment(sdk) == R.Attachment(5, 6, gid)
    for bad, reason in ((None, "no_attachment"), (b"\x01\x02", "attachment")):
        with pytest.raises(T.Ros2Error) as e:
            R.read_attachment(bad)
        assert e.value.reason == reason


def test_liveliness_tokens_qos_and_gid():
    node = R.NodeName(domain=0, namespace="/", name="tiwm_runtime")
    assert R.liveliness_key("aabb", 0, 0, "NN", node) == "@ros2_lv/0/aabb/0/0/NN/%/%/tiwm_runtime"
    pub = R.liveliness_key("aabb", 0, 3, "MP", node, ("/planning/scenario_planning/trajectory", T.TRAJECTORY, R.Qos(1)))
    assert pub == (
        "@ros2_lv/0/aabb/0/3/MP/%/%/tiwm_runtime/%planning%scenario_planning%trajectory/"
        "autoware_planning_msgs::msg::dds_::Trajectory_/" + T.type_hash(T.TRAJECTORY) + "/::,1:,:,:,,"
    )
    assert R.Qos(1, transient_local=True).keyexpr() == ":1:,1:,:,:,," and R.Qos().keyexpr() == "::,:,:,:,,"
    import xxhash

    digest = xxhash.xxh3_128(pub.encode()).intdigest()
    assert R.gid(pub) == (digest & (2**64 - 1)).to_bytes(8, "little") + (digest >> 64).to_bytes(8, "little")


def test_cdr_round_trip_with_the_encapsulation_header():
    fields = W.odometry_fields(1_767_225_600_500_000_000, 1.0, W.STRAIGHT)
    data = T.serialize(T.message(T.ODOMETRY)(**fields), T.ODOMETRY)
    assert data[:4] == T.CDR_HEADER
    back = T.deserialize(data, T.ODOMETRY)
    assert back.pose.pose.position.x == pytest.approx(-12.0) and back.child_frame_id == "base_link"
    with pytest.raises(T.Ros2Error) as e:
        T.deserialize(data[:20], T.ODOMETRY)
    assert e.value.reason == "cdr"


def test_a_lanelet2_map_from_lanelet2s_own_writer_lands_where_it_says(tmp_path):
    """Lanes, the stop line and the crosswalk, rasterized in the ego frame: nuPlan's pixel rule (10 m
    ahead is row 91, column 112; 0.5 m a pixel)."""
    from tiwm.io.bundle.spec import preset
    from tiwm.io.scene.raster import Rasterizer

    path = tmp_path / "map.osm"
    route = W.write_map(path, W.STRAIGHT)["route"]
    m = autoware.Lanelet2Map.from_file(path, W.ORIGIN)
    layers = sorted({f.layer for f in m.data.features})
    assert layers == ["CROSSWALK", "LANE", "STOP_LINE"] and len(m.data.features) == 6 + 1 + 1
    spec = preset("tiwm")
    rz = Rasterizer(spec)
    rz.set_map(m.data)
    ego = autoware.Pose(40.0, W.EGO_LANE, 0.0)
    raster = rz.rasterize(autoware.scene("ego", 0, 0, ego, [], m.route(_route(route)), m.map_id))
    ch = {c.name: i for i, c in enumerate(spec.raster.channels)}

    def at(channel: str, ahead: float, left: float) -> float:
        row, col = 223 - (ahead + 56.0) / 0.5, (56.0 - left) / 0.5
        return float(raster[ch[channel], int(round(row)), int(round(col))])

    assert at("lane", 10.0, 0.0) == 1.0 and at("lane", 10.0, 5.0) == 1.0  # both lanes: y_world -3.5..3.5
    assert at("lane", 10.0, -2.5) == 0.0 and at("lane", 10.0, 6.0) == 0.0  # beyond the road's edges
    assert at("stop_line", 20.0, 0.0) > 0.5 and at("stop_line", 18.0, 0.0) == 0.0  # the stop line at x = 60
    assert at("crosswalk", 26.0, 2.0) == 1.0 and at("crosswalk", 30.0, 2.0) == 0.0  # x 64..68
    assert at("baseline", 20.0, 0.0) > 0.5 and at("baseline", 20.0, 3.0) == 0.0  # the route's centreline


def _route(lanelets):
    return T.message(T.ROUTE)(**W.route_fields(0, lanelets, W.STRAIGHT))


def test_autoware_objects_odometry_and_route_become_a_scene(tmp_path):
    path = tmp_path / "map.osm"
    route = W.write_map(path, W.STRAIGHT)["route"]
    m = autoware.Lanelet2Map.from_file(path, W.ORIGIN)
    objects = T.message(T.PREDICTED_OBJECTS)(**W.objects_fields(10**18, 2.0, W.STRAIGHT))
    agents = autoware.agents(objects)
    assert [a.type for a in agents] == ["vehicle", "pedestrian"]
    car = agents[0]
    assert car.x == pytest.approx(W.STRAIGHT.ego_at(2.0)[0] + 30)
    assert (car.length, car.width) == pytest.approx((4.5, 1.9))
    assert car.vx == pytest.approx(W.STRAIGHT.ego_speed_mps) and car.vy == pytest.approx(0.0, abs=1e-9)
    ped = agents[1]
    assert ped.yaw == pytest.approx(math.pi / 2)
    line, limits = m.route(_route(route))
    assert limits is None  # no lanelet has a speed_limit
    assert line[0, 0] == pytest.approx(-100.0) and line[-1, 0] == pytest.approx(200.0, abs=1e-3)
    assert np.allclose(line[:, 1], W.EGO_LANE) and np.allclose(np.diff(line[:, 0]), 1.0, atol=1e-3)
    with pytest.raises(T.Ros2Error) as e:
        m.route(_route([route[0], 999999]))
    assert e.value.reason == "route"


def test_the_lanelets_speed_limits_become_the_routes_and_the_scenes(tmp_path):
    """Autoware's lanelet `speed_limit` (km/h) along the route: each point carries the limit of the
    lanelet it starts, the shared end points the next one's, and the scene sends them; a malformed
    limit is the map's error, said."""
    path = tmp_path / "map.osm"
    route = W.write_map(path, W.STRAIGHT, speed_limits_kmh=(50, 30, 40))["route"]
    m = autoware.Lanelet2Map.from_file(path, W.ORIGIN)
    line, limits = m.route(_route(route))
    x = line[:, 0]
    assert np.allclose(limits[x < -0.5], 50 / 3.6) and np.allclose(limits[(x > -0.5) & (x < 99.5)], 30 / 3.6)
    assert np.allclose(limits[x > 99.5], 40 / 3.6)
    ego = autoware.Pose(float(x[10]), W.EGO_LANE, 0.0)
    scene = decode_scene(encode(autoware.scene("ego", 0, 1, ego, [], m.route(_route(route)), m.map_id)))
    assert np.allclose(speeds_from_bytes(scene.route_speed_limits), limits)
    W.write_map(path, W.STRAIGHT, speed_limits_kmh=(50, -1, 40))
    with pytest.raises(T.Ros2Error) as e:
        autoware.Lanelet2Map.from_file(path, W.ORIGIN)
    assert e.value.reason == "map" and "-1 km/h" in str(e.value)


def test_a_plan_becomes_a_trajectory_in_the_map_frame():
    t = np.arange(1, 81) * 0.1
    points = np.stack([5.0 * t, 0.02 * (5.0 * t) ** 2], axis=1)  # a gentle left bend
    headings = np.arctan(0.04 * points[:, 0])
    ego = autoware.Pose(100.0, 50.0, math.pi / 2)
    from tiwm.safety.control import speed_profile

    speeds, accels = speed_profile(points, 0.1)
    msg = autoware.trajectory(points, headings, 0.1, ego, 1_767_225_600_000_000_000, speeds, accels)
    back = T.deserialize(T.serialize(msg, T.TRAJECTORY), T.TRAJECTORY)
    assert back.header.frame_id == "map" and len(back.points) == 80
    p0 = back.points[0]
    assert (p0.pose.position.x, p0.pose.position.y) == pytest.approx((100.0 - 0.02 * 0.25, 50.5), abs=1e-6)
    assert autoware.yaw_of(p0.pose.orientation) == pytest.approx(math.pi / 2 + headings[0])
    assert (back.points[9].time_from_start.sec, back.points[9].time_from_start.nanosec) == (1, 0)
    assert p0.longitudinal_velocity_mps == pytest.approx(5.0, rel=0.05)


# --- the runtime in an Autoware system ---------------------------------------------------------------------
@pytest.mark.system
def test_an_rmw_zenoh_peer_drives_the_runtime_and_gets_a_trajectory_matching_the_can_plan(fp32_bundle, tmp_path):
    pytest.importorskip("zenoh_ros2_sdk")
    from tiwm.io.host.netns import namespace_unavailable, run_in_namespace

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    res = run_in_namespace(f"{sys.executable} {HERE}/drivers/autoware_driver.py {fp32_bundle} {tmp_path}", timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    r = json.loads((tmp_path / "autoware.json").read_text())
    c = r["runtime"]["counters"]
    assert r["runtime"]["rc"] == 0 and r["runtime"]["unreconciled"] == [], r["runtime"]["stderr"]
    assert c["ros2_scenes"] >= 60 and c["planned"] >= 40
    assert c.get("ros2_refused_type_hash", 0) >= 1  # the publisher of another type version: refused by name
    # the independent peer received and decoded every Trajectory; each matches the CAN plan of its scene
    matched = r["matched"]
    assert r["sdk_trajectories"] == c["plans_sent"] >= 40 and len(matched) >= 40
    assert max(m["max_error_m"] for m in matched) <= 0.011  # CAN's 0.01 m steps, halved, plus float32
    assert all(m["points"] == 80 and m["frame_id"] == "map" for m in matched)
    # our samples as rmw_zenoh writes them: the key, the 33-byte attachment, CDR; rosbags decodes each
    raw = r["raw"]
    assert raw["key"] == R.data_key(0, "/planning/scenario_planning/trajectory", T.TRAJECTORY)
    assert raw["attachment_lengths"] == [33] and raw["sequences_from_one"] and raw["rosbags_decoded"] == raw["count"]
    assert raw["gid_is_the_token_hash"]
    tokens = r["tokens"]
    assert any(t.endswith("/NN/%/%/tiwm_runtime") for t in tokens)
    assert sum("/MP/" in t for t in tokens) == 2 and sum("/MS/" in t for t in tokens) == 3
    assert r["diagnostics"] >= 5
    # on the curve (not axis-aligned), as Autoware's planning validator sees each one: every check passes,
    # collision with the published objects over 3 s included, and each starts at the ego's speed
    assert [v["failed"] for v in r["validated"]] == [[] for _ in r["validated"]]
    assert all(abs(v["first_speed_mps"] - r["ego_speed_mps"]) <= 3.0 for v in r["validated"])


@pytest.mark.system
@pytest.mark.parametrize("speed", [0.0, 5.0])
def test_the_ego_standing_or_at_speed_gets_plans_that_start_at_its_speed(fp32_bundle, tmp_path, speed):
    """The ego standing, or at 5 m/s, on the curve. The demo model plans about 8.4 m/s whatever the
    ego's speed; the velocity smoother (on by default) drives its path from the odometry's speed, so
    every plan reaches Autoware, passes every validator check and starts at the ego's speed (a standing
    ego: the engage speed plus one step of [smoother]'s acceleration). Without the smoother the velocity
    deviation withholds them all (test_loop, test_safety)."""
    pytest.importorskip("zenoh_ros2_sdk")
    from tiwm.io.host.netns import namespace_unavailable, run_in_namespace
    from tiwm.safety.limits import load_limits

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    cmd = f"{sys.executable} {HERE}/drivers/autoware_driver.py {fp32_bundle} {tmp_path} --speed {speed}"
    res = run_in_namespace(cmd, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    r = json.loads((tmp_path / "autoware.json").read_text())
    c, fired = r["runtime"]["counters"], r["runtime"]["plan_check"]
    assert r["runtime"]["rc"] == 0 and c["planned"] >= 40
    assert c["plans_invalid"] == 0 and fired == {} and r["sdk_trajectories"] >= c["planned"]
    assert [v["failed"] for v in r["validated"]] == [[] for _ in r["validated"]]
    sm = load_limits().smoother
    start = max(speed, sm.engage_mps) + sm.accel_mps2 * 0.1  # the first point's speed, one step on
    assert all(abs(v["first_speed_mps"] - start) <= 0.1 for v in r["validated"])


@pytest.mark.system
def test_a_random_init_bundle_publishes_no_ordinary_trajectory(random_fp32_bundle, tmp_path):
    """Every plan of random weights fails the plan check; under the default policy (last_valid) with no
    valid plan ever made, the Autoware side receives no Trajectory at all, only the diagnostics."""
    pytest.importorskip("zenoh_ros2_sdk")
    from tiwm.io.host.netns import namespace_unavailable, run_in_namespace

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    res = run_in_namespace(
        f"{sys.executable} {HERE}/drivers/autoware_driver.py {random_fp32_bundle} {tmp_path}", timeout=300
    )
    assert res.returncode == 0, res.stderr[-4000:]
    r = json.loads((tmp_path / "autoware.json").read_text())
    c = r["runtime"]["counters"]
    assert r["runtime"]["rc"] == 0 and c["planned"] >= 40 and c["plans_invalid"] == c["planned"]
    assert r["sdk_trajectories"] == 0 and r["raw"]["count"] == 0 and r["diagnostics"] >= 5


@pytest.mark.system
def test_a_ros2_mcap_bag_of_autoware_messages_replays_into_the_runtime(fp32_bundle, tmp_path):
    from tiwm.io.host.netns import namespace_unavailable, run_in_namespace

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    res = run_in_namespace(
        f"{sys.executable} {HERE}/drivers/autoware_driver.py {fp32_bundle} {tmp_path} --bag", timeout=300
    )
    assert res.returncode == 0, res.stderr[-4000:]
    r = json.loads((tmp_path / "autoware.json").read_text())
    assert r["bag"]["messages"] >= 150 and {t for t in r["bag"]["topics"]} >= {T.ODOMETRY, T.PREDICTED_OBJECTS, T.ROUTE}
    c = r["runtime"]["counters"]
    assert r["runtime"]["rc"] == 0 and c["ros2_scenes"] >= 60 and c["planned"] >= 40, (r["runtime"], r["bag"])
    assert len(r["matched"]) >= 40 and max(m["max_error_m"] for m in r["matched"]) <= 0.011
