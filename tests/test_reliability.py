"""Reliability: fuzzing, bad traffic, time faults, CPU starvation, router restart, soak.

Long variants are marked `long` and deselected by default: `scripts/test -m long` runs them
(hypothesis over 100k cases, a 5-minute soak).
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tiwm.io.bundle.manifest import load_bundle
from tiwm.io.can.bus import open_bus
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.can.receiver import PlanReceiver
from tiwm.io.host.netns import namespace_unavailable, run_in_namespace
from tiwm.io.scene.schema import SceneError, decode_scene, encode
from tiwm.io.zenoh.transport import BoundedSubscriber, Keys, MapServer, Publishers, make_config, open_session
from tiwm.runtime.sender import CanSender
from tiwm.safety.gate import command_gate
from tiwm.world.synthetic import iter_scenes

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from helpers import bad_payloads, expected_rejection  # noqa: E402

DRAIN_S = 5.0  # reading every queued plan frame takes well under a second
KNOWN_REASONS = {"accepted", "msgpack", "type", "version", "nonfinite", "range", "count", "size"}


# --- fuzzing ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("target", ["scene", "can"])
@pytest.mark.system
def test_coverage_guided_fuzzing_finds_no_crash(target, tmp_path):
    pytest.importorskip("atheris")
    out = tmp_path / "fuzz.json"
    runs = 100_000
    res = subprocess.run(
        [
            sys.executable,
            str(HERE / "fuzz" / "fuzz_decoders.py"),
            target,
            str(runs),
            str(out),
            "-rss_limit_mb=2048",
            "-timeout=10",
            f"-max_len={65536 if target == 'scene' else 65}",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    errors = [line for line in res.stderr.splitlines() if "ERROR" in line or "SUMMARY" in line]
    assert res.returncode == 0, "\n".join(errors) + res.stderr[-3000:]  # non-zero on a crash, hang or OOM
    report = json.loads(out.read_text())
    assert report["cases"] == runs and report["max_rss_kb"] < 512 * 1024  # bounded memory
    if target == "scene":
        assert set(report["outcomes"]) <= KNOWN_REASONS and report["outcomes"].get("accepted", 0) > 0
        assert len(set(report["outcomes"]) - {"accepted"}) >= 4  # the mutations reach deep validation
    else:
        assert report["receiver_errors"]["crc"] > 0 and report["receiver_errors"]["unknown_id"] > 0


def _valid_payloads():
    _, gen = iter_scenes(seed=2, rate_hz=10, base_time_ns=10**18)
    return [encode(next(gen)) for _ in range(3)]


VALID = _valid_payloads()


MUTATIONS = (
    st.sampled_from(VALID),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=8),
    st.integers(0, 10_000),
    st.binary(max_size=64),
)


@settings(max_examples=3000, deadline=None, suppress_health_check=list(HealthCheck))
@given(*MUTATIONS)
def test_mutated_scenes_are_rejected_with_a_reason_or_valid(base, flips, cut, insert):
    _check_mutated(base, flips, cut, insert)


@pytest.mark.long
@settings(max_examples=100_000, deadline=None, suppress_health_check=list(HealthCheck))
@given(*MUTATIONS)
def test_mutated_scenes_100k(base, flips, cut, insert):
    _check_mutated(base, flips, cut, insert)


def _check_mutated(base, flips, cut, insert):
    data = bytearray(base)
    for pos, value in flips:
        data[pos % len(data)] = value
    data = bytes(data[: max(1, len(data) - cut % 200)]) + insert
    try:
        s = decode_scene(data)
    except SceneError as exc:
        assert exc.reason in KNOWN_REASONS and exc.path.startswith("$")
        return
    # whatever passes decode is finite and in range
    assert all(math.isfinite(v) for a in s.agents for v in (a.x, a.y, a.yaw, a.length, a.width, a.vx, a.vy))


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_never_crash_the_decoder(data):
    try:
        decode_scene(data)
    except SceneError as exc:
        assert exc.reason in KNOWN_REASONS


from tiwm.runtime.stream import CONFIRM_SCENES  # noqa: E402
from tiwm.safety.limits import load_limits  # noqa: E402


# --- the loop under faults, with real ONNX Runtime, a real Zenoh session and a real CAN bus -----------
class Rig:
    """A Runtime wired to real parts; scenes are fed straight into its tick()."""

    def __init__(self, bundle_dir, channel: str, budget_ms: float = 1000.0):
        from tiwm.runtime.loop import Runtime, RuntimeConfig
        from tiwm.runtime.maps import MapCache
        from tiwm.runtime.model import Model

        self.session = open_session(make_config(mode="peer", listen=["tcp/127.0.0.1:0"]))
        self.world, self.gen = iter_scenes(seed=3, rate_hz=10, base_time_ns=10**18)
        self.server = MapServer(self.session, "tiwm/ego/map", encode(self.world.to_message()))
        self.listener = can.Bus(interface="virtual", channel=channel)
        self.proto = Protocol(False)
        kw = {"interface": "virtual", "channel": channel}
        gate = command_gate(self.proto, load_limits())
        heartbeat = Heartbeat()
        self.sender = CanSender(self.proto, lambda: open_bus(kw), heartbeat, gate)
        keys = Keys("ego")
        self.scenes = BoundedSubscriber(self.session, keys.scene)
        self.publish = Publishers(self.session, keys)
        self.runtime = Runtime(
            Model(load_bundle(bundle_dir)),
            self.sender,
            self.proto,
            # scenes from 2001: the timeline rules here, the wall-clock bound has tests of its own
            RuntimeConfig(vehicle="ego", budget_ms=budget_ms, freeze_gc=False, max_scene_age_s=None),
            scenes=self.scenes,
            publish=self.publish,
            maps=MapCache(self.session, keys.map),
            heartbeat=heartbeat,
            log=lambda m: None,
        )
        self.runtime.warm_up()
        self.sender.start()
        self.ticks = 0
        self.states: list[str] = []

    def scene(self):
        return next(self.gen)

    def feed(self, payload: bytes) -> None:
        self.runtime.tick(payload, time.monotonic_ns(), time.time_ns())
        self.ticks += 1
        if not self.states or self.states[-1] != self.runtime.state:
            self.states.append(self.runtime.state)

    def feed_scene(self, scene) -> None:
        self.feed(encode(scene))

    def accounted(self) -> int:
        c = self.runtime.counters
        return c.planned + sum(c.rejected.values()) + sum(c.unplanned.values())

    def can_plans(self) -> list:
        time.sleep(0.3)
        rx, plans = PlanReceiver(False), []
        # the sender keeps sending heartbeats every 50 ms, so a quiet bus alone would never end this
        deadline = time.monotonic() + DRAIN_S
        while time.monotonic() < deadline and (m := self.listener.recv(0.05)) is not None:
            plans += [v for k, v in rx.feed(m.arbitration_id, bytes(m.data)) if k == "plan"]
        self.can_errors = rx.errors
        return plans

    def close(self):
        self.sender.stop()
        self.runtime.close()
        self.scenes.close()
        self.publish.close()
        self.server.close()
        self.listener.shutdown()
        self.session.close()


@pytest.fixture()
def rig(fp32_bundle, request):
    r = Rig(fp32_bundle, f"tiwm-{request.node.name}")
    yield r
    r.close()


def test_bad_traffic_interleaved_with_a_valid_stream(rig):
    valid = [rig.scene() for _ in range(40)]
    sent: dict[str, int] = {}
    for i, s in enumerate(valid):
        rig.feed_scene(s)
        for name, payload in bad_payloads(s).items():  # a second publisher floods the key with bad ones
            if (i + len(name)) % 3 == 0:
                rig.feed(payload)
                reason = expected_rejection(payload)
                sent[reason] = sent.get(reason, 0) + 1
    c = rig.runtime.counters
    assert c.planned == 40 - 15  # every valid scene after warm-up, none from a bad one
    assert c.rejected == sent and {"msgpack", "size", "nonfinite", "range", "version", "map_unavailable"} <= set(sent)
    sent_bad = sum(sent.values())
    assert rig.accounted() == rig.ticks == 40 + sent_bad
    plans = rig.can_plans()
    assert [p.scene_seq for p in plans] == [s.header.seq for s in valid[15:]] and rig.can_errors == {}
    assert rig.runtime.state == "ACTIVE"


def test_scenes_naming_unknown_maps_never_stall_the_loop(rig, monkeypatch):
    """Regression: a map fetch used to run on the loop's thread, so bogus map ids stalled valid scenes."""
    for _ in range(20):
        rig.feed_scene(rig.scene())
    assert rig.runtime.state == "ACTIVE" and rig.runtime.maps.fetches == 1
    # the slow server's fetch must outlast the loop below on a loaded host, so that a timed-out fetch
    # cannot make way for the next bogus id's
    monkeypatch.setattr("tiwm.runtime.maps.MAP_FETCH_TIMEOUT_S", 20.0)
    rig.server.close()
    release = threading.Event()

    def slow_map_server(query):  # answers only when the test lets it
        release.wait(20)
        query.reply(query.key_expr, b"not a map")

    queryable = rig.session.declare_queryable("tiwm/ego/map", slow_map_server)
    try:
        planned = rig.runtime.counters.planned
        for i in range(6):
            valid = rig.scene()
            bogus = copy.deepcopy(valid)
            bogus.header.map_id = f"elsewhere-{i}"
            rig.feed_scene(bogus)
            assert rig.runtime.maps.fetching  # the fetch is still waiting for its reply ...
            rig.feed_scene(valid)  # ... and the valid scene is planned meanwhile
        assert rig.runtime.counters.planned == planned + 6
        assert rig.runtime.counters.rejected == {"map_unavailable": 6}
        assert rig.runtime.maps.fetches == 2  # one fetch at a time, whatever the number of bogus ids
    finally:
        release.set()
        queryable.undeclare()
    assert rig.runtime.state == "ACTIVE" and rig.accounted() == rig.ticks


