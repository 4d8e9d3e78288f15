"""The CAN protocol: DBC round trips, E2E vectors, corruption and loss, the sender, and two processes."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from helpers import wait_for

from tiwm.io.can.bus import bus_kwargs, open_bus
from tiwm.io.can.e2e import COUNTER_MODULO
from tiwm.io.can.load import bus_load, plan_bus_time_ms
from tiwm.io.can.protocol import MESSAGE_SETS, Heartbeat, Protocol, dbc_path, plan_crc
from tiwm.io.can.receiver import PlanReceiver
from tiwm.io.host.netns import namespace_unavailable, run_in_namespace
from tiwm.io.plan import Plan, State
from tiwm.runtime.sender import CanSender
from tiwm.safety.gate import CommandGate, command_gate
from tiwm.safety.limits import load_limits

HERE = Path(__file__).parent


def _plan(seq=7, n=80, seed=0, status="OK") -> Plan:
    rng = np.random.default_rng(seed)
    pts = np.cumsum(rng.normal(0, 0.3, (n, 2)) + [1.0, 0.0], axis=0)
    return Plan(seq, 1234, 1_767_225_600_123_456_789, status, pts, 0.1, 12.3)


def _heartbeat(proto, received, plans_sent, uptime_s, gate_clamps=0, precision="INT8", limits_hash="bda8edde"):
    hb = Heartbeat(State.ACTIVE, received, 0, 0, "deadbeef", precision, limits_hash)
    return proto.pack_heartbeat(hb, plans_sent=plans_sent, uptime_s=uptime_s, gate_clamps=gate_clamps)


def _feed(rx, frames):
    events = []
    for f in frames:
        events += rx.feed(f.arbitration_id, f.data)
    return events


def test_dbc_loads_strictly_and_round_trips_every_message():
    db = cantools.database.load_file(str(dbc_path()), strict=True)
    names = {m.name for m in db.messages}
    for fd, roles in MESSAGE_SETS.items():
        for v in roles.values():
            for name in v if isinstance(v, tuple) else (v,):
                if name:
                    assert name in names and db.get_message_by_name(name).is_fd == fd
    rnd = random.Random(1)
    for msg in db.messages:
        for _ in range(20):
            values = {}
            for s in msg.signals:
                raw = (
                    rnd.randint(0, 2**s.length - 1)
                    if not s.is_signed
                    else rnd.randint(-(2 ** (s.length - 1)), 2 ** (s.length - 1) - 1)
                )
                values[s.name] = raw * s.scale + s.offset
                if s.maximum is not None:
                    values[s.name] = min(max(values[s.name], s.minimum), s.maximum)
            data = msg.encode(values, strict=True)
            assert len(data) == msg.length
            decoded = msg.decode(data, decode_choices=False)
            for k, v in values.items():
                assert decoded[k] == pytest.approx(v, abs=msg.get_signal_by_name(k).scale / 2)


def test_heartbeat_test_vector_is_autosar_profile_11():
    """The README's vector, checked by autosar-e2e (an independent AUTOSAR E2E implementation)."""
    from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check
    from e2e.p11 import E2E_P11_DATAID_BOTH, e2e_p11_check, e2e_p11_protect

    proto = Protocol(False)
    hb = proto.seal(_heartbeat(proto, 1, 1, 0.0, precision="FP32", limits_hash="")[0])
    # TIWM_HEARTBEAT, data ID 0x5402, counter 0, STATE=ACTIVE(2), 1 received, 0 rejected, 1 plan sent
    assert hb.data[1:].hex() == "20010000000100"
    assert hb.data.hex() == "0920010000000100"
    assert e2e_p11_check(bytearray(hb.data), 0x5402, data_id_mode=E2E_P11_DATAID_BOTH)
    assert e2e_p01_check(bytearray(hb.data), 0x5402, data_id_mode=E2E_P01_DATAID_BOTH)  # P01 agrees here
    ref = bytearray(8)
    ref[1:] = hb.data[1:]
    e2e_p11_protect(ref, 0x5402, data_id_mode=E2E_P11_DATAID_BOTH, increment_counter=False)
    assert bytes(ref) == hb.data


