"""Receiving plans, heartbeats and control targets: every frame's E2E and counter checked, a plan
accepted only whole and intact, every fault counted (as tiwm-canmon and the tests receive)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tiwm.io.can.e2e import COUNTER_MODULO, e2e_check
from tiwm.io.can.protocol import Frame, Protocol, plan_crc
from tiwm.io.plan import Status

MAX_BAD_COUNTERS = 5  # opendbc: a message is invalid after 5 bad counters in a row
MAX_DELTA_COUNTER = 3  # AUTOSAR's MaxDeltaCounter: a step of 2..3 is accepted with the loss counted; more is a
#                        wrong sequence (1 makes every gap a wrong sequence)


@dataclass
class ReceivedPlan:
    plan_seq: int
    status: Status
    points: np.ndarray
    point_dt: float
    latency_ms: float
    scene_seq: int | None
    capture_time_us: int | None
    timestamp: float  # bus timestamp of the commit frame


@dataclass
class _Pending:
    header: dict
    frames: list[bytes]
    points: dict[int, tuple[float, float]] = field(default_factory=dict)
    source: dict | None = None


class PlanReceiver:
    """Checks E2E on every frame and assembles plans; reports every fault as a count.

    feed() returns a list of events: ("plan", ReceivedPlan), ("heartbeat", dict),
    ("control", dict). Faults are counted in `errors` by kind:
      crc, counter (skipped or repeated counter), length, unknown_id, decode, incomplete (a plan
      missing frames), orphan (a plan frame without its header), plan_crc, invalid (a message's
      counter failed MAX_BAD_COUNTERS times in a row)
    `lost_frames` estimates frames missing from counter gaps.
    """

    def __init__(self, fd: bool = False, db=None, max_delta_counter: int = MAX_DELTA_COUNTER):
        self.proto = Protocol(fd, db)
        self.max_delta_counter = max_delta_counter
        self.by_id = {m.frame_id: m for m in self.proto.msgs.values()}
        self.last_counter: dict[str, int] = {}
        self.bad_counter_run: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.lost_frames = 0
        self.frames_ok = 0
        self.plans = 0
        self._pending: _Pending | None = None

    def _error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1

    def _check_counter(self, name: str, counter: int) -> bool:
        last = self.last_counter.get(name)
        self.last_counter[name] = counter
        if last is None:
            return True
        step = (counter - last) % COUNTER_MODULO
        if step == 1:
            self.bad_counter_run[name] = 0
            return True
        self._error("counter")
        run = self.bad_counter_run.get(name, 0) + 1
        self.bad_counter_run[name] = run
        if run == MAX_BAD_COUNTERS:
            self._error("invalid")
        if 1 < step <= self.max_delta_counter:
            self.lost_frames += step - 1
            return True  # frames were lost; this one is new
        return False  # a repeat or a jump: a replayed or out-of-sequence frame is dropped

    def feed(self, arbitration_id: int, data: bytes, timestamp: float = 0.0) -> list[tuple[str, Any]]:
        msg = self.by_id.get(arbitration_id)
        if msg is None:
            self._error("unknown_id")
            return []
        name = msg.name
        if len(data) != msg.length:
            self._error("length")
            return []
        if not e2e_check(data, self.proto.data_id[name]):
            self._error("crc")
            return []
        if not self._check_counter(name, data[1] & 0x0F):
            return []
        self.frames_ok += 1
        try:
            values = msg.decode(data, decode_choices=False)
        except Exception:  # cantools raises several types for undecodable bytes
            self._error("decode")
            return []
        r = self.proto.roles
        if name in r["heartbeat"]:
            return [("heartbeat", {"message": name, **values})]
        if name == r["control"]:
            return [("control", values)]
        if name == r["header"]:
            if self._pending is not None:
                self._error("incomplete")
            self._pending = _Pending(values, [data])
            return []
        pending = self._pending
        if pending is None:
            self._error("orphan")  # a plan frame whose header was lost or rejected
            return []
        if name == r["source"]:
            pending.source = values
            pending.frames.append(data)
            return []
        if name == r["points"]:
            pending.frames.append(data)
            k = self.proto.points_per_frame
            if not self.proto.fd:
                if values["PLAN_SEQ"] != pending.header["PLAN_SEQ"] & 0xFF:
                    self._error("incomplete")
                    self._pending = None
                    return []
                pending.points[int(values["POINT_INDEX"])] = (values["X"], values["Y"])
            else:
                chunk = int(values["CHUNK_INDEX"])
                for j in range(k):
                    pending.points[chunk * k + j] = (values[f"X{j:02d}"], values[f"Y{j:02d}"])
            return []
        if name == r["commit"]:
            self._pending = None
            n = int(pending.header["N_POINTS"])
            mask = 0xFFFFFFFF if self.proto.fd else 0xFFFF
            if values["PLAN_SEQ"] != pending.header["PLAN_SEQ"] & mask or any(
                i not in pending.points for i in range(n)
            ):
                self._error("incomplete")
                return []
            if values["PLAN_CRC"] != plan_crc([Frame(0, d, "") for d in pending.frames]):
                self._error("plan_crc")
                return []
            h = pending.header
            src = pending.source or h
            self.plans += 1
            plan = ReceivedPlan(
                plan_seq=int(h["PLAN_SEQ"]),
                status=self.proto.names["STATUS"][int(h["STATUS"])],
                points=np.array([pending.points[i] for i in range(n)], np.float64).reshape(n, 2),
                point_dt=float(h["POINT_DT"]),
                latency_ms=float(h["LATENCY"]),
                scene_seq=int(src["SCENE_SEQ"]) if "SCENE_SEQ" in src else None,
                capture_time_us=int(src["CAPTURE_TIME_US"]) if "CAPTURE_TIME_US" in src else None,
                timestamp=timestamp,
            )
            return [("plan", plan)]
        return []
