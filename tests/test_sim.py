"""The closed loop: the vehicle model and nuPlan's metrics on hand-computed cases, then tiwm-sim end
to end (the real runtime over a real CAN bus in private network namespaces)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("shapely")
pytest.importorskip("scipy")

from tiwm.sim import metrics as M  # noqa: E402
from tiwm.sim.geometry import MapGeometry  # noqa: E402
from tiwm.sim.vehicle import Target, Vehicle, VehicleParams  # noqa: E402
from tiwm.world.synthetic import SPEED_LIMIT_MPS, SPEED_LIMITS_MPS, Simulator  # noqa: E402


# --- the vehicle model ----------------------------------------------------------------------------------
def _drive(params: VehicleParams, targets, seconds: float, speed: float = 10.0, every: float = 0.1):
    """The vehicle from the origin heading +x, fed target(t) every `every` s; its state each 0.01 s."""
    v = Vehicle(params, 0.0, 0.0, 0.0, speed, 0.0)
    rows = []
    for k in range(int(round(seconds / 0.01))):
        t = k * 0.01
        if k % int(round(every / 0.01)) == 0:
            v.command(Target(t, *targets(t)))
        v.advance(t + 0.01)
        rows.append((v.t, *v.pose(), v.v, v.a, v.curvature))
    return np.array(rows)


def test_a_held_target_holds_speed_and_heading():
    rows = _drive(VehicleParams(), lambda t: (10.0, 0.0, 0.0), 5.0)
    assert np.allclose(rows[:, 4], 10.0) and np.allclose(rows[:, 2], 0.0) and np.allclose(rows[:, 3], 0.0)
    assert rows[-1, 1] == pytest.approx(50.0, abs=0.01)  # the box centre, 5 s at 10 m/s


def test_a_curvature_target_turns_a_circle_after_the_delay_and_the_lag():
    p = VehicleParams()
    rows = _drive(p, lambda t: (10.0, 0.0, 0.02), 8.0)
    before = rows[rows[:, 0] <= p.steer_delay_s - 0.01]
    assert np.allclose(before[:, 6], 0.0)  # dead time: nothing yet
    one_tau = rows[np.argmin(np.abs(rows[:, 0] - (p.steer_delay_s + p.steer_time_constant_s)))]
    assert 0.55 * 0.02 < one_tau[6] < 0.70 * 0.02  # first order: 63 % after one time constant
    assert rows[-1, 6] == pytest.approx(0.02, rel=1e-3)  # steady state: the bicycle's curvature
    yaw_rate = np.gradient(rows[-100:, 3], rows[-100:, 0])
    assert np.allclose(yaw_rate, 10.0 * 0.02, rtol=1e-3)  # yaw rate = v * curvature


def test_acceleration_follows_the_target_after_its_dead_time_and_saturates():
    p = VehicleParams()
    rows = _drive(p, lambda t: (10.0 + 2.0 * t, 2.0, 0.0), 3.0)
    assert np.allclose(rows[rows[:, 0] <= p.accel_delay_s - 0.01, 5], 0.0)
    assert rows[-1, 5] == pytest.approx(2.0, abs=0.05)
    hard = _drive(p, lambda t: (60.0, 20.0, 5.0), 3.0)
    assert hard[:, 5].max() <= p.accel_max_mps2 + 1e-9  # accelerator saturated
    assert hard[:, 6].max() <= math.tan(p.steer_max_rad) / p.wheelbase_m + 1e-9  # steering lock
    steer = np.arctan(hard[:, 6] * p.wheelbase_m)
    assert np.diff(steer).max() <= p.steer_rate_max_rad_s * 0.01 + 1e-9  # steering rate


def test_the_minimal_risk_manoeuvre_stops_within_its_bounds_and_holds_the_wheel():
    p = VehicleParams()
    v = Vehicle(p, 0.0, 0.0, 0.0, 12.0, 0.0)
    v.start_mrm()
    rows = []
    for k in range(1200):
        v.advance((k + 1) * 0.01)
        rows.append((v.t, *v.pose(), v.v, v.a))
    rows = np.array(rows)
    assert rows[-1, 4] == 0.0 and rows[:, 5].min() >= -p.mrm_decel_mps2 - 1e-9
    assert np.diff(rows[:, 5]).min() >= -p.mrm_jerk_mps3 * 0.01 - 1e-9  # the jerk bound
    assert np.abs(rows[:, 2]).max() == 0.0 and np.abs(rows[:, 3]).max() == 0.0  # straight on, as it was steered
    turning = Vehicle(p, 0.0, 0.0, 0.0, 8.0, 0.0)
    turning.delta = 0.05  # Autoware's emergency stop keeps the last steering: it follows no route
    turning.start_mrm()
    turning.advance(10.0)
    assert turning.v == 0.0 and turning.delta == 0.05 and turning.yaw > 0.1
    ramp = p.mrm_decel_mps2 / p.mrm_jerk_mps3  # the deceleration ramps in at the jerk bound, then holds
    v_ramped = 12.0 - p.mrm_decel_mps2 * ramp / 2
    expected = 12.0 * ramp - p.mrm_jerk_mps3 * ramp**3 / 6 + v_ramped**2 / (2 * p.mrm_decel_mps2)
    assert rows[-1, 1] == pytest.approx(expected, rel=0.01)  # 38.5 m


# --- one pose convention ------------------------------------------------------------------------------------
def test_the_raster_the_world_and_the_metrics_see_one_ego_box():
    """The rear axle is the pose everywhere: the box the raster draws about a scene's pose, the box the
    world moves (the one the other vehicles see) and the box the metrics score are one box."""
    from tiwm.io.bundle.spec import DEFAULT_PRESET, preset
    from tiwm.io.scene.raster import Rasterizer, ego_to_pixel
    from tiwm.sim.geometry import box_corners
    from tiwm.world.synthetic import EGO_LENGTH_M, EGO_WIDTH_M, world_to_ego

    sim = Simulator(seed=5)
    for _ in range(40):
        sim.step()
    scene = sim.observe(0, "ego")
    pose = (scene.ego.x, scene.ego.y, scene.ego.yaw)
    world_box = box_corners(*sim.pose_of(sim.ego), EGO_LENGTH_M, EGO_WIDTH_M)
    one = lambda v: np.array([v], float)  # noqa: E731
    track = M.EgoTrack(one(0), one(pose[0]), one(pose[1]), one(pose[2]), one(5), one(0), one(0), EGO_LENGTH_M,
                       EGO_WIDTH_M, VehicleParams().rear_axle_to_center_m)  # fmt: skip
    assert np.allclose(track.corners()[0], world_box, atol=1e-9)
    spec = preset(DEFAULT_PRESET)
    ego = next(i for i, c in enumerate(spec.raster.channels) if c.source == "ego")
    rows, cols = np.nonzero(Rasterizer(spec).rasterize(scene)[ego] > 0.5)
    drawn = np.array([[cols.min(), rows.min()], [cols.max(), rows.max()]], float) + [[-0.5], [0.5]]  # pixel edges
    pix = ego_to_pixel(world_to_ego(world_box, pose), spec.raster)
    box = np.array([pix.min(axis=0), pix.max(axis=0)])
    # nuPlan draws the ego on whole pixels (0.5 m here): within 1.5 of them, where 1.461 m is 2.9
    assert np.abs(drawn - box).max() <= 1.5
    # the vehicle model hands the world a rear axle: the world's box moves there, and the scene says so
    moved = (pose[0] + 3.0, pose[1] - 1.0, pose[2] + 0.1)
    sim.set_ego(*moved, 4.0)
    assert np.allclose(sim.ego_pose(), moved) and np.allclose(
        sim.pose_of(sim.ego)[:2], np.array(moved[:2]) + 1.461 * np.array([math.cos(moved[2]), math.sin(moved[2])])
    )


# --- the metrics, on a real synthetic map ------------------------------------------------------------------
@pytest.fixture(scope="module")
def lane():
    """A straight stretch of an inbound lane: (geometry, path, s0), 40 m before the stop line."""
    world = Simulator(seed=3).map
    world.speed_limits = (SPEED_LIMIT_MPS,) * 4  # one limit everywhere: these tests isolate each metric
    geo = MapGeometry(world)
    path = next(p for p in world.paths if np.ptp(p.heading[p.s < p.stop_s]) < 0.05)
    return geo, path, path.stop_s - 60.0


def _ego(path, s0: float, speeds: np.ndarray, lateral: float = 0.0, dt: float = 0.1) -> M.EgoTrack:
    s = s0 + np.concatenate([[0.0], np.cumsum(speeds[:-1] * dt)])
    pts = np.array([path.at(x) for x in s])
    yaw = pts[:, 2]
    x, y = pts[:, 0] - np.sin(yaw) * lateral, pts[:, 1] + np.cos(yaw) * lateral
    a = np.gradient(speeds, dt)
    return M.EgoTrack(np.arange(len(s)) * dt, x, y, yaw, speeds, a, np.zeros_like(a), 5.176, 2.297, 1.461)


def _agent(path, s: float, speed: float, aid: int = 7, vru: bool = False) -> M.Agents:
    x, y, yaw = path.at(s)
    one = lambda v: np.array([v], float)  # noqa: E731
    return M.Agents(np.array([aid]), np.array([vru]), one(x), one(y), one(yaw), one(4.5), one(2.0), one(speed))


def test_hitting_a_standing_vehicle_ahead_is_at_fault(lane):
    geo, path, s0 = lane
    ego = _ego(path, s0, np.full(30, 5.0))
    agents = [_agent(path, s0 + 12.0, 0.0) for _ in range(30)]  # 12 m ahead: met after about 1.5 s
    found = M.collisions(ego, agents, np.ones(30, bool))
    assert [(c.kind, c.at_fault) for c in found] == [("stopped_track", True)]  # counted once
    assert M.at_fault_collision_score(found) == 0.0


def test_being_hit_from_behind_while_standing_is_not_at_fault(lane):
    geo, path, s0 = lane
    ego = _ego(path, s0, np.zeros(30))
    agents = [_agent(path, s0 - 12.0 + 0.5 * k, 5.0) for k in range(30)]  # closing from behind
    found = M.collisions(ego, agents, np.ones(30, bool))
    assert [(c.kind, c.at_fault) for c in found] == [("stopped_ego", False)]
    assert M.at_fault_collision_score(found) == 1.0


def test_a_moving_ego_rear_ended_by_a_faster_car_is_not_at_fault(lane):
    geo, path, s0 = lane
    ego = _ego(path, s0, np.full(30, 3.0))
    agents = [_agent(path, s0 - 10.0 + 0.8 * k, 8.0) for k in range(30)]
    found = M.collisions(ego, agents, np.ones(30, bool))
    assert [(c.kind, c.at_fault) for c in found] == [("active_rear", False)]


def test_leaving_the_drivable_area_by_more_than_the_tolerance(lane):
    geo, path, s0 = lane
    inside = _ego(path, s0, np.full(20, 5.0))
    assert M.drivable_area_compliance(geo, inside, M.driven_route(geo, inside))[0] == 1.0
    # the road is 4 lanes (14 m) wide and no lane centre is more than 5.25 m from its middle
    far = _ego(path, s0, np.full(20, 5.0), lateral=15.0)
    score, worst = M.drivable_area_compliance(geo, far, M.driven_route(geo, far))
    assert score == 0.0 and worst > 5.0
    edge = inside.length  # a corner just over the edge: the lane next door is still road; 2 lanes out is not
    grazing = _ego(path, s0, np.full(20, 5.0), lateral=_to_edge(geo, inside) + 0.1)
    assert M.drivable_area_compliance(geo, grazing, M.driven_route(geo, grazing))[0] == 1.0 and edge


def _to_edge(geo, ego) -> float:
    """How far left the ego can move before its left corners leave the drivable area (to 1 cm)."""
    from shapely.geometry import Point

    x, y, yaw = ego.x[0], ego.y[0], ego.yaw[0]
    for k in range(2000):
        d = k * 0.01
        cx = x - math.sin(yaw) * (d + ego.width / 2)
        cy = y + math.cos(yaw) * (d + ego.width / 2)
        if not geo.drivable.covers(Point(cx, cy)):
            return d
    return 20.0


def test_comfort_bounds_as_nuplan_sets_them(lane):
    geo, path, s0 = lane
    gentle = _ego(path, s0, np.linspace(8.0, 6.0, 100))  # -0.25 m/s^2
    assert M.comfortable(M.comfort(gentle))
    hard = _ego(path, s0, np.concatenate([np.full(40, 12.0), np.linspace(12.0, 0.0, 21)[1:], np.zeros(40)]))
    ranges = M.comfort(hard)  # -6 m/s^2 for two seconds: beyond -4.05
    assert not M.comfortable(ranges) and ranges["lon_acceleration"][0] < -4.05


def test_progress_ratio_and_its_thresholds():
    assert M.progress_ratio(10.0, 40.0) == 0.25
    assert M.progress_ratio(1.0, 1.5) == 1.0  # both under 2 m: the expert hardly moved either
    assert M.progress_ratio(-3.0, 40.0) == 0.0
    assert M.progress_ratio(60.0, 40.0) == 1.0


def test_no_progress_is_counted_off_the_route(lane):
    _, path, s0 = lane
    speeds = np.full(100, 8.0)
    on = M.progress_along(path, *_ego(path, s0, speeds).center())
    beside = M.progress_along(path, *_ego(path, s0, speeds, lateral=3.5).center())  # the next lane over
    assert on == pytest.approx(79.2, abs=0.5) and beside == 0.0  # nuPlan: none outside the route's roadblocks


def test_the_yaw_derivatives_take_nuplans_window_of_five():
    """extract_ego_yaw_rate passes no window on, so nuPlan differentiates the heading over 5 samples:
    a quarter turn in 1.5 s reaches 3.1 rad/s^2 there (over 15 samples it would read 1.8, under the
    1.93 bound)."""
    t = np.arange(200) * 0.1
    yaw = np.clip((t - 5.0) / 1.5, 0.0, 1.0)
    yaw = np.pi / 4 * (1 - np.cos(np.pi * yaw))
    z = np.zeros_like(t)
    track = M.EgoTrack(t, z, z, yaw, np.full_like(t, 5.0), z, z, 5.176, 2.297, 1.461)
    peak = M.comfort(track)["yaw_acceleration"][1]
    assert peak == pytest.approx(3.10, abs=0.02) and peak > M.COMFORT["yaw_acceleration"][1]


def test_speed_limit_compliance_integrates_the_overspeed(lane):
    geo, path, s0 = lane
    at = _ego(path, s0, np.full(101, SPEED_LIMIT_MPS))
    assert M.speed_limit_compliance(at, M.driven_route(geo, at)) == 1.0
    speeds = np.concatenate([np.full(51, SPEED_LIMIT_MPS + 2.23), np.full(50, SPEED_LIMIT_MPS)])
    half = _ego(path, s0 - 30.0, speeds)
    score = M.speed_limit_compliance(half, M.driven_route(geo, half))
    assert score == pytest.approx(1.0 - 51 * 0.1 * 2.23 / (2.23 * 10.0), abs=1e-6)  # 0.49


def test_speed_limits_differ_by_arm_and_a_planner_at_v3s_speed_breaks_the_lowest():
    """Arms have their own legal limits, down to 15 mph, so the speed a planner drives at can break
    one arm's and keep another's: v3 cruises at about 8.4 m/s whatever the arm says."""
    assert min(SPEED_LIMITS_MPS) < 8.4 < max(SPEED_LIMITS_MPS)
    world = Simulator(seed=3).map
    world.speed_limits = (min(SPEED_LIMITS_MPS), 13.41, 13.41, 13.41)
    geo = MapGeometry(world)
    scores = {}
    for arm in (0, 1):
        path = next(p for p in world.paths if p.lane_in[0] == arm and p.turn == "straight")
        ego = _ego(path, 20.0, np.full(51, 8.4))  # 5 s, 42 m of the inbound lane
        scores[arm] = M.speed_limit_compliance(ego, M.driven_route(geo, ego))
    assert scores[1] == 1.0
    assert scores[0] == pytest.approx(1.0 - (8.4 - 6.71) * 51 * 0.1 / (2.23 * 5.0), abs=1e-6)  # 0.23: 1.69 m/s over


def test_the_worlds_draw_every_limit_and_the_expert_keeps_the_lowest():
    """Each limit, 15 mph included, is drawn for some arm of the first worlds. On a 15 mph arm the
    expert (lawful) holds the limit; on the same world's 30 mph arm it goes on to its 9-12 m/s."""
    drawn = {limit for seed in range(12) for limit in Simulator(seed).map.speed_limits}
    assert drawn == set(SPEED_LIMITS_MPS)
    slowest, fastest = min(SPEED_LIMITS_MPS), max(SPEED_LIMITS_MPS)
    seed = next(s for s in range(12) if {slowest, fastest} <= set(Simulator(s).map.speed_limits))
    peaks = {}
    for limit in (slowest, fastest):
        sim = Simulator(seed)
        arm = sim.map.speed_limits.index(limit)
        sim.ego.path = next(p for p in sim.map.paths if p.lane_in == (arm, 0))
        sim.ego.s, sim.ego.v = 10.0, 6.0  # 140 m before the stop line, no one ahead in the first worlds
        speeds = []
        for _ in range(200):  # 10 s at 20 Hz, 70 m or so: short of the stop line
            sim.step()
            speeds.append(sim.ego.v)
        peaks[limit] = max(speeds)
    assert slowest - 0.5 < peaks[slowest] <= slowest + 0.05
    assert peaks[fastest] > slowest + 0.5