@pytest.mark.parametrize("fd", [False, True])
def test_every_message_agrees_with_the_e2e_library_bit_for_bit(fd):
    """CRC, data-ID mode and counter of every message of the set, against autosar-e2e's Profile 11:
    each frame passes its check, and the library's own counter increment on the message's previous
    frame, with the new frame's data, reproduces the new frame exactly."""
    from e2e.p11 import E2E_P11_DATAID_BOTH, e2e_p11_check, e2e_p11_protect

    proto = Protocol(fd)
    frames = []
    for i in range(40):  # more than two counter wraps for every periodic message
        frames += proto.sealed(_heartbeat(proto, i, i, i * 0.1, i))
        frames.append(proto.seal(proto.pack_control(i, "OK", 5.0, 0.1, 0.01, 200.0, clamped=bool(i % 2))))
        if i < 4:
            frames += proto.sealed(proto.pack_plan(_plan(i)))
    seen, last = set(), {}
    for f in frames:
        data_id = proto.data_id[f.name]
        assert e2e_p11_check(bytearray(f.data), data_id, data_id_mode=E2E_P11_DATAID_BOTH), f.name
        if f.name in last:
            again = bytearray(f.data)
            again[1] = (again[1] & 0xF0) | (last[f.name][1] & 0x0F)  # the previous counter
            e2e_p11_protect(again, data_id, data_id_mode=E2E_P11_DATAID_BOTH, increment_counter=True)
            assert bytes(again) == f.data, f.name
        last[f.name] = f.data
        seen.add(f.name)
    assert seen == set(proto.msgs)


@pytest.mark.parametrize("fd", [False, True])
def test_plan_round_trip_within_quantization(fd):
    proto, rx = Protocol(fd), PlanReceiver(fd)
    plan = _plan()
    frames = proto.sealed(proto.pack_plan(plan))
    assert len(frames) == (83 if not fd else 8)
    events = _feed(rx, frames)
    assert [k for k, _ in events] == ["plan"] and rx.errors == {}
    got = events[0][1]
    assert np.abs(got.points - plan.points).max() <= 0.005 + 1e-9
    assert got.plan_seq == 7 and got.scene_seq == 1234 and got.status == "OK"
    assert got.latency_ms == pytest.approx(12.3, abs=0.05)
    assert got.capture_time_us == (1_767_225_600_123_456 if fd else 1_767_225_600_123_456 & 0xFFFFFFFF)
    assert np.allclose(got.points, proto.quantize(plan.points))


@pytest.mark.parametrize("fd", [False, True])
def test_counter_wraps(fd):
    proto, rx = Protocol(fd), PlanReceiver(fd)
    name = proto.roles["control"]
    counters = []
    for _ in range(40):
        f = proto.seal(proto.pack_control(1, "OK", 5.0, 0.1, 0.01, 200.0))
        counters.append(f.data[1] & 0x0F)
        assert rx.feed(f.arbitration_id, f.data)[0][0] == "control"
    assert counters[:16] == list(range(COUNTER_MODULO)) + [0] and max(counters) == 14
    assert rx.errors == {} and name in rx.last_counter


@pytest.mark.parametrize("fd", [False, True])
def test_corrupted_frame_is_rejected_and_plan_not_accepted(fd):
    proto, rx = Protocol(fd), PlanReceiver(fd)
    frames = proto.sealed(proto.pack_plan(_plan()))
    bad = bytearray(frames[3].data)
    bad[5] ^= 0x10
    frames[3].data = bytes(bad)
    assert _feed(rx, frames) == []
    assert rx.errors["crc"] == 1 and rx.errors["incomplete"] == 1
    # the next plan goes through
    assert [k for k, _ in _feed(rx, proto.sealed(proto.pack_plan(_plan(8))))] == ["plan"]


def test_replayed_old_counter_is_rejected():
    proto, rx = Protocol(False), PlanReceiver(False)
    old = proto.seal(proto.pack_control(1, "OK", 5.0, 0.0, 0.0, 200.0))
    new = proto.seal(proto.pack_control(2, "OK", 5.0, 0.0, 0.0, 200.0))
    assert rx.feed(old.arbitration_id, old.data) and rx.feed(new.arbitration_id, new.data)
    assert rx.feed(old.arbitration_id, old.data) == []  # a replay of an older frame
    assert rx.errors == {"counter": 1}


def test_incomplete_plan_is_counted_with_the_loss():
    proto, rx = Protocol(False), PlanReceiver(False)
    frames = proto.sealed(proto.pack_plan(_plan()))
    del frames[40]
    assert _feed(rx, frames) == []
    assert rx.errors["incomplete"] == 1 and rx.lost_frames == 1


def test_forged_plan_crc_is_rejected():
    proto = Protocol(True)
    frames = proto.sealed(proto.pack_plan(_plan()))
    forged = proto.sealed(proto.pack_plan(_plan(seed=5)))  # counters advanced: re-frame the forged points consistently
    body = frames[:1] + forged[1:-1]
    commit = proto.seal(proto.frame(proto.roles["commit"], {"PLAN_SEQ": 7, "PLAN_CRC": plan_crc(frames[:-1])}))
    rx2 = PlanReceiver(True)
    rx2.feed(body[0].arbitration_id, body[0].data)
    for f in body[1:] + [commit]:
        rx2.feed(f.arbitration_id, f.data)
    assert rx2.errors.get("plan_crc") == 1 and rx2.plans == 0


