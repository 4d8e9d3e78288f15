"""The command gate: vehicle limits, the plan check, and the gate proven on every decoded frame."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from tiwm.io.can.protocol import Protocol
from tiwm.io.can.receiver import PlanReceiver
from tiwm.io.host.netns import namespace_unavailable, run_in_namespace
from tiwm.runtime.smoother import SpeedCap, profile, retime
from tiwm.safety.control import control_target
from tiwm.safety.gate import CHECK_GAP_CYCLES, ControlChecker, ControlCommand, command_gate, violations
from tiwm.safety.limits import LimitsError, load_limits
from tiwm.safety.plan_check import EgoMotion, Obstacle, PlanPose, Vehicle, check_plan
from tiwm.world.synthetic import generate

HERE = Path(__file__).parent
LIMITS = load_limits()
DEFAULTS_TOML = (Path(__file__).parents[1] / "safety" / "vehicle_limits.toml").read_text()


# --- the limits file ---------------------------------------------------------------------------------
def test_default_limits_are_the_documented_iso_anchors():
    lo = LIMITS.longitudinal
    assert lo.at(25.0) == (2.0, 3.5, 2.5)  # ISO 15622 above 20 m/s: openpilot's ACCEL_MAX / ACCEL_MIN
    assert lo.at(3.0) == (4.0, 5.0, 5.0)  # ISO 22179 below 5 m/s
    assert lo.at(12.5) == pytest.approx((3.0, 4.25, 3.75))  # linear between anchors
    assert (LIMITS.lateral.accel_max_mps2, LIMITS.lateral.jerk_max_mps3) == (3.0, 5.0)  # ISO 11270
    # the steering's lock and rate at walking pace (tan(0.61) / 2.8, 1.0 / 2.8), the lateral limits above it
    assert LIMITS.curvature_max(0.5) == pytest.approx(0.2496, abs=1e-4)
    assert LIMITS.curvature_max(20.0) == pytest.approx(3.0 / 400)
    assert LIMITS.curvature_rate_max(0.5) == pytest.approx(1.0 / 2.8)
    assert LIMITS.curvature_rate_max(20.0) == pytest.approx(5.0 / 400)
    assert len(LIMITS.short_hash) == 8 and LIMITS.short_hash == load_limits().short_hash


def test_docs_table_states_the_defaults_and_their_sources():
    doc = (Path(__file__).parents[1] / "docs" / "safety.md").read_text()
    for value in ("36.1", "4.0", "5.0", "2.0", "3.5", "2.5", "3.0", "2.8", "0.61", "1.0", "0.249", "0.357"):
        assert value in doc
    for source in ("ISO 15622", "ISO 22179", "ISO 11270"):
        assert source in doc and source in DEFAULTS_TOML


@pytest.mark.parametrize(
    "edit, message",
    [
        (("decel_max_mps2 = [5.0, 5.0, 3.5]", "decel_max_mps2 = [5.0, -1.0, 3.5]"), "$.longitudinal.decel_max_mps2[1]"),
        (("jerk_max_mps3 = [5.0, 5.0, 2.5]", "jerk_max_mps3 = [5.0, 2.5]"), "jerk_max_mps3 has 2 values for 3"),
        (("speed_mps = [0.0, 5.0, 20.0]", "speed_mps = [0.0, 20.0, 5.0]"), "strictly increasing"),
        (("version = 2", "version = 3"), "version 3; this build reads version 2"),
        (("version = 2", "version = 1"), "version 1's [curvature] limits now follow from [steering]"),
        (("angle_max_rad = 0.61", "angle_max_rad = 1.6"), "$.steering.angle_max_rad"),
        (("[speed]\n", "[speed]\nmin_mps = 1.0\n"), "unknown field `min_mps`"),
        (("max_mps = 36.1", 'max_mps = "fast"'), "$.speed.max_mps"),
        (("[lateral]", "[lateral"), "not valid TOML"),
    ],
)
def test_a_bad_limits_file_names_the_field(tmp_path, edit, message):
    path = tmp_path / "limits.toml"
    assert edit[0] in DEFAULTS_TOML
    path.write_text(DEFAULTS_TOML.replace(edit[0], edit[1], 1))
    with pytest.raises(LimitsError) as exc:
        load_limits(path)
    assert message in str(exc.value) and str(path) in str(exc.value)


def test_limits_also_read_json_and_refuse_other_files(tmp_path):
    path = tmp_path / "limits.json"
    path.write_text(json.dumps(LIMITS.to_dict()))
    assert load_limits(path) == LIMITS
    with pytest.raises(LimitsError, match="No such file"):
        load_limits(tmp_path / "missing.toml")
    with pytest.raises(LimitsError, match=".toml or .json"):
        load_limits(tmp_path / "limits.yaml")


# --- the plan check ------------------------------------------------------------------------------------
def test_the_simulators_own_futures_pass_the_plan_check():
    checked = 0
    for seed in range(2_000_000, 2_000_020):
        _, samples = generate(seed=seed, count=16, rate_hz=2.0)
        for s in samples:
            assert check_plan(np.asarray(s.future[:80], float), 0.1, LIMITS.plan_check) == [], (seed, s.scene.header)
            checked += 1
    assert checked == 320


def _drive(speeds: np.ndarray, dt: float = 0.1) -> np.ndarray:
    return np.stack([np.cumsum(speeds) * dt, np.zeros_like(speeds)], axis=1)


def test_the_plan_check_finds_each_kind_of_impossible_plan():
    pc = LIMITS.plan_check
    v = np.full(80, 15.0)
    stop_in_a_step = v.copy()
    stop_in_a_step[5:] = 0.0  # the plan: 15 m/s, then stopped within one 0.1 s step
    assert [x.check for x in check_plan(_drive(stop_in_a_step), 0.1, pc)] == ["decel", "jerk"]
    assert "speed" in [x.check for x in check_plan(_drive(np.full(80, 60.0)), 0.1, pc)]
    assert "range" in [x.check for x in check_plan(_drive(np.full(80, 500.0)), 0.1, pc)]
    back = _drive(np.full(80, 5.0))
    back[40:] = back[39] - (back[40:] - back[39])  # turns round at 4 s
    assert "heading_jump" in [x.check for x in check_plan(back, 0.1, pc)]
    t = np.arange(1, 81) * 0.1
    r = 15.0  # 10 m/s on a 15 m radius: 6.7 m/s^2 lateral is within 0.8 g; on 8 m it is not
    assert check_plan(np.stack([r * np.sin(10 * t / r), r * (1 - np.cos(10 * t / r))], 1), 0.1, pc) == []
    r = 8.0
    tight = check_plan(np.stack([r * np.sin(10 * t / r), r * (1 - np.cos(10 * t / r))], 1), 0.1, pc)
    assert [x.check for x in tight] == ["lateral_accel"]


def test_the_plan_check_compares_with_the_previous_plan_at_the_same_times():
    pc = LIMITS.plan_check
    straight = _drive(np.full(80, 10.0))
    p0 = PlanPose(0, 100.0, 50.0, math.pi / 2)  # heading north at (100, 50)
    p1 = PlanPose(10**8, 100.0, 51.0, math.pi / 2)  # 0.1 s later, 1 m on
    assert check_plan(straight, 0.1, pc, p1, (straight, p0)) == []
    halved = _drive(np.full(80, 5.0))  # plausible on its own, but 5 m short of the last plan after 1 s
    assert [str(x) for x in check_plan(halved, 0.1, pc, p1, (straight, p0))] == ["deviation 5 > 3"]


VEHICLE = Vehicle(2.8, 0.61, 4.049, 1.127, 2.297)


# the collision check on, over nuPlan's 3 s (the defaults leave it off: docs/safety.md)
WITH_COLLISION = msgspec.structs.replace(LIMITS.plan_check, collision_horizon_s=3.0)


def _checks(points, **kw) -> list[str]:
    return [x.check for x in check_plan(points, 0.1, WITH_COLLISION, vehicle=VEHICLE, **kw)]


def _speeds(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(np.vstack([[0.0, 0.0], points]), axis=0), axis=1) / 0.1


def test_the_velocity_smoother_drives_the_models_path_from_the_egos_speed():
    """As Autoware's velocity smoother: the model's path re-timed from the ego's measured speed within
    [smoother]. The issue's 8.45 m/s plan from a standing ego and from 5 m/s then passes every check; at
    the model's own speed it is the model's plan; a slower plan is met braking no harder than
    [longitudinal] allows; a stop too short for the ego's speed stays one the check refuses (the ego
    holds at the path's end); a plan that starts near the ego's speed, a standing plan's centimetres of
    noise included, is the model's own."""
    sm = LIMITS.smoother
    cruise = _drive(np.full(80, 8.45))
    for v in (0.0, 5.0):
        assert _checks(cruise, motion=EgoMotion(v)) == ["velocity_deviation"]
        out = retime(cruise, 0.1, v, LIMITS)
        speed = _speeds(out)
        assert abs(speed[0] - max(v, sm.engage_mps)) <= sm.accel_mps2 * 0.1 + 1e-9
        assert -1e-9 <= np.diff(speed).min() and np.diff(speed).max() <= sm.accel_mps2 * 0.1 + 1e-9
        assert np.allclose(out[:, 1], 0.0) and out[-1, 0] < cruise[-1, 0]  # the model's path, not past its end
        assert _checks(out, motion=EgoMotion(v)) == []
    assert np.allclose(retime(cruise, 0.1, 8.45, LIMITS), cruise, atol=1e-9)
    faster = retime(cruise, 0.1, 12.0, LIMITS)  # covers the path sooner: it goes on straight at the last speed
    braking = -np.diff(_speeds(faster)) / 0.1
    assert braking.max() <= LIMITS.longitudinal.at(8.45)[1] + 1e-6 and faster[-1, 0] > cruise[-1, 0]
    assert np.allclose(_speeds(faster)[-20:], 8.45)
    stop = _drive(np.concatenate([np.linspace(7.8, 0.0, 40), np.zeros(40)]))  # 2 m/s^2 to a stop at 16 m
    slowed = retime(stop, 0.1, 6.0, LIMITS)
    assert np.allclose(slowed[-1], stop[-1]) and _checks(slowed, motion=EgoMotion(6.0)) == []
    too_short = retime(stop, 0.1, 14.0, LIMITS)  # 24 m to stop at 4.1 m/s^2: the ego holds at 16 m
    assert np.allclose(too_short[-1], stop[-1]) and "decel" in _checks(too_short, motion=EgoMotion(14.0))
    rng = np.random.default_rng(0)
    jitter = rng.normal(0.0, 0.01, (80, 2))  # a standing plan: 1 cm of noise, about 0.14 m/s per step
    assert retime(jitter, 0.1, 0.0, LIMITS) is jitter  # within replan_deviation_mps: the model's own
    assert retime(cruise, 0.1, 8.45 - 0.9 * sm.replan_deviation_mps, LIMITS) is cruise


