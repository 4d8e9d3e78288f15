"""tiwm-runtime: bundle refusal, late router, and the loop's parts (ring, post-processing)."""

from __future__ import annotations

import json
import shutil
import subprocess
import time

import numpy as np
import pytest
from helpers import endpoint, spawn, spawn_router, stop, wait_for, zenoh_session

from tiwm.io.zenoh import messages as plan_msg
from tiwm.io.zenoh.transport import Keys
from tiwm.runtime.postprocess import WINDOW, InvalidPlan, _median_filter, forward_path, headings, postprocess
from tiwm.runtime.ring import TokenRing


def _wait(proc, timeout) -> bool:
    try:
        proc.wait(timeout)
        return True
    except subprocess.TimeoutExpired:
        return False


def _run_runtime(*args, timeout=60):
    """Run tiwm-runtime until it exits by itself (it should, refusing); stop it otherwise."""
    proc = spawn("tiwm-runtime", *args)
    if not _wait(proc, timeout):
        return stop(proc)
    out, err = proc.communicate()
    return proc.returncode, out, err


def test_tampered_bundle_is_refused(fp32_bundle, tmp_path):
    bad = tmp_path / "b"
    shutil.copytree(fp32_bundle, bad)
    data = bytearray((bad / "encoder.onnx").read_bytes())
    data[-100] ^= 0x01
    (bad / "encoder.onnx").write_bytes(bytes(data))
    rc, out, err = _run_runtime("--model", str(bad), "--zenoh", endpoint())
    assert rc == 2 and "refusing bundle" in err and "encoder.onnx sha256" in err and "Traceback" not in err