def test_bus_load_figures():
    classic = bus_load(False, 10)
    fd = bus_load(True, 10)
    assert classic["frames_per_plan"] == 83 and fd["frames_per_plan"] == 8
    assert 0.15 < classic["load"] < 0.3 and fd["load"] < classic["load"] / 4


def test_a_plans_bus_time_between_no_stuffing_and_the_worst():
    """Classic: 83 frames of 8 bytes, 111 bits each unstuffed (18.4 ms at 500 kbit/s), 135 at worst
    (Davis et al.: 8n + 47 + floor((34 + 8n - 1) / 4)); FD at 500 k / 2 M between 2.3 and 2.8 ms."""
    classic, fd = plan_bus_time_ms(False), plan_bus_time_ms(True)
    assert classic["frames"] == 83 and classic["min_ms"] == pytest.approx(83 * 111 / 500)
    assert classic["max_ms"] == pytest.approx(83 * 135 / 500)
    assert fd["frames"] == 8 and 2.2 < fd["min_ms"] < fd["max_ms"] < 2.9


class _FlakyBus(can.BusABC):
    """A python-can bus whose transmit buffer is full for the first `fail` sends."""

    def __init__(self, fail: int, **kw):
        super().__init__(channel="flaky", **kw)
        self.fail, self.sent = fail, []

    def send(self, msg, timeout=None):
        if self.fail > 0:
            self.fail -= 1
            raise can.CanOperationError("Transmit buffer full")
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def _gate(proto: Protocol) -> CommandGate:
    return command_gate(proto, load_limits())


def _status():
    return Heartbeat(state=State.ACTIVE, received=1, bundle_hash="01234567")


def test_sender_facing_a_bus_that_raises_keeps_going_and_counts():
    buses = []

    def factory():
        buses.append(_FlakyBus(fail=5 if not buses else 0))
        return buses[-1]

    proto = Protocol(False)
    sender = CanSender(proto, factory, _status(), _gate(proto), backoff_s=(0.01, 0.05))
    sender.start()
    t0 = time.perf_counter()
    for i in range(5):
        plan = _plan(i)
        sender.submit(plan, proto.pack_plan(plan), time.monotonic())  # never blocks
        time.sleep(0.05)
    submit_elapsed = time.perf_counter() - t0
    time.sleep(0.2)
    sender.stop()
    st = sender.stats
    assert st.errors.get("CanOperationError", 0) >= 3 and st.frames_failed >= 3
    assert st.reopens >= 1 and len(buses) >= 2
    assert st.plans_sent >= 4 and st.heartbeats_sent > 3
    rx = PlanReceiver(False)
    events = [k for m in buses[-1].sent for k, _ in rx.feed(m.arbitration_id, bytes(m.data))]
    assert events.count("plan") >= 4
    assert submit_elapsed < 5  # a generous sanity bound, not a timing assertion


def test_sender_survives_a_closed_real_bus_and_reopens():
    kw = {"interface": "virtual", "channel": "tiwm-test-closed"}
    listener = can.Bus(**kw)
    proto = Protocol(False)
    sender = CanSender(proto, lambda: open_bus(kw), _status(), _gate(proto), backoff_s=(0.01, 0.05))
    sender.start()
    time.sleep(0.1)
    sender.writer._bus.shutdown()  # the bus closes under the sender (interface gone)
    time.sleep(0.3)
    plan = _plan(3)
    sender.submit(plan, proto.pack_plan(plan), time.monotonic())
    time.sleep(0.2)
    sender.stop()
    assert sender.stats.errors.get("CanOperationError", 0) >= 1 and sender.stats.reopens >= 1
    rx = PlanReceiver(False)
    kinds = []
    while (m := listener.recv(0.05)) is not None:
        kinds += [k for k, _ in rx.feed(m.arbitration_id, bytes(m.data))]
    listener.shutdown()
    assert "plan" in kinds and "heartbeat" in kinds


def test_expired_plan_is_never_sent():
    bus = _FlakyBus(0)
    proto = Protocol(False)
    sender = CanSender(proto, lambda: bus, _status(), _gate(proto), max_plan_age_s=0.05)
    sender.start()
    plan = _plan(1)
    sender.submit(plan, proto.pack_plan(plan), time.monotonic() - 1.0)  # ready a second ago
    time.sleep(0.1)
    sender.stop()
    assert sender.stats.plans_expired == 1 and sender.stats.plans_sent == 0 and sender.stats.controls_sent == 0
    assert all(m.arbitration_id not in (0x190, 0x192) for m in bus.sent)