def test_the_velocity_smoother_keeps_the_plan_to_the_routes_speed_limits():
    """The limits a scene carries along its route, which the model never sees: v3's 8.45 m/s plan
    toward a 15 mph arm 20 m ahead slows to 6.71 m/s by then, no harder than [smoother] brakes, on the
    model's path; an ego already above a lower limit slows to it likewise; a plan under every limit is
    the model's own."""
    sm = LIMITS.smoother
    cruise = _drive(np.full(80, 8.45))
    ahead = SpeedCap(np.array([0.0, 20.0]), np.array([13.41, 6.71]))
    out = retime(cruise, 0.1, 8.45, LIMITS, ahead)
    speed, along = _speeds(out), np.linalg.norm(out, axis=1)
    assert speed[along > 20.0 + 8.45 * 0.1].max() <= 6.71 + 1e-6
    assert speed[:5].min() >= 8.45 - sm.decel_mps2 * 0.5 - 1e-6  # no slowing long before it
    assert (-np.diff(speed) / 0.1).max() <= sm.decel_mps2 + 1e-6
    assert np.allclose(out[:, 1], 0.0) and _checks(out, motion=EgoMotion(8.45)) == []
    inside = retime(cruise, 0.1, 8.45, LIMITS, SpeedCap(np.array([0.0]), np.array([6.71])))
    speed = _speeds(inside)
    assert (-np.diff(speed) / 0.1).max() <= sm.decel_mps2 + 1e-6 and np.allclose(speed[-30:], 6.71, atol=1e-6)
    assert retime(cruise, 0.1, 8.45, LIMITS, SpeedCap(np.array([0.0]), np.array([8.94]))) is cruise