def test_driving_backwards_against_the_lane(lane):
    geo, path, s0 = lane
    backwards = _ego(path, s0, np.full(30, -3.5))  # 3.5 m back in each second
    score, worst = M.driving_direction_compliance(backwards, M.driven_route(geo, backwards))
    assert score == 0.5 and worst == pytest.approx(-3.5 * 1.0, abs=0.4)


def test_time_to_collision_with_a_standing_car_ahead(lane):
    geo, path, s0 = lane
    ego = _ego(path, s0, np.full(5, 10.0))
    close = [_agent(path, float(path.project(ego.x[i], ego.y[i], s0)[0]) + 12.0, 0.0) for i in range(5)]
    ttc = M.time_to_collision(ego, close, [], np.ones(5, bool), geo)
    assert ttc.max() <= 0.8  # 12 m minus the two half-lengths at 10 m/s
    far = [_agent(path, s0 + 200.0, 0.0) for _ in range(5)]
    assert np.isinf(M.time_to_collision(ego, far, [], np.ones(5, bool), geo)).all()


def test_the_score_is_the_multipliers_times_the_weighted_average(lane):
    geo, path, s0 = lane
    expert = _ego(path, s0, np.full(100, 8.0))
    same = M.score_scenario(geo, expert, [M.Agents(*[np.zeros(0)] * 8) for _ in range(100)], expert, path)
    assert same.score == 1.0 and all(v == 1.0 for v in same.metrics.values())
    slow = _ego(path, s0, np.full(100, 4.0))  # half the expert's progress
    got = M.score_scenario(geo, slow, [M.Agents(*[np.zeros(0)] * 8) for _ in range(100)], expert, path)
    ratio = got.metrics["ego_progress_along_expert_route"]
    assert ratio == pytest.approx(0.5, abs=0.02)
    assert got.score == pytest.approx((5 * ratio + 5 + 4 + 2) / 16)