@pytest.mark.parametrize("fd", [False, True])
def test_packing_spends_no_counter_only_sealing_does(fd):
    """Plans packed and never sent (superseded, withdrawn) leave no gap: a receiver with AUTOSAR's
    MaxDeltaCounter 1 takes the next plans without a single counter error."""
    proto, rx = Protocol(fd), PlanReceiver(fd, max_delta_counter=1)
    proto.pack_plan(_plan(1))
    proto.pack_plan(_plan(2))
    frames = proto.sealed(proto.pack_plan(_plan(3))) + proto.sealed(proto.pack_plan(_plan(4)))
    assert frames[0].data[1] & 0x0F == 0  # the first header handed to the bus has counter 0
    assert [v.plan_seq for k, v in _feed(rx, frames) if k == "plan"] == [3, 4] and rx.errors == {}


class _RecordingBus(can.BusABC):
    """Each send takes `delay_s`; every `refuse_every`-th send is refused. Keeps both, in order."""

    def __init__(self, delay_s: float, refuse_every: int = 0, **kw):
        super().__init__(channel="recording", **kw)
        self.delay_s, self.refuse_every = delay_s, refuse_every
        self.handed: list[tuple[can.Message, bool]] = []  # (message, accepted), each stamped when handed

    def send(self, msg, timeout=None):
        time.sleep(self.delay_s)
        refused = self.refuse_every and (len(self.handed) + 1) % self.refuse_every == 0
        msg.timestamp = time.monotonic()
        self.handed.append((msg, not refused))
        if refused:
            raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout):
        return None, False


def _drive_sender(bus: _RecordingBus, plans: int, seed: int = 0, how: str = "submit") -> CanSender:
    """Plans handed over faster than a slow bus sends them, with withdrawals (STALE, FAULT) between:
    all to the thread (submit), all sent from this thread for a random bounded time (send, the
    runtime's loop), or either at random."""
    proto = Protocol(False)
    sender = CanSender(proto, lambda: bus, _status(), _gate(proto), backoff_s=(0.001, 0.002))
    sender.start()
    rng = np.random.default_rng(seed)
    for i in range(plans):
        plan = Plan(i, i, 1_767_225_600_000_000_000 + i * 10**8, "OK", _plan(seed=i % 7).points, 0.1, 5.0)
        if how == "send" or (how == "mixed" and rng.random() < 0.5):
            sender.send(plan, proto.pack_plan(plan), time.monotonic(), within_s=float(rng.choice([0.0, 0.005, 0.05])))
        else:
            sender.submit(plan, proto.pack_plan(plan), time.monotonic())
        if rng.random() < 0.15:
            sender.withdraw()
        time.sleep(float(rng.choice([0.0, 0.002, 0.03])))
    time.sleep(0.2)
    sender.stop()
    return sender


@pytest.mark.parametrize("how", ["submit", "send", "mixed"])
def test_every_plan_handed_over_ends_in_exactly_one_count_and_no_counter_jumps(how):
    bus = _RecordingBus(delay_s=0.0003)
    sender = _drive_sender(bus, 200, how=how)
    st = sender.stats
    assert st.plans_ended() == 200
    assert st.plans_sent > 20 and st.plans_withdrawn > 5, st
    if how == "submit":  # the thread cannot keep up: newer plans replace the ones it holds
        assert st.plans_superseded > 10, st
    rx = PlanReceiver(False, max_delta_counter=1)  # AUTOSAR WRONGSEQUENCE on any gap
    plans = [v.plan_seq for m, _ in bus.handed for k, v in rx.feed(m.arbitration_id, bytes(m.data)) if k == "plan"]
    # whole plans only: one begun on the bus is finished before the next, superseded or withdrawn or not
    assert rx.errors == {} and rx.lost_frames == 0
    assert len(plans) == st.plans_sent and plans == sorted(plans)  # never an older plan after a newer one


@pytest.mark.parametrize("how", ["submit", "mixed"])
def test_a_refused_frame_spends_its_counter_and_nothing_else_does(how):
    bus = _RecordingBus(delay_s=0.0003, refuse_every=97)
    sender = _drive_sender(bus, 150, seed=1, how=how)
    st = sender.stats
    assert st.plans_ended() == 150 and st.plans_failed > 0 and st.frames_failed == sum(not ok for _, ok in bus.handed)
    last: dict[int, int] = {}
    for m, _ in bus.handed:  # every frame handed to the driver, sent or refused: counters step by one
        c = m.data[1] & 0x0F
        if m.arbitration_id in last:
            assert c == (last[m.arbitration_id] + 1) % COUNTER_MODULO, hex(m.arbitration_id)
        last[m.arbitration_id] = c
    rx = PlanReceiver(False, max_delta_counter=1)
    for m, ok in bus.handed:
        if ok:
            rx.feed(m.arbitration_id, bytes(m.data))
    assert 0 < rx.errors.get("counter", 0) <= st.frames_failed  # a gap only where a frame was refused


