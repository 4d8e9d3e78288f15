"""The synthetic world: deterministic, lane-following, car-following, stopping at stop lines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiwm.io.bundle.spec import EGO_WIDTH_M
from tiwm.io.scene.schema import decode_map, decode_scene, encode
from tiwm.safety.limits import load_limits
from tiwm.sim.geometry import MapGeometry, box_corners
from tiwm.world.synthetic import EGO_LENGTH_M, LAT_ACCEL, SIM_DT, Simulator, generate, iter_scenes

LIMITS = load_limits()


def test_deterministic_by_seed():
    a_map, a = generate(seed=5, count=6, rate_hz=2)
    b_map, b = generate(seed=5, count=6, rate_hz=2)
    _, c = generate(seed=6, count=6, rate_hz=2)
    assert [encode(s.scene) for s in a] == [encode(s.scene) for s in b]
    assert encode(a_map.to_message()) == encode(b_map.to_message())
    assert encode(a[0].scene) != encode(c[0].scene)
    assert all(np.array_equal(x.future, y.future) for x, y in zip(a, b))


@pytest.mark.parametrize("rate", [2, 10, 20])
def test_rates_and_valid_payloads(rate):
    world, samples = generate(seed=1, count=5, rate_hz=rate)
    times = [s.scene.header.capture_time_ns for s in samples]
    assert np.allclose(np.diff(times), 1e9 / rate)
    assert [s.scene.header.seq for s in samples] == list(range(5))
    m = decode_map(encode(world.to_message()))
    layers = {f.layer for f in m.features}
    assert layers == {"LANE", "INTERSECTION", "STOP_LINE", "CROSSWALK"}
    for s in samples:
        decode_scene(encode(s.scene))
        assert s.future.shape == (80, 2)


def test_future_is_the_ego_motion():
    _, samples = generate(seed=2, count=4, rate_hz=2)
    for a, b in zip(samples, samples[1:]):
        # the ego at the next scene (0.5 s later) is where a's future said at t + 0.5 s
        ex, ey, yaw = a.scene.ego.x, a.scene.ego.y, a.scene.ego.yaw
        dx, dy = b.scene.ego.x - ex, b.scene.ego.y - ey
        local = np.array([math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy])
        assert np.allclose(a.future[4], local, atol=1e-3)


def test_map_size_follows_request():
    counts = {n: len(generate(seed=0, count=1, rate_hz=2, map_polygons=n)[0].features) for n in (50, 300, 1000)}
    for n, got in counts.items():
        assert 0.8 * n <= got <= 1.3 * n, counts


def test_vehicles_follow_lanes_stop_at_stop_lines_and_never_collide():
    sim = Simulator(seed=3, vehicles=14, pedestrians=4)
    stopped_at_line = 0
    for _ in range(20 * 60):
        sim.step()
        pos = np.array([v.path.at(v.s)[:2] for v in sim.vehicles])
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2) + np.eye(len(pos)) * 1e3
        assert d.min() > 2.0, "two vehicles overlap"
        for v in sim.vehicles:
            if v.state == "wait":
                to_line = v.path.stop_s - (v.s + v.length / 2)
                assert v.v < 0.5 and -0.5 < to_line < 1.5
                stopped_at_line += 1
    assert stopped_at_line > 0
    # positions lie on lane paths by construction; the paths lie inside the drawn lanes + box
    lanes = [f for f in sim.map.features if f.layer in ("LANE", "INTERSECTION")]
    assert lanes


def test_live_iterator_has_wall_clock_times():
    world, gen = iter_scenes(seed=0, rate_hz=10, base_time_ns=2 * 10**18)
    first, second = next(gen), next(gen)
    assert first.header.capture_time_ns == 2 * 10**18
    assert second.header.capture_time_ns - first.header.capture_time_ns == 10**8
    assert first.header.map_id == world.map_id


def test_ego_can_start_near_its_stop_line():
    default = Simulator(seed=7)
    near = [Simulator(seed=seed, ego_before_stop_m=(15.0, 45.0)) for seed in (7, 8, 9)]
    assert near[0].ego.path is not default.ego.path or near[0].ego.s != default.ego.s
    seen = []
    for sim in near:
        assert 15.0 <= sim.ego.path.stop_s - sim.ego.s <= 45.0
        states = set()
        for _ in range(20 * 20):  # 20 s
            sim.step()
            states.add(sim.ego.state)
        seen.append(states)
    assert all("wait" in states for states in seen), seen  # each reaches its line and stops
    assert any("cross" in states for states in seen), seen  # and one, its turn come, pulls away


def test_a_stream_that_waited_for_its_subscriber_is_stamped_from_its_first_publish():
    """tiwm-scenes --wait: the scenes' capture times start when the first is published, not when the
    process started, or a runtime that took seconds to start would reject every one as stale."""
    import time

    from tiwm.world.cli import _from_now
    from tiwm.world.synthetic import iter_scenes

    _, gen = iter_scenes(seed=3, rate_hz=10, base_time_ns=time.time_ns() - 30 * 10**9)  # stamped 30 s ago
    stream = _from_now(gen)
    before = time.time_ns()
    first, second = next(stream), next(stream)
    assert before <= first.header.capture_time_ns <= time.time_ns()
    assert second.header.capture_time_ns - first.header.capture_time_ns == 10**8  # the stream's own spacing


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_route_is_one_a_car_can_drive(seed):
    """The ego's box along every route stays on the drivable area (the right turns sweep the kerb
    fillets); no route is tighter than 60 % of the steering's lock; each turn is labelled by the way
    it turns (right-hand traffic: right turns from the kerb lane, left turns from the inner lane)."""
    world = Simulator(seed).map
    geo = MapGeometry(world)
    for p in world.paths:
        s = np.arange(10.0, p.length - 10.0, 0.5)  # the far ends lie at the map's edge
        x, y, yaw = np.array([p.at(v) for v in s]).T
        corners = box_corners(x, y, yaw, EGO_LENGTH_M, EGO_WIDTH_M).reshape(-1, 2)
        outside = max(geo.distance_to_drivable(cx, cy) for cx, cy in corners)
        assert outside == 0.0, (p.index, p.turn, outside)
        assert np.abs(p.curvature).max() <= 0.6 * LIMITS.steering.curvature_max, (p.index, p.turn)
        inside = (p.s >= p.box_s[0]) & (p.s <= p.box_s[1])
        turned = float(p.heading[inside][-1] - p.heading[inside][0])
        expected = {"straight": 0.0, "left": math.pi / 2, "right": -math.pi / 2}[p.turn]
        assert abs(turned - expected) < 0.1, (p.index, p.turn, turned)
        if p.turn != "straight":
            assert p.lane_in[1] == {"right": 1, "left": 0}[p.turn]  # the kerb lane, the inner lane
    assert sorted(p.turn for p in world.paths).count("right") == 4 == sorted(p.turn for p in world.paths).count("left")


def test_drivers_slow_for_curves_within_the_steering_and_the_ego_keeps_the_limit():
    """Over a minute of traffic, on every route: lateral acceleration near the drivers' 2 m/s^2 at
    most, curvature changing at half the rate the command gate allows at that speed or less, and the
    ego (the expert) never above its lane's legal limit."""
    worst_rate = worst_lateral = worst_over = 0.0
    for seed in (0, 1):
        sim = Simulator(seed)
        last: dict[int, tuple] = {}
        for _ in range(20 * 60):
            sim.step()
            for v in sim.vehicles:
                k = float(np.interp(v.s, v.path.s, v.path.curvature))
                worst_lateral = max(worst_lateral, v.v**2 * abs(k))
                if v.id in last and last[v.id][0] is v.path:
                    rate = abs(k - last[v.id][1]) / SIM_DT
                    worst_rate = max(worst_rate, rate / LIMITS.curvature_rate_max(v.v))
                last[v.id] = (v.path, k)
            worst_over = max(worst_over, sim.ego.v - sim.ego.path.legal_at(sim.ego.s))
    assert worst_lateral <= 1.05 * LAT_ACCEL
    assert worst_rate <= 0.6
    assert worst_over <= 0.05