def test_a_cached_expert_log_is_the_recorded_one(tmp_path):
    from tiwm.sim.scenario import ExpertLog, Scenario

    scenario = Scenario(6_000_001, duration_s=2.0)
    first = ExpertLog.cached(scenario, tmp_path)
    second = ExpertLog.cached(scenario, tmp_path)  # read back from the file the first call wrote
    assert len(list(tmp_path.glob("*.pickle"))) == 1
    assert np.array_equal(second.ego, first.ego) and second.ego_state == first.ego_state
    assert np.array_equal(second.ego, ExpertLog.record(scenario).ego) and second.agents == first.agents


# --- lockstep and paired comparisons ----------------------------------------------------------------------
def test_the_simulated_control_cycle_starts_at_capture_plus_latency_and_keeps_the_period():
    from tiwm.io.plan import Plan, Status
    from tiwm.sim.lockstep import SimulatedSender

    cruise = np.stack([np.arange(1, 81) * 0.1 * 8.0, np.zeros(80)], axis=1)  # 8 m/s straight on
    sender = SimulatedSender(fd=False, latency_s=0.05)
    assert sender.due(10.0) == []  # no plan yet
    sender.take(Plan(0, 7, 0, Status.OK, cruise, 0.1, 30.0), capture_s=2.0)
    assert sender.due(2.04) == []
    first = sender.due(2.05)
    assert [t.time_s for t in first] == [2.05] and first[0].speed == pytest.approx(8.0, abs=0.05)
    times = [t.time_s for t in sender.due(2.45)]
    assert times == pytest.approx([2.15, 2.25, 2.35, 2.45])  # the DBC's 100 ms cycle, on simulated time
    late = [t.time_s for t in sender.due(5.0)]
    assert late and max(late) <= 2.0 + sender.max_plan_age_s  # never a target from a plan past its hard age
    sender.take(Plan(1, 8, 0, Status.OK, cruise, 0.1, 30.0), capture_s=6.0)
    sender.take(Plan(2, 9, 0, Status.INVALID, cruise * 0.5, 0.1, 30.0), capture_s=6.1)
    kept = sender.due(6.8)  # last_valid, the runtime's default: the plan before keeps the car ...
    assert {t.status for t in kept} == {Status.OK} and kept[-1].speed == pytest.approx(8.0, abs=0.05)
    assert max(t.time_s for t in sender.due(8.0)) <= 6.0 + sender.max_plan_age_s  # ... for its validity only
    sender.withdraw()
    assert sender.due(9.0) == []
    from tiwm.runtime.invalid import DEFAULT_POLICY
    from tiwm.sim.lockstep import INVALID_POLICY

    assert INVALID_POLICY == DEFAULT_POLICY  # the mirror's default is the runtime's
    for policy, statuses in (("stop", set()), ("stop_plan", {Status.DEGRADED})):  # as tiwm-runtime's --invalid-plan
        mirror = SimulatedSender(fd=False, latency_s=0.05, invalid_policy=policy)
        mirror.take(Plan(0, 7, 0, Status.OK, cruise, 0.1, 30.0), capture_s=2.0)
        mirror.take(Plan(1, 8, 0, Status.INVALID, cruise, 0.1, 30.0), capture_s=2.1)
        after = [t for t in mirror.due(2.6) if t.time_s >= 2.15]
        assert {t.status for t in after} == statuses
        assert all(t.speed < 8.0 for t in after)  # a standstill's targets slow the car; a stop's are none
    slow = SimulatedSender(fd=False, latency_s=0.2)  # a latency longer than the 0.1 s between plans
    held = []
    for k in range(10):  # as the loop runs: a plan at each scene, the targets due by the next step
        slow.take(Plan(k, k, 0, Status.OK, cruise * (1 + k / 10), 0.1, 30.0), capture_s=k * 0.1)
        held += slow.due(k * 0.1 + 0.05)
    held += slow.due(1.15)
    assert [round(t.time_s, 3) for t in held] == pytest.approx([0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1])
    assert held[-1].speed > held[0].speed  # each plan took over at its own capture + latency