def test_spec_mismatch_is_refused_naming_the_field(fp32_bundle, tmp_path):
    bad = tmp_path / "b"
    shutil.copytree(fp32_bundle, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["spec"]["tokens"]["dim"] = 128
    (bad / "manifest.json").write_text(json.dumps(m))
    rc, out, err = _run_runtime("--model", str(bad), "--zenoh", endpoint())
    assert rc == 2 and "spec.tokens.dim" in err and "Traceback" not in err
    m["spec"]["raster"]["orientation"] = "north-up"
    (bad / "manifest.json").write_text(json.dumps(m))
    rc, out, err = _run_runtime("--model", str(bad), "--zenoh", endpoint())
    assert rc == 2 and "spec.raster.orientation" in err


def test_missing_bundle_is_a_clear_error(tmp_path):
    rc, out, err = _run_runtime("--model", str(tmp_path / "nothing"), "--zenoh", endpoint())
    assert rc == 2 and "manifest.json is missing" in err and "Traceback" not in err


def test_router_that_starts_after_the_runtime_is_reached(fp32_bundle):
    ep = endpoint()
    runtime = spawn("tiwm-runtime", "--model", str(fp32_bundle), "--zenoh", ep, "--engine", "cpu")
    try:
        assert not _wait(runtime, 3), runtime.communicate()  # still running without a router
        router = spawn_router(ep)
        try:
            plans, statuses = [], []
            with zenoh_session(ep) as s:
                sub = s.declare_subscriber(
                    Keys("ego").plan, lambda smp: plans.append(plan_msg.decode_plan(smp.payload.to_bytes()))
                )
                warm = s.declare_subscriber(Keys("ego").status, lambda smp: statuses.append(smp))
                # its first status comes once it is warm: the scenes then start from the first
                assert wait_for(lambda: statuses, 60), "no status reached the late router"
                warm.undeclare()
                pub = spawn("tiwm-scenes", "--zenoh", ep, "--rate", "10", "--count", "25", "--quiet")
                assert wait_for(lambda: len(plans) >= 5, 30), "no plans reached the late router"
                stop(pub, 20)
                sub.undeclare()
            assert plans[0].scene_seq == 15 and plans[0].latency_ms > 0
            assert set(plans[0].stages_ms) == {"decode", "raster", "encode", "plan", "post", "check", "pack", "send"}
        finally:
            stop(router)
    finally:
        rc, out, err = stop(runtime, 20)
    assert rc == 0 and "Traceback" not in err and "STOPPED" in out


def test_ring_picks_the_strided_history_and_reports_gaps():
    ring = TokenRing(4, 0.5, 0.05, 2, 3, max_rate_hz=10)
    assert ring.capacity == 17
    t0 = 10**18
    for k in range(16):
        ring.push(t0 + k * 10**8, k, np.full((2, 3), k, np.float32))
    hist, seqs = ring.history(t0 + 15 * 10**8)
    assert seqs == [0, 5, 10, 15] and hist[:, 0, 0].tolist() == [0, 5, 10, 15]
    ring2 = TokenRing(4, 0.5, 0.05, 2, 3, max_rate_hz=10)
    for k in [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]:  # scene 5 dropped
        ring2.push(t0 + k * 10**8, k, np.zeros((2, 3), np.float32))
    hist, missing = ring2.history(t0 + 15 * 10**8)
    assert hist is None and missing == [2]  # t - 1.0 s is absent: no plan from a gapped history
    two_hz = TokenRing(4, 0.5, 0.05, 2, 3, max_rate_hz=2)
    assert two_hz.capacity == 4 + 1  # 4 frames at 2 Hz, one of slack


@pytest.mark.parametrize("window", [WINDOW, 3, 4])
def test_the_median_filter_equals_numpys_median_over_edge_padded_windows(window):
    rng = np.random.default_rng(window)
    for shape in [(80,), (80, 2), (3, 2)]:
        values = np.round(rng.normal(0, 1, shape), 1)  # rounded: ties
        if window == 3:
            values[len(values) // 2] = np.nan  # not finite: numpy's median, NaN and all
        pad = window // 2
        padded = np.concatenate([np.repeat(values[:1], pad, axis=0), values, np.repeat(values[-1:], pad, axis=0)])
        expect = np.median(np.lib.stride_tricks.sliding_window_view(padded, window, axis=0), axis=-1)
        assert np.array_equal(_median_filter(values, window), expect, equal_nan=True)


def test_postprocess_filters_outliers_and_takes_median_headings():
    t = np.arange(1, 81) * 0.1
    straight = np.stack([10 * t, np.zeros_like(t)], axis=1)
    spiked = straight.copy()
    spiked[40, 1] = 3.0
    pts, hdg, replaced = postprocess(spiked)
    assert replaced == 1 and abs(pts[40, 1]) < 1e-9
    assert np.allclose(hdg, 0.0, atol=1e-9)
    arc = np.stack([20 * np.sin(t / 4), 20 * (1 - np.cos(t / 4))], axis=1)  # 5 m/s on a 20 m radius
    h = headings(arc)
    assert np.allclose(h[5:-5], (t / 4)[5:-5] - 0.05 / 4, atol=0.02)
    still = np.zeros((80, 2))
    assert np.allclose(headings(still), 0.0)
    with pytest.raises(InvalidPlan, match="NaN"):
        postprocess(np.full((80, 2), np.nan))


@pytest.mark.parametrize("seed", range(5))
def test_a_noisy_near_standstill_plan_never_steps_backwards_nor_flips_its_heading(seed):
    """The model's output near standstill: 1 cm per step forward under 3 cm of noise per point."""
    rng = np.random.default_rng(seed)
    creep = np.stack([0.01 * np.arange(1, 81), np.zeros(80)], axis=1)
    noisy = creep + rng.normal(0.0, 0.03, (80, 2))
    _, _, held = forward_path(noisy)
    assert held > 0  # the noise does step backwards, so the rule has something to do
    pts, hdg, _ = postprocess(noisy)
    path = np.vstack([[0.0, 0.0], pts])
    steps = np.diff(path, axis=0)
    travel = np.stack([np.cos(hdg), np.sin(hdg)], axis=1)
    assert (np.einsum("ij,ij->i", steps, travel) >= -1e-9).all()  # no step against its own heading
    assert np.abs(hdg).max() < np.pi / 2  # no heading turned around from the ego's
    assert (np.abs(np.diff(hdg)) < np.pi / 4).all()  # and none jumps by 45 degrees from one point to the next
    moving = np.stack([5.0 * np.arange(1, 81) * 0.1, 0.2 * np.sin(np.arange(80) / 9)], axis=1)
    assert forward_path(moving)[2] == 0 and np.array_equal(postprocess(moving)[0], moving)


@pytest.mark.parametrize("policy", ["last_valid", "stop", "stop_plan"])
def test_an_output_that_must_never_carry_an_invalid_plan_gets_what_the_policy_says(policy):
    """ROS 2's Trajectory under tiwm.runtime.invalid.WithholdInvalid: an INVALID plan never reaches it
    as itself; last_valid gives it the last valid plan again (within its validity), stop nothing,
    stop_plan a standstill marked DEGRADED."""
    from tiwm.io.scene.schema import Pose, points_from_bytes, points_to_bytes
    from tiwm.runtime.invalid import WithholdInvalid

    class Sink:
        def __init__(self):
            self.plans = []

        def plan(self, message, ego):
            self.plans.append((message, ego))

        def status(self, message):
            pass

    def message(seq, status):
        pts = np.stack([np.arange(1, 81) * 0.5, np.zeros(80)], axis=1)
        return plan_msg.PlanMessage(
            1, seq, seq, seq * 10**8, status, points_to_bytes(pts), bytes(320), 0.1, 5.0, 6.0, {}, 0, "h", []
        )

    sink = Sink()
    out = WithholdInvalid(sink, policy, validity_s=60.0)
    good, bad = message(0, "OK"), message(1, "INVALID")
    out.plan(good, Pose(1.0, 2.0, 0.0))
    out.plan(bad, Pose(3.0, 2.0, 0.0))
    assert all(m.status != "INVALID" for m, _ in sink.plans) and out.withheld == 1
    if policy == "last_valid":
        assert sink.plans == [(good, Pose(1.0, 2.0, 0.0))] * 2  # the last valid Trajectory, where it was
    elif policy == "stop":
        assert sink.plans == [(good, Pose(1.0, 2.0, 0.0))]
    else:
        stop, ego = sink.plans[1]
        assert stop.status == "DEGRADED" and ego == Pose(3.0, 2.0, 0.0)
        assert np.array_equal(points_from_bytes(stop.points), np.zeros((80, 2)))
    expired = WithholdInvalid(Sink(), "last_valid", validity_s=0.0)
    expired.plan(good, Pose(1.0, 2.0, 0.0))
    time.sleep(0.01)
    expired.plan(bad, Pose(3.0, 2.0, 0.0))
    assert len(expired.output.plans) == 1  # too old to stand in: nothing


def test_plan_records_keep_the_newest_in_constant_memory():
    from tiwm.runtime.loop import STAGES
    from tiwm.runtime.records import PlanRecords

    rec = PlanRecords(5, 4, STAGES)
    size = rec._rows.nbytes
    for i in range(12):
        rec.append(i, 100 + i, 10.0 + i, i % 3 == 0, [i, i - 5, i - 10, i - 15], {"decode": 0.5, "encode": 7.0})
    rows = list(rec)
    assert len(rec) == 5 and [r["plan_seq"] for r in rows] == [7, 8, 9, 10, 11]
    assert rows[-1] == {
        "plan_seq": 11,
        "scene_seq": 111,
        "latency_ms": 21.0,
        "late": False,
        "history_seqs": [11, 6, 1, -4],
        "decode": 0.5,
        "encode": 7.0,
    }
    assert rec._rows.nbytes == size
