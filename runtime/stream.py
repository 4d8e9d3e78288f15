"""One live stream, one source: which scenes on the scene key the runtime plans from.

The rule (docs/architecture.md, "One stream, one source"):
- A source is the publisher's Zenoh entity id (`Sample.source_info`); samples without one share
  the source "anonymous". The runtime binds to the source of the first valid, fresh scene.
- While the bound source is alive (an accepted scene within SILENCE_PERIODS expected periods),
  every other source is rejected as `foreign_source` before it is even decoded, and is reported
  as a source conflict for CONFLICT_WINDOW_S.
- The bound stream's timeline moves forward: a scene continues it when both its seq and its
  capture time are past the newest accepted. A scene whose time is not is a `replay`; one whose
  seq went back while time moved on is `sequence`. Neither touches the ring.
- A new timeline (a clock stepped back, a restarted counter, or another source once the bound
  one is silent) is adopted only when the stream it would leave has been silent for
  SILENCE_PERIODS and CONFIRM_SCENES consecutive scenes agree among themselves: seq +1, capture
  times evenly spaced (within PERIOD_TOLERANCE of their own first spacing, at most MAX_PERIOD_S),
  and arriving, over the run, no faster than ARRIVAL_MIN_SHARE of that (a flood does not; a pair
  that a loaded host delivered back to back does).
- A scene older than `max_age_s` against the wall clock is `stale`, whatever its source.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tiwm.io.scene.schema import Header, SceneError

ANONYMOUS = "anonymous"
SILENCE_PERIODS = 3  # the bound stream is silent after this many expected periods without a scene
CONFIRM_SCENES = 5  # consecutive agreeing scenes that a new timeline needs
PERIOD_TOLERANCE = 0.25  # agreeing scenes are evenly spaced within this share
MAX_PERIOD_S = 2.0
ARRIVAL_MIN_SHARE = 0.5  # ... and arrive, over their run, at least this share of their spacing apart
CONFLICT_WINDOW_S = 1.0  # a foreign source seen this recently is a conflict
NEW_TIMELINE = ("bind", "rebind", "resync", "restart")


@dataclass
class _Candidate:
    seq: int
    time_ns: int
    arrival_s: float


@dataclass
class LiveStream:
    max_age_s: float | None = 1.0
    source: str | None = None  # the bound source
    last_seq: int | None = None
    last_time_ns: int | None = None
    last_accept_s: float | None = None  # arrival (monotonic) of the newest accepted scene
    counts: dict = field(default_factory=lambda: {k: 0 for k in NEW_TIMELINE})
    _runs: dict = field(default_factory=dict)  # source -> agreeing candidate scenes
    _foreign: dict = field(default_factory=dict)  # source -> last arrival while the bound one was alive

    @staticmethod
    def key(source: str | None) -> str:
        return source or ANONYMOUS

    def silent(self, now_s: float, period_s: float) -> bool:
        return self.last_accept_s is None or now_s - self.last_accept_s > SILENCE_PERIODS * period_s

    def foreign(self, source: str | None, now_s: float, period_s: float) -> bool:
        """Whether a sample is another source's while the bound one is alive (rejected undecoded)."""
        key = self.key(source)
        if self.source is None or key == self.source or self.silent(now_s, period_s):
            return False
        self._foreign[key] = now_s
        if len(self._foreign) > 16:  # many ids must not grow memory
            self._foreign.pop(next(iter(self._foreign)))
        return True

    def conflicts(self, now_s: float) -> list[str]:
        """Foreign sources seen within CONFLICT_WINDOW_S (a duplicated node, a replay onto the key)."""
        return [k for k, t in self._foreign.items() if now_s - t <= CONFLICT_WINDOW_S]

    def admit(self, header: Header, source: str | None, arrival_s: float, wall_ns: int, period_s: float) -> str:
        """'continue' or the kind of new timeline it starts (NEW_TIMELINE); raises SceneError to reject."""
        t, seq = header.capture_time_ns, header.seq
        if self.max_age_s is not None and (wall_ns - t) / 1e9 > self.max_age_s:
            raise SceneError(
                "stale",
                f"captured {(wall_ns - t) / 1e9:.3f} s ago (limit {self.max_age_s:g} s)",
                "$.header.capture_time_ns",
            )
        key = self.key(source)
        if self.source is None or self.last_seq is None or self.last_time_ns is None:
            return self._adopt("bind", key, seq, t, arrival_s)
        if key == self.source and seq > self.last_seq and t > self.last_time_ns:
            self._runs.pop(key, None)
            self.last_seq, self.last_time_ns, self.last_accept_s = seq, t, arrival_s
            return "continue"
        if self._agrees(key, seq, t, arrival_s) and self.silent(arrival_s, period_s):
            kind = "rebind" if key != self.source else ("resync" if t <= self.last_time_ns else "restart")
            return self._adopt(kind, key, seq, t, arrival_s)
        if key != self.source:
            raise SceneError("foreign_source", f"source {key} is not the bound {self.source}", "$")
        if t <= self.last_time_ns:
            raise SceneError(
                "replay",
                f"capture time {t} is not after the newest accepted {self.last_time_ns}",
                "$.header.capture_time_ns",
            )
        raise SceneError("sequence", f"seq {seq} is not after the newest accepted {self.last_seq}", "$.header.seq")

    def _agrees(self, key: str, seq: int, t: int, arrival_s: float) -> bool:
        run = self._runs.setdefault(key, [])
        if run:
            last = run[-1]
            spacing_ns = t - last.time_ns
            ref_ns = run[1].time_ns - run[0].time_ns if len(run) > 1 else spacing_ns
            first = run[0]  # the arrival rate over the run, not per gap: a loaded host delivers in pairs
            if not (
                seq == last.seq + 1
                and 0 < spacing_ns <= MAX_PERIOD_S * 1e9
                and abs(spacing_ns - ref_ns) <= PERIOD_TOLERANCE * ref_ns
                and arrival_s - first.arrival_s >= ARRIVAL_MIN_SHARE * (t - first.time_ns) / 1e9
            ):
                run.clear()
        run.append(_Candidate(seq, t, arrival_s))
        del run[:-CONFIRM_SCENES]
        if len(self._runs) > 16:  # many ids must not grow memory
            self._runs.pop(next(k for k in self._runs if k != key))
        return len(run) >= CONFIRM_SCENES

    def _adopt(self, kind: str, key: str, seq: int, t: int, arrival_s: float) -> str:
        self.counts[kind] += 1
        self.source, self.last_seq, self.last_time_ns, self.last_accept_s = key, seq, t, arrival_s
        self._runs.clear()
        self._foreign.pop(key, None)
        return kind