def test_a_control_target_follows_each_sent_plan_at_the_dbc_cycle():
    """At 10 Hz the control target goes out right after each plan; never closer than 0.9 cycles."""
    bus = _RecordingBus(delay_s=0.0)
    proto = Protocol(False)
    sender = CanSender(proto, lambda: bus, _status(), _gate(proto))
    sender.start()
    time.sleep(0.05)
    for i in range(10):
        plan = Plan(i, i, 1_767_225_600_000_000_000, "OK", _plan(seed=1).points, 0.1, 5.0)
        sender.submit(plan, proto.pack_plan(plan), time.monotonic())
        time.sleep(0.1)
    sender.stop()
    control, commit = proto.msgs[proto.roles["control"]].frame_id, proto.msgs[proto.roles["commit"]].frame_id
    times = [(m.arbitration_id, m.timestamp) for m, _ in bus.handed]
    controls = [t for i, t in times if i == control]
    assert min(np.diff(controls)) >= 0.9 * proto.control_cycle_s - 0.005
    followed = 0
    for j, (i, _) in enumerate(times):  # the first frame after a plan's commit is its control target
        if i == commit and j + 1 < len(times):
            followed += times[j + 1][0] == control
    assert followed >= 8 and sender.stats.plans_sent == 10
    stamps = sender.sends.to_list()
    assert [s["plan_seq"] for s in stamps] == list(range(10)) and all(s["control_ns"] >= s["handed_ns"] for s in stamps)


@pytest.mark.parametrize("targets", ["keep", "none"])
def test_an_invalid_plan_leaves_the_targets_with_the_last_valid_plan_or_stops_them(targets):
    """The runtime's INVALID policy on CAN: the INVALID plan's frames go out flagged; its control targets
    never do. keep (last_valid): targets go on from the plan before; none (stop): no more targets."""
    bus = _RecordingBus(delay_s=0.0)
    proto = Protocol(False)
    sender = CanSender(proto, lambda: bus, _status(), _gate(proto))
    sender.start()
    valid = Plan(0, 0, 1_767_225_600_000_000_000, "OK", _plan(seed=1).points, 0.1, 5.0)
    sender.submit(valid, proto.pack_plan(valid), time.monotonic())
    time.sleep(0.25)
    bad = Plan(1, 1, 1_767_225_600_100_000_000, "INVALID", _plan(seed=2).points, 0.1, 5.0)
    sender.submit(bad, proto.pack_plan(bad), time.monotonic(), targets=targets)
    time.sleep(0.05)
    before = sender.stats.controls_sent
    time.sleep(0.3)
    sender.stop()
    assert sender.stats.plans_sent == 2  # both plans' frames: the INVALID one flagged, for monitors
    if targets == "keep":
        assert sender.stats.controls_sent >= before + 2 and sender.last_control["plan_seq"] == 0
        assert sender.last_control["status"] == "OK"
    else:
        assert sender.stats.controls_sent == before and sender.last_control["plan_seq"] == 0
    with pytest.raises(ValueError, match="targets 'all'"):
        sender.submit(valid, [], time.monotonic(), targets="all")


def test_default_bus_is_virtual_without_config(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)

    class A:
        interface = channel = bitrate = data_bitrate = None
        fd = False

    assert bus_kwargs(A) == {"interface": "virtual", "channel": "tiwm"}
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    assert "interface" not in bus_kwargs(A)  # python-can's environment decides