def test_time_faults_never_plan_from_a_wrong_history(rig):
    scenes = [rig.scene() for _ in range(120)]
    feed = rig.feed_scene
    for s in scenes[:20]:
        feed(s)
    assert rig.runtime.state == "ACTIVE" and rig.runtime.counters.planned == 5
    feed(scenes[18])  # duplicate
    feed(scenes[10])  # reordered
    assert rig.runtime.counters.rejected == {"replay": 2}
    # clock jumps forward by 5 s: the ring is reset and the runtime warms up again
    jump = 5 * 10**9
    for s in scenes[20:40]:
        s.header.capture_time_ns += jump
        feed(s)
    assert rig.runtime.counters.resets == 1 and rig.runtime.counters.unplanned["warming"] == 15 + 15
    assert rig.runtime.state == "ACTIVE"
    # the clock is set back by 10 s: rejected until the old timeline is silent and 5 scenes agree,
    # arriving at their period (paced here as a real stream), then a new timeline
    for s in scenes[40:60]:
        s.header.capture_time_ns += jump - 10 * 10**9
        feed(s)
        time.sleep(0.1)
    assert rig.runtime.stream.counts["resync"] == 1 and rig.runtime.counters.rejected["replay"] == 2 + 4
    assert rig.runtime.counters.resets == 2 and rig.runtime.state == "ACTIVE"
    # one scene lost from the stream: no plan while the hole is inside the 1.5 s window
    base = scenes[60].header.capture_time_ns
    for i, s in enumerate(scenes[60:100]):
        s.header.capture_time_ns = base + i * 10**8 + 20 * 10**9
        if i != 20:
            feed(s)
    gaps = rig.runtime.counters.unplanned["history_gap"]
    # the ticks 0.5, 1.0 and 1.5 s after the hole each need it: exactly those three get no plan
    assert gaps == 3 and "DEGRADED" in rig.states and rig.runtime.state == "ACTIVE"
    # a publisher at 3x the expected rate (30 Hz): decimated to the ring's rate, still planning
    before = rig.runtime.counters.planned
    base = scenes[99].header.capture_time_ns + 10**9
    for i, s in enumerate(scenes[100:120] + [rig.scene() for _ in range(40)]):
        s.header.capture_time_ns = base + round(i * 1e9 / 30)
        feed(s)
    assert rig.runtime.counters.unplanned["rate_limited"] > 20
    assert rig.runtime.counters.planned > before and rig.runtime.state == "ACTIVE"
    assert rig.accounted() == rig.ticks
    plans = rig.can_plans()
    assert len(plans) == rig.runtime.counters.planned and rig.can_errors == {}