def _profile_vertex_by_vertex(steps, wanted, speed, limits):
    """The smoother's profile as its definition reads, one vertex at a time: the oracle."""
    sm, want = limits.smoother, list(map(float, wanted))
    for i in range(len(steps) - 1, -1, -1):
        want[i] = min(want[i], math.sqrt(want[i + 1] ** 2 + 2.0 * sm.decel_mps2 * steps[i]))
    v = [sm.engage_mps if speed < sm.engage_mps <= want[0] else speed]
    for i, ds in enumerate(steps):
        floor = max(v[-1] ** 2 - 2.0 * limits.longitudinal.at(v[-1])[1] * ds, 0.0)
        v.append(min(max(want[i + 1], math.sqrt(floor)), math.sqrt(v[-1] ** 2 + 2.0 * sm.accel_mps2 * ds)))
    return np.array(v)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(0.0, 1.4),
    st.floats(0.0, 14.0),
    st.integers(0, 80),
    st.floats(0.0, 1.0),
    st.integers(0, 2**32 - 1),
)
@example(0.84, 14.0, 20, 0.0, 0)  # a stop at 16 m from 14 m/s: harder than planned, the floor binds
@example(0.0, 0.0, 80, 1.0, 0)  # standing
def test_the_smoothers_profile_is_its_vertex_by_vertex_definition(step, speed, slow_from, slow_share, seed):
    """The profile's passes, done at once on squared speeds, give the definition's speeds at every
    vertex: from the ego's speed or the engage speed, with every slowdown reachable, and a stop harder
    than planned (up to [longitudinal]) where the plan asks for one."""
    steps = np.abs(step + np.random.default_rng(seed).normal(0.0, 0.1 * step + 1e-3, 80))
    steps[slow_from:] *= slow_share
    wanted = np.concatenate([steps[:1], steps]) / 0.1
    expected = _profile_vertex_by_vertex(steps, wanted, speed, LIMITS)
    assert np.allclose(profile(steps, wanted, speed, LIMITS), expected, rtol=0.0, atol=1e-6)