def _fake_run(root, planner: str, scores: dict[int, float], at_fault: int = 0) -> None:
    from tiwm.sim.scenario import Scenario

    for seed, score in scores.items():
        s = Scenario(seed, planner=planner)
        d = root / s.name
        d.mkdir(parents=True)
        collisions = [{"at_fault": True}] * at_fault
        (d / "result.json").write_text(
            json.dumps({"name": s.name, "scenario": s.to_dict(), "score": score, "collisions": collisions, "mrm": []})
        )


def test_a_paired_comparison_says_which_is_better_only_when_its_interval_excludes_zero(tmp_path):
    from tiwm.errors import TiwmError
    from tiwm.sim.compare import compare

    base = {seed: 0.3 + 0.01 * (seed % 7) for seed in range(20)}
    _fake_run(tmp_path / "a", "runtime", {k: v + 0.05 + 0.002 * (k % 3) for k, v in base.items()}, at_fault=1)
    _fake_run(tmp_path / "a", "stand_still", {k: v + (0.1 if k % 2 else -0.1) for k, v in base.items()})
    _fake_run(tmp_path / "b", "runtime", base)
    two_runs = compare(str(tmp_path / "a"), str(tmp_path / "b"))
    assert list(two_runs) == ["runtime classic NR"]  # stand_still is in A only: nothing to pair it with
    g = two_runs["runtime classic NR"]
    assert g["pairs"] == 20 and g["delta"] == pytest.approx(0.052, abs=1e-3) and g["a_better"] == 20
    assert 0 < g["delta_ci95"][0] <= g["delta"] <= g["delta_ci95"][1] and g["verdict"] == "A better"
    assert g["at_fault_collisions"] == [20, 0]
    mixed = compare(f"{tmp_path / 'a'}:stand_still classic NR", f"{tmp_path / 'b'}:runtime classic NR")
    g = next(iter(mixed.values()))
    assert g["pairs"] == 20 and g["a_better"] == g["b_better"] == 10 and g["delta_ci95"][0] < 0 < g["delta_ci95"][1]
    assert g["verdict"].startswith("no difference shown")
    with pytest.raises(TiwmError, match="has no configuration 'expert classic NR'; it has: runtime classic NR"):
        compare(str(tmp_path / "a"), f"{tmp_path / 'b'}:expert classic NR")
    with pytest.raises(TiwmError, match="no finished closed-loop runs"):
        compare(str(tmp_path / "a"), str(tmp_path / "nothing"))