def test_cpu_starvation_flags_late_plans_and_none_as_on_time(fp32_bundle):
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    rig = Rig(fp32_bundle, "tiwm-starved", budget_ms=15.0)
    try:
        for _ in range(40):
            rig.feed_scene(rig.scene())
            time.sleep(0.02)
    finally:
        for b in burners:
            b.kill()
    try:
        plans = rig.can_plans()
        c = rig.runtime.counters
        assert c.planned == 25 and len(plans) == 25
        assert c.late > 0 and c.late == sum(p.status == "LATE" for p in plans)
        for p in plans:
            assert (p.status == "LATE") == (p.latency_ms > 15.0 + 0.05) or abs(p.latency_ms - 15.0) <= 0.1
        # after the load is gone, plans are on time again
        for _ in range(5):
            rig.feed_scene(rig.scene())
        assert rig.runtime.state == "ACTIVE" and rig.accounted() == rig.ticks
    finally:
        rig.close()


# --- processes: router restart, soak --------------------------------------------------------------
def _namespace_or_skip():
    why = namespace_unavailable()
    if why:
        pytest.skip(why)


def _run_driver(driver: str, bundle, tmp_path) -> dict:
    """A driver script run inside a private network namespace; the JSON document it wrote."""
    _namespace_or_skip()
    out = tmp_path / f"{driver}.json"
    res = run_in_namespace(f"{sys.executable} {HERE}/drivers/{driver}.py {bundle} {out}", timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    return json.loads(out.read_text())


@pytest.mark.system
def test_router_killed_and_restarted(fp32_bundle, tmp_path):
    r = _run_driver("restart_driver", fp32_bundle, tmp_path)
    assert r["stale_seen_during_outage"], r["heartbeat_states"]
    assert r["resumed_after_s"] is not None, r  # within the driver's 10 s; how fast is load-dependent
    assert r["final_state"] == "ACTIVE" and r["runtime_rc"] == 0
    c = r["counters"]
    assert c["received"] == c["dropped"] + c["rejected"] + c["unplanned"] + c["planned"] + c["pending"]


@pytest.mark.system
def test_live_runtime_under_bad_traffic_from_a_second_publisher_process(fp32_bundle, tmp_path):
    """Bad payloads of every kind and a flood arrive over Zenoh from a second publisher while a valid
    stream plays: the runtime stays bound to the valid stream, whose every scene is planned."""
    r = _run_driver("bad_traffic_driver", fp32_bundle, tmp_path)
    bad, c, rejected = r["bad_publisher"], r["counters"], r["rejected"]
    assert r["active"] and bad["rc"] == 0 and r["valid_publisher"]["rc"] == 0 and r["runtime_rc"] == 0, r
    sent_bad = sum(bad["sent"].values()) + bad["flood"]
    assert {"msgpack", "size", "nonfinite", "range", "version", "map_unavailable"} <= set(bad["sent"])
    # nothing lost on the way: every payload either publisher put reached the runtime
    assert c["received"] == len(r["valid_seqs"]) + sent_bad == 120 + sent_bad
    # every received scene is in exactly one bucket; the flood overflowed the others' queue, counted as dropped
    assert c["received"] == c["dropped"] + c["rejected"] + c["unplanned"] + c["planned"] and c["pending"] == 0
    assert c["dropped"] > 0 and r["unreconciled"] == []  # ... and every plan in exactly one outcome
    # the second publisher is another source: while the valid stream is alive, what it sends is rejected
    # undecoded. A loaded host can hold the valid stream back for SILENCE_PERIODS, and then the runtime
    # listens to others: those payloads are decoded and rejected for exactly the fault each was built with.
    built = {**bad["sent"], bad["flood_reason"]: bad["sent"].get(bad["flood_reason"], 0) + bad["flood"]}
    decoded = {k: n for k, n in rejected.items() if k != "foreign_source"}
    assert all(n <= built.get(k, 0) for k, n in decoded.items()), (decoded, built)
    assert rejected["foreign_source"] > sum(decoded.values()), rejected  # the stream was alive most of the time
    assert sum(rejected.values()) + c["dropped"] == sent_bad
    # the live stream has a queue of its own: none of it was dropped, every scene after warm-up planned
    valid = set(r["valid_seqs"])
    assert all(rec["scene_seq"] in valid and set(rec["history_seqs"]) <= valid for rec in r["records"])
    assert c["planned"] == 120 - 15 and c["unplanned"] == 15
    assert r["can_plans"] == [rec["scene_seq"] for rec in r["records"]] and r["can_errors"] == {}
    assert "DEGRADED" in r["states"]  # while the second publisher sent: a source conflict, said so
    assert r["states"][-1] == "STALE"  # the stream ended; the runtime is still serving


SOURCE_CASES = {  # case: scenes of the live stream that can be planned (after each warm-up and confirmation)
    "replay_flood": 100 - 15,
    "second_live": 100 - 15,
    "restart": (40 - 15) + (60 - (CONFIRM_SCENES - 1) - 15),
    "clock_step": (40 - 15) + (60 - (CONFIRM_SCENES - 1) - 15),
}


@pytest.mark.system
@pytest.mark.parametrize("case", sorted(SOURCE_CASES))
def test_one_stream_one_source_plans_the_live_stream(case, fp32_bundle, tmp_path):
    """A second publisher, a restart or a clock step: at least 90 % of the live stream's plannable
    scenes are planned and arrive on CAN in a separate receiver; the counters say why the rest were not."""
    _namespace_or_skip()
    res = run_in_namespace(
        f"{sys.executable} {HERE}/drivers/source_driver.py {case} {fp32_bundle} {tmp_path}", timeout=300
    )
    assert res.returncode == 0, res.stderr[-4000:]
    r = json.loads((tmp_path / f"{case}.json").read_text())
    assert r["warmed_up"] and r["live_rc"] == 0 and r["second"]["rc"] == 0 and r["runtime_rc"] == 0, r
    c = r["runtime_stats"]["counters"]
    assert c["received"] == c["dropped"] + c["rejected"] + c["unplanned"] + c["planned"] + c["pending"]
    # read with MaxDeltaCounter 1: not one counter jump, and every plan in exactly one outcome
    assert r["can_summary"]["errors"] == {} and len(r["can_plans"]) == c["planned"]
    assert r["runtime_stats"]["unreconciled"] == [] and c["planned"] == c["plans_sent"]
    assert c["planned"] >= 0.9 * SOURCE_CASES[case], (c, r["runtime_stats"]["rejected"])
    rejected = r["runtime_stats"]["rejected"]
    if case == "replay_flood":  # replays and flips came from other entities: foreign, never a new timeline
        assert r["second"]["replay"] > 500 and r["second"]["bitflip_decodes"] > 50
        assert set(rejected) <= {"foreign_source"} and c["resets"] == 0 and c["resyncs"] == c["rebinds"] == 0
        assert r["source_conflicts"] and "DEGRADED" in r["states"]
    elif case == "second_live":  # a duplicated node: keeps planning from the first, flags the conflict
        assert rejected.get("foreign_source", 0) >= 50 and c["rebinds"] == 0 and c["resets"] == 0
        assert len(r["source_conflicts"]) == 1 and "DEGRADED" in r["states"]
    elif case == "restart":  # a new publisher process: the old stream went silent, the new one agreed
        assert c["rebinds"] == 1 and rejected.get("foreign_source", 0) == CONFIRM_SCENES - 1
    else:  # the clock stepped back 3 s: followed once the old timeline was silent and five agreed
        assert c["resyncs"] == 1 and rejected == {"replay": CONFIRM_SCENES - 1} and c["unplanned"] == 30


@pytest.mark.system
def test_can_bus_refusing_frames_never_stalls_planning(int8_bundle, tmp_path):
    """The real udp_multicast bus refuses every frame for 8 s (its route removed), then recovers."""
    _namespace_or_skip()
    from tiwm.bench import e2e

    bundle, _ = int8_bundle
    r = e2e.run_isolated(
        tmp_path / "outage.json",
        timeout=300,
        bundle=bundle,
        rate_hz=10.0,
        seconds=24.0,
        agents=32,
        map_polygons=100,
        can_outage_s=(8.0, 16.0),
    )
    c, ph = r["counters"], r["can_outage_phases"]
    assert c["received"] == r["scenes"] == 240 and c["dropped"] == 0 and c["rejected"] == 0
    assert c["planned"] == 240 - 15  # the loop planned every scene, outage or not
    assert ph["during"]["plans"] == ph["during"]["scenes"] == 80  # ... including every one in the outage
    # no plan lost silently: each was sent, refused by the bus, superseded or expired
    assert r["counters"]["planned"] == sum(
        c[k] for k in ("plans_sent", "plans_failed", "plans_superseded", "plans_expired", "plans_withdrawn")
    )
    assert c["plans_failed"] >= 70 and c["can_frames_failed"] > 0 and c["can_reopens"] > 0
    # every plan the bus accepted arrived whole in the other process, except that the receiver's E2E
    # check sees each message's counter jump once after the outage (frames were lost: correct) and
    # drops the plan that carried the jump, with the rest of its frames as orphans
    errors = r["can_errors"]
    assert set(errors) <= {"counter", "orphan"} and errors.get("counter", 0) <= 8, errors
    assert c["plans_sent"] - 1 <= r["plans_received"] <= c["plans_sent"] and r["can_lost_frames"] <= 16
    assert ph["after"]["plans_received"] >= ph["after"]["plans"] - 20  # reopened within the backoff
    assert ph["before"]["plans_received"] == ph["before"]["plans"] and ph["during"]["plans_received"] <= 1
    (tmp_path / "outage-summary.json").write_text(json.dumps(ph))


@pytest.mark.system
def test_soak_at_10hz(int8_bundle, tmp_path):
    _soak(int8_bundle, tmp_path, 60)


@pytest.mark.system
@pytest.mark.long
def test_soak_5min(int8_bundle, tmp_path):
    _soak(int8_bundle, tmp_path, 300)


def _soak(int8_bundle, tmp_path, seconds: int):
    _namespace_or_skip()
    from tiwm.bench import e2e

    bundle, _ = int8_bundle
    r = e2e.run_isolated(
        tmp_path / "soak.json",
        timeout=seconds + 300,
        bundle=bundle,
        rate_hz=10.0,
        seconds=seconds,
        agents=64,
        map_polygons=300,
    )
    c = r["counters"]
    assert r["plans_received"] == c["planned"] == r["scenes"] - 15  # no plan lost
    assert c["received"] == r["scenes"] and c["rejected"] == 0 and c["dropped"] == 0
    assert r["can_errors"] == {} and r["can_lost_frames"] == 0
    rss = [v for _, v in r["rss_mb_over_time"]]
    growth = max(rss[len(rss) // 4 :]) - rss[len(rss) // 4]  # after warm-up allocations settle
    assert growth < 10.0, r["rss_mb_over_time"]
    (tmp_path / "soak-summary.json").write_text(json.dumps({k: r[k] for k in ("end_to_end_ms", "per_minute")}))