def test_the_profile_brakes_harder_than_the_smoother_only_for_a_stop_that_asks():
    """The one case the running minimum cannot give: a plan that stops within less than the smoother's
    deceleration allows, which the ego brakes for up to [longitudinal] (the floor binds)."""
    sm = LIMITS.smoother
    steps = np.concatenate([np.full(20, 1.4), np.zeros(60)])  # 14 m/s, then standing at 28 m
    wanted = np.concatenate([steps[:1], steps]) / 0.1
    v = profile(steps, wanted, 14.0, LIMITS)
    assert np.allclose(v, _profile_vertex_by_vertex(steps, wanted, 14.0, LIMITS), atol=1e-9)
    drops = v[:-1] ** 2 - v[1:] ** 2
    assert (drops > 2.0 * sm.decel_mps2 * steps + 1e-6).any()


def test_autoware_validator_checks_find_what_a_controller_cannot_follow():
    """The issue's plans: 8.45 m/s from a standing ego; a reversal; a turn past the lock; a plan into a
    standing car; a plan that stops shorter than the validator's 3 m/s^2 from the ego's speed."""
    cruise = _drive(np.full(80, 8.45))
    assert _checks(cruise, motion=EgoMotion(8.4)) == []
    assert _checks(cruise, motion=EgoMotion(0.0)) == ["velocity_deviation"]  # 0 to 8.45 m/s in 0.1 s
    back = _drive(np.full(80, 3.0))
    back[40:] = back[39] - (back[40:] - back[39])  # 3 m/s, then back the way it came
    assert "relative_angle" in _checks(back, motion=EgoMotion(3.0))
    t = np.arange(1, 81) * 0.1
    r = 3.0  # 1 m/s on a 3 m radius: gentle, but tighter than the 4 m lock
    circle = np.stack([r * np.sin(t / r), r * (1 - np.cos(t / r))], axis=1)
    assert "steering" in _checks(circle) and "curvature" not in _checks(circle)
    r = 20.0  # the same on 20 m: within the lock
    assert _checks(np.stack([r * np.sin(t / r), r * (1 - np.cos(t / r))], axis=1)) == []
    sideways = cruise + [0.0, 2.5]  # the plan starts 2.5 m to the ego's left
    assert "distance_deviation" in _checks(sideways, motion=EgoMotion(8.45))
    gap = cruise.copy()
    gap[40:] += [6.0, 0.0]  # a 6 m jump between two points
    assert "interval" in _checks(gap)
    halt = _drive(np.concatenate([np.full(3, 12.0), np.zeros(77)]))  # stops in 3.6 m from 12 m/s
    assert "forward_length" in _checks(halt, motion=EgoMotion(12.0))
    ego = PlanPose(0, 50.0, 20.0, math.pi / 2)  # heading north
    ahead = Obstacle(50.0, 20.0 + 20.0, math.pi / 2, 4.5, 1.9, 0.0, 0.0)  # a car standing 20 m ahead
    assert _checks(cruise, pose=ego, obstacles=[ahead]) == ["collision"]
    away = Obstacle(50.0, 20.0 + 20.0, math.pi / 2, 4.5, 1.9, 0.0, 10.0)  # the same car pulling away faster
    beside = Obstacle(50.0 + 3.5, 20.0 + 20.0, math.pi / 2, 4.5, 1.9, 0.0, 0.0)  # standing in the next lane
    late = Obstacle(50.0, 20.0 + 40.0, math.pi / 2, 4.5, 1.9, 0.0, 0.0)  # met after 4.1 s: past the horizon
    assert _checks(cruise, pose=ego, obstacles=[away, beside, late]) == []
    hit = check_plan(cruise, 0.1, WITH_COLLISION, pose=ego, vehicle=VEHICLE, obstacles=[ahead])[0]
    assert check_plan(cruise, 0.1, LIMITS.plan_check, pose=ego, vehicle=VEHICLE, obstacles=[ahead]) == []  # off
    # the ego's front, 4.049 m ahead of its rear axle, meets the car's rear (17.75 m) after 1.62 s
    assert str(hit) == "collision at 1.7 s"