def test_lockstep_repeats_bit_for_bit_and_a_killed_runtime_ends_in_the_minimal_risk_manoeuvre(int8_bundle, tmp_path):
    """The same scenario twice through the real runtime process and CAN bus gives the same history,
    element for element: the world waits for each plan and the targets come on simulated time."""
    from dataclasses import replace

    from tiwm.io.host.netns import namespace_unavailable
    from tiwm.sim.runner import run_one
    from tiwm.sim.scenario import held_out

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    bundle, _ = int8_bundle
    scenario = replace(held_out(1, duration_s=6.0)[0], reactive=True)
    runs = [run_one(scenario, bundle, tmp_path / f"run{i}", ("--engine=cpu",), tmp_path / "logs") for i in (1, 2)]
    for r in runs:
        assert "error" not in r, r.get("error")
        assert r["clock"] == {"kind": "lockstep", "latency_s": 0.0} and r["lockstep_misses"] == 0
        assert r["plans_received"] == r["planner"]["counters"]["planned"] > 40 and r["targets_followed"] > 80
    first, second = (np.load(tmp_path / f"run{i}" / "history.npz") for i in (1, 2))
    assert first.files == second.files
    for key in first.files:
        assert np.array_equal(first[key], second[key], equal_nan=True), key
    assert runs[0]["score"] == runs[1]["score"] and runs[0]["metrics"] == runs[1]["metrics"]

    killed = run_one(
        replace(scenario, fault="runtime_killed"), bundle, tmp_path / "k", ("--engine=cpu",), tmp_path / "logs"
    )
    assert killed["faults"] == ["killed"] and [m["why"] for m in killed["mrm"]] == ["no fresh target"]
    start = killed["mrm"][0]["start_s"]  # a dead runtime answers nothing: FRESH_S after its last target
    assert scenario.fault_at_s < start <= scenario.fault_at_s + 0.5 + 0.15 and killed["lockstep_misses"] == 0