def test_a_pushed_ego_drifts_off_its_lane_and_each_drift_frame_is_labelled_with_the_return():
    """Recovery data (world.recovery): the push is a smooth lateral drift the raster sees, and a frame
    inside it is labelled with the driver's return to the lane centre, not with the drift."""
    from tiwm.world.recovery import Recovery
    from tiwm.world.synthetic import EGO_REAR_AXLE_TO_CENTER_M as C

    push = Recovery(lateral_m=1.0, heading_rad=0.05, speed_mps=0.0, start_s=0.0, drift_m=20.0, return_m=20.0)
    plain_map, plain = generate(seed=11, count=14, rate_hz=2, recovery=False)
    pushed_map, pushed = generate(seed=11, count=14, rate_hz=2, recovery=push)
    assert encode(plain_map.to_message()) == encode(pushed_map.to_message())  # the same world, only the ego moved
    assert encode(plain[0].scene) == encode(pushed[0].scene)  # pushed just after the first frame

    sim = Simulator(seed=11)
    for _ in range(100):
        sim.step()
    sim.displace(push)
    path, lateral, heading_error = sim.ego.path, [], []
    while sim.drift_s() < push.drift_m + push.return_m + 1.0 and sim.t < 60.0:
        cx, cy, yaw = sim.pose_of(sim.ego)
        lateral.append(path.project(cx, cy, sim.ego.s)[1])
        heading_error.append(yaw - path.at(sim.ego.s)[2])
        sim.step()
    # out to the push on one side (its heading error there carries it a little further), then back
    assert 1.0 <= max(lateral) < 1.25 and min(lateral) > -0.05
    assert abs(lateral[-1]) < 0.01 and max(np.abs(heading_error)) < 0.15
    assert np.abs(np.diff(lateral)).max() < 0.06  # a drift, not a jump (20 Hz)

    s_start = path.project(*_centre(plain[0].scene.ego))[0]
    labels_checked = 0
    for sample in pushed:
        ego = sample.scene.ego
        s_now, offset_now = path.project(ego.x, ego.y)  # the rear axle's, as the future's points are
        if not (
            0.0 < path.project(*_centre(ego))[0] - s_start < push.drift_m and offset_now > 0.2 and sample.future_valid
        ):
            continue  # only frames inside the drift get the return as their label
        c, s = math.cos(ego.yaw), math.sin(ego.yaw)
        world = [(ego.x + c * x - s * y, ego.y + s * x + c * y) for x, y in sample.future]
        offsets = [path.project(float(x), float(y), s_now)[1] for x, y in world]
        assert offsets[0] == pytest.approx(offset_now, abs=0.15)  # from here
        travelled = path.project(*world[-1], s_now)[0] - s_now
        assert abs(offsets[-1]) < 0.1 if travelled > push.return_m + 1.0 else offsets[-1] < max(offsets) - 0.05
        assert max(offsets) < max(lateral)  # it turns back before the drift would have
        arcs = [path.project(float(x), float(y), s_now)[0] + C for x, y in world]  # each point's box centre
        drift = [push.state(a - s_start)[0] - C * push.state(a - s_start)[1] for a in arcs]  # the drift's rear axle
        assert min(np.subtract(offsets, drift)) < -0.05
        labels_checked += 1
    assert labels_checked >= 2


def _centre(ego) -> tuple[float, float]:
    from tiwm.world.synthetic import box_centre

    return box_centre((ego.x, ego.y, ego.yaw))[:2]