def test_the_simulators_own_futures_pass_the_validator_checks_from_the_egos_speed():
    """The world's own drives, from the ego's true speed, among the scene's agents: none fails."""
    from tiwm.world.synthetic import generate

    failed, checked = {}, 0
    for seed in range(2_000_000, 2_000_010):
        _, samples = generate(seed=seed, count=16, rate_hz=2.0)
        for a, b in zip(samples, samples[1:]):
            e0, e1 = a.scene.ego, b.scene.ego
            speed = math.hypot(e1.x - e0.x, e1.y - e0.y) / 0.5  # the ego's mean speed over the next 0.5 s
            pose = PlanPose(a.scene.header.capture_time_ns, e0.x, e0.y, e0.yaw)
            obstacles = [Obstacle(g.x, g.y, g.yaw, g.length, g.width, g.vx, g.vy) for g in a.scene.agents]
            for name in _checks(np.asarray(a.future, float), motion=EgoMotion(speed), pose=pose, obstacles=obstacles):
                failed[name] = failed.get(name, 0) + 1
            checked += 1
    assert checked == 150
    assert failed == {}, failed


# --- the gate, frame by frame ------------------------------------------------------------------------
def _gates():
    return {fd: (Protocol(fd), command_gate(Protocol(fd), LIMITS)) for fd in (False, True)}