def test_a_ray_cluster_gives_the_local_executors_results_in_lockstep(int8_bundle, tmp_path):
    """tiwm-sim --ray local (a 2-CPU cluster here) against the thread pool: the same three scenarios
    through the runtime and the expert, the same histories and scores."""
    pytest.importorskip("ray")
    from tiwm.io.host.netns import namespace_unavailable

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    bundle, _ = int8_bundle

    def tiwm_sim(out, *extra: str) -> dict[str, dict]:
        res = subprocess.run(
            [sys.executable, "-m", "tiwm.sim.runner", "--model", str(bundle), "--scenarios", "3", "--duration", "3"]
            + ["--planners", "runtime,expert", "--modes", "NR", "--runtime-arg=--engine=cpu", "--out", str(out)]
            + ["--quiet", *extra],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        return {r["name"]: r for r in json.loads((out / "results.json").read_text())}

    local, on_ray = tiwm_sim(tmp_path / "local"), tiwm_sim(tmp_path / "ray", "--ray", "local")
    assert sorted(local) == sorted(on_ray) and len(local) == 6
    for name, r in local.items():
        assert (r["score"], r["metrics"]) == (on_ray[name]["score"], on_ray[name]["metrics"]), name
        a, b = (np.load(d / name / "history.npz") for d in (tmp_path / "local", tmp_path / "ray"))
        assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.files), name
        if r["scenario"]["planner"] == "runtime":  # stopped by its SIGINT, though a Ray worker blocks it
            assert on_ray[name]["planner"]["rc"] == 0 and on_ray[name]["planner"]["latency_ms"]
    assert len(list((tmp_path / "ray" / "logs").glob("*.pickle"))) >= 3  # recorded as tasks


