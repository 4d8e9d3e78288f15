"""One stream, one source: the binding and timeline rules of tiwm.runtime.stream, unit by unit."""

from __future__ import annotations

import pytest

from tiwm.io.scene.schema import Header, SceneError
from tiwm.runtime.stream import CONFIRM_SCENES, SILENCE_PERIODS, LiveStream

P = 0.1  # the stream's period, s
T0 = 1_800_000_000 * 10**9


def h(seq: int, t_s: float) -> Header:
    return Header(1, "ego", seq, T0 + round(t_s * 1e9), "m", 1)


def admit(stream: LiveStream, seq: int, t_s: float, source="A", arrival_s=None, wall_s=None) -> str:
    arrival = t_s if arrival_s is None else arrival_s
    wall = T0 + round((t_s if wall_s is None else wall_s) * 1e9)
    return stream.admit(h(seq, t_s), source, arrival, wall, P)


def reason(stream: LiveStream, *args, **kw) -> str:
    with pytest.raises(SceneError) as exc:
        admit(stream, *args, **kw)
    return exc.value.reason


def test_binds_to_the_first_source_and_follows_its_timeline():
    s = LiveStream()
    assert admit(s, 0, 0.0) == "bind" and s.source == "A"
    assert [admit(s, i, i * P) for i in range(1, 5)] == ["continue"] * 4
    assert admit(s, 9, 0.9) == "continue"  # a gap is a continuation; the runtime resets its ring on the gap
    assert reason(s, 9, 0.9) == "replay"  # a duplicate
    assert reason(s, 3, 0.3, arrival_s=0.95) == "replay"  # a re-published older scene
    assert reason(s, 2, 1.0, arrival_s=0.99) == "sequence"  # seq back, time forward: not yet a restart
    assert admit(s, 10, 1.0) == "continue"  # none of that touched the timeline


def test_a_foreign_source_is_rejected_while_the_bound_one_is_alive():
    s = LiveStream()
    admit(s, 0, 0.0)
    assert s.foreign("B", 0.05, P) and s.foreign(None, 0.06, P)  # another entity, and an anonymous one
    assert not s.foreign("A", 0.07, P)
    assert s.conflicts(0.1) == ["B", "anonymous"] and s.conflicts(0.1 + 1.5) == []
    # the bound stream goes silent: others are decoded again and may take over once they agree
    quiet = SILENCE_PERIODS * P + 0.01
    assert not s.foreign("B", quiet, P)
    kinds = [reason(s, 100 + i, 5.0 + i * P, source="B", arrival_s=quiet + i * P) for i in range(CONFIRM_SCENES - 1)]
    assert kinds == ["foreign_source"] * (CONFIRM_SCENES - 1)
    k = CONFIRM_SCENES - 1
    assert admit(s, 100 + k, 5.0 + k * P, source="B", arrival_s=quiet + k * P) == "rebind" and s.source == "B"


def test_a_stepped_back_clock_is_followed_once_the_old_timeline_is_silent_and_five_agree():
    s = LiveStream()
    for i in range(10):
        admit(s, i, 10.0 + i * P, arrival_s=i * P)
    # the publisher's clock steps back by 3 s; its scenes keep their period and arrive at it
    got = [
        admit(s, 10 + i, 7.0 + i * P, arrival_s=1.0 + i * P)
        if i == CONFIRM_SCENES - 1
        else reason(s, 10 + i, 7.0 + i * P, arrival_s=1.0 + i * P)
        for i in range(CONFIRM_SCENES)
    ]
    assert got == ["replay"] * (CONFIRM_SCENES - 1) + ["resync"] and s.counts["resync"] == 1


def test_a_stepped_back_clock_is_followed_though_a_loaded_host_delivers_two_scenes_back_to_back():
    s = LiveStream()
    for i in range(10):
        admit(s, i, 10.0 + i * P, arrival_s=i * P)
    arrivals = [1.0, 1.1, 1.2, 1.2005, 1.4]  # the third scene's delivery was held up by a busy core
    got = [
        admit(s, 10 + i, 7.0 + i * P, arrival_s=a)
        if i == CONFIRM_SCENES - 1
        else reason(s, 10 + i, 7.0 + i * P, arrival_s=a)
        for i, a in enumerate(arrivals)
    ]
    assert got == ["replay"] * (CONFIRM_SCENES - 1) + ["resync"]


def test_replays_interleaved_with_the_live_stream_never_resync():
    """Old scenes in order at the live rate, from the same (anonymous) source: the live stream's
    accepted scenes keep the old timeline alive, so the candidates never win."""
    s = LiveStream()
    for i in range(40):
        admit(s, 100 + i, 10.0 + i * P, source=None, arrival_s=i * P)
        if i >= 10:
            assert reason(s, 100 + i - 10, 10.0 + (i - 10) * P, source=None, arrival_s=i * P + 0.05) == "replay"
    assert s.counts == {"bind": 1, "rebind": 0, "resync": 0, "restart": 0}


def test_a_flood_of_agreeing_scenes_never_resyncs():
    s = LiveStream()
    admit(s, 0, 10.0, arrival_s=0.0)
    for i in range(50):  # a stepped-back timeline, but 100 scenes a second
        assert reason(s, 1 + i, 5.0 + i * P, arrival_s=1.0 + i * 0.01) == "replay"
    assert s.counts["resync"] == 0


def test_a_restarted_counter_is_followed_as_a_restart():
    s = LiveStream()
    for i in range(5):
        admit(s, 500 + i, i * P)
    out = [
        admit(s, i, 1.0 + i * P) if i == CONFIRM_SCENES - 1 else reason(s, i, 1.0 + i * P)
        for i in range(CONFIRM_SCENES)
    ]
    assert out[:-1] == ["sequence"] * (CONFIRM_SCENES - 1) and out[-1] == "restart"


def test_stale_scenes_are_rejected_against_the_wall_clock():
    s = LiveStream(max_age_s=1.0)
    assert reason(s, 0, 0.0, wall_s=1.5) == "stale" and s.source is None  # a stale scene never binds
    assert admit(s, 1, 0.1, wall_s=0.2) == "bind"
    assert LiveStream(max_age_s=None).admit(h(0, 0.0), "A", 0.0, T0 + 10**12, P) == "bind"