_value = st.one_of(st.floats(-1e4, 1e4), st.sampled_from([0.0, -75.0, 75.0, 1e9, -1e9, math.nan, math.inf]))
_target = st.tuples(
    _value, _value, st.one_of(st.floats(-5, 5), st.sampled_from([0.0, 1e3, -1e3, math.nan])), st.floats(0.0, 0.35)
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_target, min_size=1, max_size=60))
@example(  # found by hypothesis: a rate window narrower than one speed step, between two grid points
    [(0.0, 0.0, 0.0, 0.0), (37.0, 0.0, -1.0, 0.3125), (0.0, 0.0, 0.0, 0.01171875)]
    + [(0.0, 0.0, -1000.0, 0.076171875), (0.0, 0.0, 0.0, 0.013671875)]
)
def test_every_decoded_control_target_respects_the_limits_and_rates(targets):
    """Arbitrary and adversarial targets through the gate, the packer and a receiver, both sets:
    each decoded frame lies within the limits and each step within the rate limits."""
    for fd, (proto, gate) in _gates().items():
        rx, checker, now, clamped = PlanReceiver(fd), ControlChecker(LIMITS, gate.cycle_s), 100.0, 0
        for speed, accel, curvature, dt in targets:
            now += dt
            cmd = gate.command(speed, accel, curvature, now)
            frame = proto.seal(
                proto.pack_control(1, "OK", cmd.speed, cmd.accel, cmd.curvature, 200.0, clamped=bool(cmd.clamped))
            )
            ((kind, got),) = rx.feed(frame.arbitration_id, frame.data)
            assert kind == "control"
            assert got["TARGET_SPEED"] == pytest.approx(cmd.speed, abs=1e-9)
            assert got["TARGET_CURVATURE"] == pytest.approx(cmd.curvature, abs=1e-9)
            assert checker.feed(got["TARGET_SPEED"], got["TARGET_ACCEL"], got["TARGET_CURVATURE"], now) == []
            assert not any(k.endswith("rate_infeasible") for k in cmd.clamped)
            clamped += got["CLAMPED"]
        assert clamped == gate.commands_clamped and checker.checked == len(targets)


def test_a_step_in_the_plan_becomes_a_ramp():
    """The issue's plan: 15 m/s, stopped within one step. The sampler asks for about -29 m/s^2 (the
    old central differences asked for -75); through the gate the speed falls at the deceleration
    limit and the acceleration ramps at the jerk limit."""
    v = np.full(80, 15.0)
    v[5:] = 0.0
    pts = _drive(v)
    asked = [control_target(pts, 0.1, 0.2 + 0.1 * k) for k in range(8)]
    assert min(a for _, a, _ in asked) < -25
    proto, gate = _gates()[False]
    cmds = [gate.command(*control_target(pts, 0.1, 0.2), 0.0)]
    for k in range(1, 8):
        cmds.append(gate.command(*asked[k], 0.1 * k))
    for a, b in zip(cmds, cmds[1:]):
        assert a.speed - b.speed <= LIMITS.longitudinal.at(a.speed)[1] * 0.1 + 1e-9
        assert abs(b.accel - a.accel) <= LIMITS.longitudinal.at(b.speed)[2] * 0.1 + 1e-9
    assert all(c.accel >= -LIMITS.longitudinal.at(c.speed)[1] - 1e-9 for c in cmds)
    assert cmds[-1].speed > 10.0 and all(c.clamped for c in cmds[2:])
    assert gate.clamps["speed"] >= 5 and gate.clamps["accel"] >= 2