# --- tiwm-sim end to end ----------------------------------------------------------------------------------
def test_every_scenario_of_a_run_gets_the_same_engine(random_fp32_bundle):
    """auto may measure another engine fastest in each runtime process: the run settles it once."""
    from tiwm import engine as engines
    from tiwm.sim.runner import pin_engine

    assert pin_engine(random_fp32_bundle, ["--engine=cpu", "--fd"], None) == ["--engine=cpu", "--fd"]  # as asked
    earlier = {"runtime_args": ["--budget-ms=50", "--engine=openvino-native"]}
    assert pin_engine(random_fp32_bundle, ["--budget-ms=50"], earlier) == earlier["runtime_args"]  # as it ran
    pinned = pin_engine(random_fp32_bundle, ["--budget-ms=50"], None)
    names = [e.name for e in engines.candidates(engines.EngineConfig())]
    assert pinned[0] == "--budget-ms=50" and pinned[1].removeprefix("--engine=") in names and len(pinned) == 2


@pytest.mark.system
def test_runtime_args_reach_the_scenario_process_even_when_they_look_like_options(tmp_path):
    """tiwm-sim --runtime-arg=--budget-ms=50 once made every scenario process fail on its arguments."""
    from tiwm.sim.closed_loop import build_parser
    from tiwm.sim.runner import scenario_command
    from tiwm.sim.scenario import held_out

    cmd = scenario_command(held_out(1)[0], tmp_path / "b", tmp_path / "out", ("--budget-ms=50", "--fd"))
    parsed = build_parser().parse_args(cmd[3:])  # after python -m tiwm.sim.closed_loop
    assert parsed.runtime_arg == ["--budget-ms=50", "--fd"] and parsed.bundle == tmp_path / "b"


