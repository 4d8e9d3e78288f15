"""The loop's logic with plain in-memory fakes: no Zenoh session, no ONNX Runtime, no CAN bus.

(The system tests run the same Runtime with the real parts.)
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tiwm.io.bundle.spec import preset
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.plan import State, Status
from tiwm.io.scene.schema import encode, points_from_bytes, speeds_to_bytes
from tiwm.io.zenoh import messages as plan_msg
from tiwm.runtime.loop import (
    BUDGET_AROUND_TICK_MS,
    BUDGET_TICK_FACTOR,
    TICK_PROBE_RUNS,
    Runtime,
    RuntimeConfig,
    TickProbe,
    budget,
)
from tiwm.runtime.sender import SEND_WITHIN_S, SenderStats
from tiwm.safety.gate import command_gate
from tiwm.safety.limits import load_limits
from tiwm.world.synthetic import iter_scenes


class FakeModel:
    name, precision = "cpu", "FP32"

    def __init__(self, trajectory: np.ndarray):
        self.spec = preset("tiwm")
        self.bundle = type("B", (), {"short_hash": "0badcafe"})()
        self.trajectory = trajectory
        self.warm_ups: list[tuple[int, float]] = []  # (runs, idle_s) of each warm_up call

    def encode(self, bev):
        return np.full((self.spec.tokens.count, self.spec.tokens.dim), float(bev.mean()), np.float32)

    def plan(self, tokens):
        return self.trajectory

    export_tick_ms = 12.5
    tick_ms = 20.0  # what each warm run reports

    def warm_up(self, runs, stop=None, idle_s=0.0):
        self.warm_ups.append((runs, idle_s))
        return [self.tick_ms] * runs

    def describe(self):
        return "fake model"


class FakeScenes:
    def __init__(self):
        self.received = self.dropped = 0
        self.preferred = None

    def pending(self):
        return 0

    def prefer(self, source):
        self.preferred = source

    def counts(self):
        return {}


class FakeSender:
    def __init__(self):
        self.stats, self.gate = SenderStats(), command_gate(Protocol(False), load_limits())
        self.plans, self.withdrawn, self.last_control = [], 0, {}

    def send(self, plan, frames, ready, age_at_ready_s=0.0, targets="plan", target_plan=None, within_s=SEND_WITHIN_S):
        self.plans.append((plan, frames))  # handed at once: it keeps them

    def withdraw(self):
        self.withdrawn += 1


class FakePublish:
    def __init__(self):
        self.plans, self.statuses = [], []

    def plan(self, message, ego):
        self.plans.append(plan_msg.decode_plan(plan_msg.encode(message)))  # as it goes on the wire

    def status(self, message):
        self.statuses.append(plan_msg.decode_status(plan_msg.encode(message)))


class FakeMaps:
    def __init__(self, world):
        self.map = world.to_message()
        self.fetches = 0

    def get(self, key, wait=False):
        return self.map if key == (self.map.map_id, self.map.map_version) else None


def _rig(trajectory: np.ndarray, **config):
    # an empty town: the fake model's plan runs straight whatever the road, and would meet its agents
    world, gen = iter_scenes(seed=2, rate_hz=10, vehicles=0, pedestrians=0, base_time_ns=time.time_ns())
    scenes, sender, publish, heartbeat = FakeScenes(), FakeSender(), FakePublish(), Heartbeat()
    rt = Runtime(
        FakeModel(trajectory),
        sender,
        Protocol(False),
        RuntimeConfig(vehicle="ego", budget_ms=1e6, freeze_gc=False, **config),  # lateness has tests of its own
        scenes=scenes,
        publish=publish,
        maps=FakeMaps(world),
        heartbeat=heartbeat,
        log=lambda m: None,
    )
    rt.warm_up()

    def feed(n: int, source: str | None = "A", payload: bytes | None = None):
        for _ in range(n):
            scenes.received += 1
            data = payload if payload is not None else encode(next(gen))
            rt.tick(data, time.monotonic_ns(), time.time_ns(), source)

    return rt, sender, publish, heartbeat, feed


def _straight(speed: float) -> np.ndarray:
    t = np.arange(1, 81) * 0.1
    return np.stack([speed * t, np.zeros_like(t)], axis=1).astype(np.float32)


def _accounted(rt) -> int:
    c = rt.counters
    return c.planned + sum(c.rejected.values()) + sum(c.unplanned.values())


def test_warms_up_then_plans_every_scene_once():
    rt, sender, publish, heartbeat, feed = _rig(_straight(5.0))
    feed(30)
    assert rt.counters.unplanned == {"warming": 15} and rt.counters.planned == 15
    assert [p.status for p, _ in sender.plans] == [Status.OK] * 15 and len(sender.plans[0][1]) == 83
    assert [m.scene_seq for m in publish.plans] == list(range(15, 30)) and publish.plans[0].status == "OK"
    assert rt.state == State.ACTIVE and heartbeat.state == State.ACTIVE and _accounted(rt) == 30
    rt._update_heartbeat()
    assert heartbeat.received == 30 and heartbeat.limits_hash == load_limits().short_hash


def test_a_plan_that_fails_the_plan_check_goes_out_flagged_invalid():
    # 60 m/s, 480 m in 8 s: beyond the plan check's 45, 300; the model's own timing (no smoother)
    rt, sender, publish, _, feed = _rig(_straight(60.0), velocity_smoother=False)
    feed(20)
    assert [p.status for p, _ in sender.plans] == [Status.INVALID] * 5 and rt.counters.invalid == 5
    # and the validator's: 6 m between points, and (the ego's speed from its last two poses, the first
    # plan's included) a start 54 m/s faster than the ego, 5.4 m ahead of where its speed takes it
    want = {"range": 5, "speed": 5, "interval": 5, "velocity_deviation": 5, "longitudinal_deviation": 5}
    assert rt.counters.plan_check == want and rt.state == State.DEGRADED
    assert publish.plans[0].failed_checks[:3] == ["range 480 > 300", "speed 60 > 45", "interval 6 > 5"]
    assert publish.plans[1].failed_checks[3:] == ["velocity_deviation 54.3 > 3", "longitudinal_deviation 5.43 > 1"]


def test_the_velocity_smoother_starts_each_plan_at_the_egos_speed():
    """The same 60 m/s model, smoothed (the default): the ego's speed from its last two poses (the
    warm-up's scenes count, so the first plan has it too) starts each plan, which then accelerates at
    [smoother]'s limit along the model's path."""
    rt, sender, publish, _, feed = _rig(_straight(60.0))
    feed(20)
    assert [p.status for p, _ in sender.plans] == [Status.OK] * 5 and rt.counters.plan_check == {}
    accel = load_limits().smoother.accel_mps2
    for plan, _ in sender.plans:
        pts = np.asarray(plan.points, np.float64)
        step = np.linalg.norm(np.diff(np.vstack([[0.0, 0.0], pts]), axis=0), axis=1) / 0.1
        assert 5.0 < step[0] < 12.0 and np.diff(step).max() <= accel * 0.1 + 0.02  # the world's ego speed, then 1 m/s^2


def test_the_routes_speed_limits_cap_every_plan_and_their_absence_leaves_the_models_speed():
    """A 15 mph limit along the scene's route holds v3's 8.45 m/s plan to 6.71 m/s once reached (at
    [smoother]'s deceleration from the ego's speed); scenes without limits keep the model's speed, and
    so does --speed-limits off."""
    top = {}
    for limit, ignored in ((6.71, False), (None, False), (6.71, True)):
        rt, sender, _, _, _ = _rig(_straight(8.45), speed_limits=not ignored)
        _, gen = iter_scenes(seed=2, rate_hz=10, vehicles=0, pedestrians=0, base_time_ns=time.time_ns())
        for _ in range(20):
            scene = next(gen)
            n = len(points_from_bytes(scene.route))
            scene.route_speed_limits = None if limit is None else speeds_to_bytes(np.full(n, limit))
            rt.tick(encode(scene), time.monotonic_ns(), time.time_ns(), "A")
        assert [p.status for p, _ in sender.plans] == [Status.OK] * 5
        steps = [
            np.linalg.norm(np.diff(np.asarray(p.points, np.float64), axis=0), axis=1) / 0.1 for p, _ in sender.plans
        ]
        top[limit, ignored] = max(float(step[40:].max()) for step in steps)  # the last 4 s: the limit long reached
    assert top[6.71, False] <= 6.71 + 0.01 and top[None, False] > 8.4 and top[6.71, True] > 8.4


def test_a_nan_plan_is_a_fault_and_withdraws_the_control_target():
    rt, sender, _, heartbeat, feed = _rig(np.full((80, 2), np.nan, np.float32))
    feed(20)
    assert sender.plans == [] and rt.counters.unplanned == {"warming": 15, "invalid_plan": 5}
    assert rt.state == State.FAULT and heartbeat.state == State.FAULT and sender.withdrawn >= 1


def test_another_source_is_rejected_undecoded_while_ours_is_alive():
    rt, sender, _, _, feed = _rig(_straight(5.0))
    feed(20)
    feed(3, source="B", payload=b"not even msgpack")  # undecoded: foreign, not a decode error
    feed(2)
    assert rt.counters.rejected == {"foreign_source": 3} and rt.counters.planned == 7
    assert rt.stream.conflicts(time.monotonic()) == ["B"] and rt.state == State.DEGRADED
    assert [p.status for p, _ in sender.plans][-2:] == [Status.DEGRADED] * 2 and _accounted(rt) == 25


@pytest.mark.parametrize("status", list(Status))
def test_every_status_has_its_number_in_the_dbc(status):
    assert Protocol(False).codes["STATUS"][status] == Protocol(True).codes["STATUS"][status]


def test_the_budget_follows_from_the_warm_tick_unless_given():
    tick = TickProbe.of([16.0] * 19 + [30.0])
    assert tick.runs == 20 and tick.p50_ms == 16.0 and 16.0 < tick.p99_ms <= 30.0
    auto, line = budget(None, tick, 12.5)
    assert auto == np.ceil(BUDGET_TICK_FACTOR * tick.p50_ms + BUDGET_AROUND_TICK_MS) and line.startswith(
        f"budget {auto:g} ms (auto"
    )
    assert "the export measured 12.5 ms p50" in line and "WARNING" not in line
    assert (
        budget(100.0, tick, None) == (100.0, budget(100.0, tick, None)[1])
        and "WARNING" not in budget(100.0, tick, None)[1]
    )
    given, warning = budget(15.0, tick, None)  # below the measured p99: kept, and said once
    assert given == 15.0 and warning.startswith("WARNING: --budget-ms 15 is below the warm tick")
    assert budget(None, TickProbe.of([]), None)[0] == float("inf")  # stopped before a tick was timed


@pytest.mark.parametrize("asked, warnings", [(None, 0), (5.0, 1), (1e6, 0)])
def test_warm_up_sets_the_budget_and_warns_once_below_the_tick(asked, warnings):
    world, _ = iter_scenes(seed=2, rate_hz=10)
    lines: list[str] = []
    rt = Runtime(
        FakeModel(_straight(5.0)),
        FakeSender(),
        Protocol(False),
        RuntimeConfig(vehicle="ego", budget_ms=asked, freeze_gc=False),
        scenes=FakeScenes(),
        publish=FakePublish(),
        maps=FakeMaps(world),
        heartbeat=Heartbeat(),
        log=lines.append,
    )
    rt.warm_up()
    # the budget's ticks are timed one stream period apart, as the loop's come; the warm-up's back to back
    assert rt.model.warm_ups == [(rt.cfg.warmup_runs, 0.0), (TICK_PROBE_RUNS, rt.spec.history.stride_s)]
    assert rt.warm_tick.p99_ms == 20.0 and rt.warm_tick.runs > 0
    assert rt.budget_ms == (np.ceil(BUDGET_TICK_FACTOR * 20.0 + BUDGET_AROUND_TICK_MS) if asked is None else asked)
    assert sum("WARNING" in line for line in lines) == warnings
    assert sum("budget" in line for line in lines) == 1