def test_canmon_replays_a_recorded_log(tmp_path):
    proto = Protocol(False)
    log = tmp_path / "plans.asc"
    writer = can.Logger(str(log))
    frames = proto.pack_plan(_plan(1)) + proto.pack_plan(_plan(2))
    frames.append(proto.pack_control(2, "OK", 5.0, 0.1, 0.01, 200.0, clamped=True))
    frames = proto.sealed(frames + _heartbeat(proto, 2, 2, 0.2, 2))
    bad = bytearray(frames[90].data)
    bad[4] ^= 1
    frames[90].data = bytes(bad)
    for i, f in enumerate(frames):
        writer.on_message_received(
            can.Message(timestamp=i * 0.001, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
        )
    writer.stop()
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "tiwm.view.canmon",
            "--replay",
            str(log),
            "--json",
            "--mcap",
            str(tmp_path / "c.mcap"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    lines = [json.loads(x) for x in res.stdout.splitlines()]
    summary = lines[-1]
    assert [x["event"] for x in lines].count("plan") == 1
    # the corrupted frame fails its CRC; the next frame of that message then shows the gap
    assert summary["errors"] == {"crc": 1, "counter": 1, "incomplete": 1} and summary["lost_frames"] == 1
    assert summary["controls"] == 1 and summary["heartbeats"] >= 1

    # the same events in MCAP, as JSON channels with schemas, timed by the frames
    from mcap.reader import make_reader

    with open(tmp_path / "c.mcap", "rb") as f:
        reader = make_reader(f)
        got = [
            (c.topic, s.encoding, c.message_encoding, m.log_time, json.loads(m.data))
            for s, c, m in reader.iter_messages()
        ]
    by_topic = {t: [m for tt, *_, m in got if tt == t] for t in ("/can/plan", "/can/control", "/can/heartbeat")}
    assert {(e, me) for _, e, me, *_ in got} == {("jsonschema", "json")}
    assert [p["plan_seq"] for p in by_topic["/can/plan"]] == [1]  # plan 2 lost its corrupted frame
    assert np.allclose(by_topic["/can/plan"][0]["points"], _plan(1).points, atol=0.01)
    (control,) = by_topic["/can/control"]
    assert control["PLAN_SEQ"] == 2 and control["CLAMPED"] == 1 and abs(control["TARGET_SPEED"] - 5.0) < 0.01
    assert len(by_topic["/can/heartbeat"]) == summary["heartbeats"]
    assert [t for *_, t, _ in got] == sorted(t for *_, t, _ in got)


@pytest.mark.parametrize("fd", [False, True])
def test_cross_process_plans_over_udp_multicast_in_a_private_namespace(fd, tmp_path):
    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    py = sys.executable
    mon_out = tmp_path / "mon.json"
    fd_flag = "--fd" if fd else ""
    script = (
        f"{py} -m tiwm.view.canmon -i udp_multicast -c 239.74.163.2 {fd_flag} --json --duration 4 "
        f"--log {tmp_path}/bus.blf > {mon_out} & MON=$!; sleep 0.5; "
        f"{py} {HERE}/drivers/can_sender_proc.py udp_multicast 239.74.163.2 {'fd' if fd else 'classic'} 10; wait $MON"
    )
    res = run_in_namespace(script)
    assert res.returncode == 0, res.stderr[-3000:]
    sent = json.loads(res.stdout.strip().splitlines()[-1])
    events = [json.loads(x) for x in mon_out.read_text().splitlines()]
    plans = [e for e in events if e["event"] == "plan"]
    summary = events[-1]
    assert len(plans) == 10 and summary["errors"] == {} and summary["lost_frames"] == 0
    assert summary["heartbeats"] > 5
    for got, want in zip(plans, sent["plans"]):
        assert np.allclose(got["points"], want, atol=1e-6)
    # the recorded log decodes offline to the same plans
    res = subprocess.run(
        [py, "-m", "tiwm.view.canmon", "--replay", str(tmp_path / "bus.blf"), "--json"] + (["--fd"] if fd else []),
        capture_output=True,
        text=True,
        timeout=60,
    )
    replayed = [json.loads(x) for x in res.stdout.splitlines()]
    assert [e["plan_seq"] for e in replayed if e["event"] == "plan"] == list(range(10))


def _cantools_frames(proto: Protocol, plan: Plan, counters: dict) -> list[bytes]:
    """The plan's frames encoded by cantools itself, signal by signal, with counters kept in `counters`."""
    from e2e.p11 import e2e_p11_protect

    from tiwm.io.can.protocol import Frame

    r, n, out = proto.roles, len(plan.points), []
    pts = proto.quantize(plan.points)

    def enc(name, values):
        c = counters.get(name, 0)
        counters[name] = (c + 1) % COUNTER_MODULO
        data = bytearray(proto.msgs[name].encode({**values, "CRC": 0, "COUNTER": c}, strict=False))
        e2e_p11_protect(data, proto.data_id[name], increment_counter=False)
        out.append(bytes(data))

    header = {
        "STATUS": proto.codes["STATUS"][plan.status],
        "N_POINTS": n,
        "POINT_DT": plan.point_dt,
        "LATENCY": float(plan.latency_ms),
    }
    if not proto.fd:
        enc(r["header"], proto._clipped(r["header"], {**header, "PLAN_SEQ": plan.plan_seq & 0xFFFF}))
        enc(
            r["source"],
            {"SCENE_SEQ": plan.scene_seq & 0xFFFFF, "CAPTURE_TIME_US": (plan.capture_time_ns // 1000) & 0xFFFFFFFF},
        )
        for i, (x, y) in enumerate(pts):
            enc(r["points"], {"POINT_INDEX": i, "PLAN_SEQ": plan.plan_seq & 0xFF, "X": float(x), "Y": float(y)})
        commit = {"PLAN_SEQ": plan.plan_seq & 0xFFFF}
    else:
        enc(
            r["header"],
            proto._clipped(
                r["header"],
                {
                    **header,
                    "PLAN_SEQ": plan.plan_seq & 0xFFFFFFFF,
                    "SCENE_SEQ": plan.scene_seq & 0xFFFFFFFF,
                    "CAPTURE_TIME_US": plan.capture_time_ns // 1000,
                },
            ),
        )
        k = proto.points_per_frame
        for chunk in range(-(-n // k)):
            values = {"CHUNK_INDEX": chunk, "PLAN_SEQ": plan.plan_seq & 0xFFFF}
            for j in range(k):
                x, y = pts[chunk * k + j] if chunk * k + j < n else (0.0, 0.0)
                values[f"X{j:02d}"], values[f"Y{j:02d}"] = float(x), float(y)
            enc(r["points"], values)
        commit = {"PLAN_SEQ": plan.plan_seq & 0xFFFFFFFF}
    commit["PLAN_CRC"] = plan_crc([Frame(0, d, "") for d in out])
    enc(r["commit"], commit)
    return out


@pytest.mark.parametrize("fd", [False, True])
def test_compiled_packing_is_byte_identical_with_cantools(fd):
    """The packer compiles each message's layout from the DBC; over many random plans (points beyond
    the DBC's range, exact halves of a step, negative values, big sequence numbers) every frame
    equals cantools' own encode of the same values, byte for byte."""
    rng = np.random.default_rng(7)
    proto, counters = Protocol(fd), {}
    for i in range(300):
        pts = rng.normal(0, [1.0, 5.0, 50.0, 400.0][i % 4], (80, 2))
        pts[rng.integers(80)] = rng.integers(-5000, 5000, 2) * 0.005  # exact halves of the 0.01 m step
        plan = Plan(
            int(rng.integers(0, 2**40)),
            int(rng.integers(0, 2**40)),
            int(rng.integers(1, 2**62)),
            ["OK", "LATE", "DEGRADED", "INVALID"][i % 4],
            pts,
            0.1,
            float(rng.uniform(0, 3000)),
        )
        assert [f.data for f in proto.sealed(proto.pack_plan(plan))] == _cantools_frames(proto, plan, counters), i
    for i in range(100):  # the periodic frames too
        args = (
            int(rng.integers(0, 2**40)),
            "OK",
            float(rng.uniform(0, 60)),
            float(rng.uniform(-25, 25)),
            float(rng.uniform(-2, 2)),
            200.0,
        )
        f = proto.seal(proto.pack_control(*args, clamped=bool(i % 2)))
        name = proto.roles["control"]
        c = counters.get(name, 0)
        counters[name] = (c + 1) % COUNTER_MODULO
        values = proto._clipped(
            name,
            {
                "STATUS": 0,
                "PLAN_SEQ": args[0] & (0xFFFFFFFF if fd else 0xFF),
                "TARGET_SPEED": args[2],
                "TARGET_ACCEL": args[3],
                "TARGET_CURVATURE": args[4],
                "CLAMPED": i % 2,
                **({"ACTUATOR_DELAY": 200.0} if fd else {}),
            },
        )
        ref = bytearray(proto.msgs[name].encode({**values, "CRC": 0, "COUNTER": c}, strict=False))
        from e2e.p11 import e2e_p11_protect

        e2e_p11_protect(ref, proto.data_id[name], increment_counter=False)
        assert f.data == bytes(ref)


class _ThreadRecordingBus(_RecordingBus):
    """Also keeps the name of the thread that handed each frame over."""

    def __init__(self, delay_s: float):
        super().__init__(delay_s)
        self.threads: list[str] = []

    def send(self, msg, timeout=None):
        self.threads.append(threading.current_thread().name)
        super().send(msg, timeout)


def _sending(delay_s: float):
    """A started sender on a bus that keeps who handed each frame over, after its first heartbeat;
    a plan and its frames, and how many frames the bus had before it."""
    bus = _ThreadRecordingBus(delay_s)
    proto = Protocol(False)
    sender = CanSender(proto, lambda: bus, _status(), _gate(proto))
    sender.start()
    assert wait_for(lambda: sender.stats.heartbeats_sent > 0, timeout=5.0)
    plan = Plan(0, 0, 1_767_225_600_000_000_000, "OK", _plan(seed=1).points, 0.1, 5.0)
    return bus, proto, sender, plan, proto.pack_plan(plan), len(bus.handed)


def _plan_frames_by(bus: _ThreadRecordingBus, frames, since: int) -> list[str]:
    """The thread that handed over each of the plan's frames, in order (heartbeats left out)."""
    ids = {f.arbitration_id for f in frames}
    return [t for (m, _), t in zip(bus.handed[since:], bus.threads[since:]) if m.arbitration_id in ids]


def test_send_hands_the_frames_over_on_the_callers_thread_and_the_sender_makes_the_control_target():
    bus, proto, sender, plan, frames, n = _sending(delay_s=0.0)
    sender.send(plan, frames, time.monotonic())
    caller = threading.current_thread().name
    assert _plan_frames_by(bus, frames, n) == [caller] * len(frames)  # all of them, before send() returned
    assert sender.stats.plans_sent == 1 and [s["plan_seq"] for s in sender.sends.to_list()] == [0]
    assert wait_for(lambda: sender.stats.controls_sent > 0, timeout=5.0)
    control = proto.msgs[proto.roles["control"]].frame_id
    assert (control, "tiwm-can-tx") in [(m.arbitration_id, t) for (m, _), t in zip(bus.handed[n:], bus.threads[n:])]
    sender.stop()


def test_send_leaves_what_a_slow_bus_has_not_taken_in_time_to_the_sender_thread():
    bus, proto, sender, plan, frames, n = _sending(delay_s=0.002)  # 2 ms a frame: a plan takes over 100 ms
    sender.send(plan, frames, time.monotonic(), within_s=0.01)
    by_caller = len(_plan_frames_by(bus, frames, n))
    assert 1 <= by_caller < len(frames) and sender.stats.plans_sent == 0  # the rest is the thread's
    assert wait_for(lambda: sender.stats.plans_sent == 1, timeout=5.0)
    threads = _plan_frames_by(bus, frames, n)
    assert len(threads) == len(frames) and set(threads[by_caller:]) == {"tiwm-can-tx"}
    rx = PlanReceiver(False, max_delta_counter=1)
    plans = [v for m, _ in bus.handed for k, v in rx.feed(m.arbitration_id, bytes(m.data)) if k == "plan"]
    assert [p.plan_seq for p in plans] == [0] and rx.errors == {}
    sender.stop()


def test_a_plan_begun_on_the_bus_is_finished_before_the_next_even_when_withdrawn():
    """A bus slower than the plans: the loop's 10-ms turns leave rests to the thread, and the next plan
    or a withdrawal must never cut one short (a receiver would drop it as incomplete)."""
    bus, proto, sender, _, _, n = _sending(delay_s=0.001)  # about 85 ms a classic plan
    made = [Plan(i, i, 1_767_225_600_000_000_000 + i * 10**8, "OK", _plan(seed=i).points, 0.1, 5.0) for i in range(12)]
    for plan, frames in [(p, proto.pack_plan(p)) for p in made]:  # packed first: sent back to back
        sender.send(plan, frames, time.monotonic(), within_s=0.01)
        if plan.plan_seq % 4 == 3:
            sender.withdraw()
        if plan.plan_seq % 3 == 2:  # mostly at once, before the thread takes up the rest; now and then not
            time.sleep(0.03)
    assert wait_for(lambda: sender.stats.plans_ended() == 12, timeout=5.0)
    sender.stop()
    rx = PlanReceiver(False, max_delta_counter=1)
    plans = [v.plan_seq for m, _ in bus.handed[n:] for k, v in rx.feed(m.arbitration_id, bytes(m.data)) if k == "plan"]
    assert rx.errors == {} and rx.lost_frames == 0, rx.errors
    assert plans == sorted(plans) and len(plans) == sender.stats.plans_sent >= 3, (plans, sender.stats)


def test_send_on_a_closed_bus_leaves_the_plan_to_the_sender_thread_which_reopens_it():
    kw = {"interface": "virtual", "channel": "tiwm-test-send-closed"}
    listener = can.Bus(**kw)
    proto = Protocol(False)
    sender = CanSender(proto, lambda: open_bus(kw), _status(), _gate(proto), reopen_after=1, backoff_s=(0.01, 0.05))
    sender.start()
    sender.writer._bus.shutdown()  # the bus closes under the sender (interface gone)
    assert wait_for(lambda: sender.stats.reopens >= 1 and sender.writer.is_open, timeout=5.0)
    sender.writer.close()  # closed again, as after a burst of refusals: the loop must not reopen it
    plan = _plan(3)
    sender.send(plan, proto.pack_plan(plan), time.monotonic())
    assert wait_for(lambda: sender.stats.plans_sent == 1, timeout=5.0)
    sender.stop()
    rx = PlanReceiver(False)
    kinds = []
    while (m := listener.recv(0.05)) is not None:
        kinds += [k for k, _ in rx.feed(m.arbitration_id, bytes(m.data))]
    listener.shutdown()
    assert "plan" in kinds and sender.stats.reopens >= 2