def test_the_gate_starts_afresh_only_after_a_gap_and_the_checker_agrees():
    _, gate = _gates()[False]
    first = gate.command(20.0, 0.0, 0.0, 0.0)
    assert first.speed == 20.0 and first.clamped == ()
    assert gate.command(0.0, 0.0, 0.0, 0.1).speed == pytest.approx(20.0 - 3.5 * 0.1)  # rate-limited
    later = gate.command(0.0, 0.0, 0.0, 0.1 + 0.3)  # 3 cycles without a target: no predecessor
    assert later.speed == 0.0
    checker = ControlChecker(LIMITS, 0.1)
    assert checker.feed(20.0, 0.0, 0.0, 0.0) == [] and checker.feed(0.0, 0.0, 0.0, 0.1) == ["speed_rate"]
    assert checker.feed(20.0, 0.0, 0.0, 0.1 + CHECK_GAP_CYCLES * 0.1 + 0.01) == []  # across a gap: limits only
    assert violations(None, ControlCommand(40.0, -9.0, 0.5), LIMITS, 0.1, None) == ["speed", "accel", "curvature"]


def test_curvature_keeps_up_with_speed():
    """Full lock at walking pace, then a request to speed up: the gate raises the speed only as fast
    as the curvature may come down to what the new speed allows."""
    _, gate = _gates()[False]
    now, cmd = 0.0, gate.command(2.0, 0.0, 0.2, 0.0)
    for _ in range(40):
        now += 0.1
        prev, cmd = cmd, gate.command(30.0, 4.0, 0.2, now)
        assert abs(cmd.curvature) <= LIMITS.curvature_max(cmd.speed) + 1e-9
        assert abs(cmd.curvature - prev.curvature) <= LIMITS.curvature_rate_max(cmd.speed) * 0.1 + 1e-9
    assert cmd.speed > 8.0 and "curvature" in cmd.clamped


# --- the real runtime on a random-init bundle -------------------------------------------------------------
@pytest.mark.parametrize("policy", ["last_valid", "stop_plan"])
def test_random_init_runtime_never_puts_a_target_beyond_the_limits_on_can(random_fp32_bundle, tmp_path, policy):
    """tiwm-runtime on random weights over the synthetic stream; tiwm-canmon, a separate process,
    decodes every control frame off udp_multicast and checks it against the same limits. The runtime
    runs on ONNX Runtime's CPU EP here (forced), so that the engine's fallback path is a system test too.
    Every plan is INVALID: by default (last_valid, no valid plan ever came) no control target goes out
    at all; with stop_plan every target is a standstill's, DEGRADED, which the gate brings to 0."""
    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    args = f"--engine cpu --invalid-plan {policy}"
    res = run_in_namespace(
        f"{sys.executable} {HERE}/drivers/gate_driver.py {random_fp32_bundle} {tmp_path} 60 {args}", timeout=300
    )
    assert res.returncode == 0, res.stderr[-4000:]
    out = json.loads((tmp_path / "gate.json").read_text())
    events = out["canmon"]["events"]
    summary = events[-1]
    controls = [e for e in events if e["event"] == "control"]
    plans = [e for e in events if e["event"] == "plan"]
    assert summary["errors"] == {} and summary["limit_checks"] == len(controls)
    assert summary["limit_violations"] == {}
    # random weights plan the impossible: every plan goes out flagged INVALID
    assert plans and all(p["status"] == "INVALID" for p in plans)
    if policy == "last_valid":
        assert controls == []  # no target from an INVALID plan: the car's own manoeuvre takes over
    else:
        checker = ControlChecker(LIMITS, 0.1)
        for c in controls:  # and once more here, from the decoded values
            assert checker.feed(c["TARGET_SPEED"], c["TARGET_ACCEL"], c["TARGET_CURVATURE"], c["timestamp"]) == []
        assert len(controls) >= 20 and all(c["STATUS"] == 2 for c in controls)  # DEGRADED: the standstill's
        assert all(c["TARGET_SPEED"] <= 1e-6 and c["TARGET_ACCEL"] <= 1e-6 for c in controls)
    stats = out["runtime_stats"]
    assert stats["counters"]["plans_invalid"] == stats["counters"]["planned"] > 0
    assert out["runtime"]["rc"] == 0
    config = [e for e in events if e["event"] == "heartbeat" and e["message"] == "TIWM_HEARTBEAT_CONFIG"]
    assert config and {e["ENGINE"] for e in config} == {0}  # CPU, as the DBC's value table names it
    assert "engine cpu (asked for" in out["runtime"]["stdout"]