def test_tiwm_sim_scores_the_runtime_and_the_expert_and_the_vehicle_stops_when_the_runtime_dies(int8_bundle, tmp_path):
    """Three short held-out scenarios through the real runtime process and the real CAN path, each in
    its own namespace; the expert through the same loop; and each fault: the vehicle's minimal-risk
    manoeuvre is seen and counted, and the runtime's counters reconcile where it lived to the end."""
    from tiwm.io.host.netns import namespace_unavailable

    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    bundle, _ = int8_bundle
    out = tmp_path / "sim"

    def tiwm_sim(*extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "tiwm.sim.runner", "--model", str(bundle), "--scenarios", "3", "--duration", "8"]
            + ["--modes", "NR", "--faults", "1", "--clock", "wall", "--out", str(out), "--quiet", *extra],
            capture_output=True,
            text=True,
            timeout=900,
        )

    res = tiwm_sim("--planners", "runtime,expert")
    assert res.returncode == 0, res.stderr[-4000:] + res.stdout[-2000:]
    results = json.loads((out / "results.json").read_text())
    summary = json.loads((out / "summary.json").read_text())["configurations"]
    assert len(results) == 3 + 3 + 3 and all("error" not in r for r in results)
    for r in results:
        assert 0.0 <= r["score"] <= 1.0 and set(r["metrics"]) == set(M.MULTIPLIERS) | set(M.WEIGHTS)
        assert r["details"]["samples"] == 80 and (out / r["name"] / "run.mcap").stat().st_size > 10_000
        if not r["scenario"]["fault"]:
            assert r["receiver"]["errors"] == {} and r["targets_followed"] > 60
    runs = {r["name"]: r for r in results}
    for r in results:
        if r["scenario"]["planner"] == "runtime" and r["scenario"]["fault"] != "runtime_killed":
            assert r["planner"]["rc"] == 0 and r["planner"]["unreconciled"] == []
    assert summary["expert classic NR"]["score"] >= 0.9  # the loop itself costs the rule driver little
    killed = next(r for r in results if r["scenario"]["fault"] == "runtime_killed")
    assert killed["faults"] == ["killed"] and len(killed["mrm"]) == 1 and killed["mrm"][0]["end_s"] is None
    rows = np.load(out / killed["name"] / "history.npz")["rows"]
    after = rows[rows[:, 0] >= 3.0 + killed["mrm"][0]["start_s"]]
    assert after[-1, 4] < 0.05 or after[-1, 4] < after[0, 4]  # braking to a stop, never onwards
    assert after[:, 5].min() >= -VehicleParams().mrm_decel_mps2 - 1e-6 and after[:, 7].all()
    stall = next(r for r in results if r["scenario"]["fault"] == "scene_stall")
    assert stall["mrm"] and stall["mrm"][0]["why"] == "heartbeat STALE" and stall["runtime_states_s"].get("STALE")
    refusal = next(r for r in results if r["scenario"]["fault"] == "can_refusal")
    assert refusal["mrm"] and refusal["planner"]["counters"]["plans_failed"] > 0
    assert refusal["faults"] == ["route_removed", "route_back"] and runs

    # Resumed with one more planner: the nine runs are kept, only standing still's three run, the
    # expert logs are kept in logs/; another runtime argument refuses to resume.
    again = tiwm_sim("--planners", "runtime,expert,stand_still", "--resume")
    assert again.returncode == 0 and "12 runs of 3 scenarios from seed" in again.stdout and "9 kept" in again.stdout, (
        again.stderr[-3000:]
    )
    resumed = {r["name"]: r for r in json.loads((out / "results.json").read_text())}
    assert len(resumed) == 12 and all(resumed[name] == r for name, r in runs.items())
    assert sum(1 for r in resumed.values() if r["scenario"]["planner"] == "stand_still") == 3
    assert len(list((out / "logs").glob("*.pickle"))) >= 3
    refused = tiwm_sim("--planners", "runtime", "--resume", "--runtime-arg=--budget-ms=50")
    assert refused.returncode == 2 and "cannot resume" in refused.stderr


def test_the_sweep_spreads_over_stop_starts_and_approaches_alike():
    """held_out puts its stop starts first; a sweep over the first N would see only those."""
    import argparse

    from tiwm.sim.runner import SWEEP_LATENCIES_S, plan_scenarios
    from tiwm.sim.scenario import SEEDS_FROM

    args = argparse.Namespace(
        scenarios=8,
        seeds_from=SEEDS_FROM,
        duration=20.0,
        modes=["NR"],
        planners=["runtime"],
        fd="classic",
        sweep=4,
        faults=0,
    )
    every_log_valid = lambda fn, scenarios: [True for _ in scenarios]  # noqa: E731  # no world is simulated
    planned = plan_scenarios(args, map_fn=every_log_valid)
    for planner in ("runtime", "expert"):
        for latency in SWEEP_LATENCIES_S:
            swept = [s for s in planned if s.planner == planner and s.extra_latency_s == latency]
            assert [s.start for s in swept] == ["stop", "stop", "approach", "approach"]
        assert len([s for s in planned if s.planner == planner and s.slow_actuator]) == 4
