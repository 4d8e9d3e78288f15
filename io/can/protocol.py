"""The CAN trajectory protocol: io/can/tiwm.dbc is the source of truth, read by cantools.

Every frame is protected by AUTOSAR E2E Profile 11 (tiwm.io.can.e2e); the data IDs are the DBC
attribute E2EDataID. The numbers of the value tables (STATUS, STATE, PRECISION, ENGINE) are read
from the DBC too; the names are the enums of tiwm.io.plan.

A plan is a header, (classic only) a source frame, the point frames and a commit frame.
The commit carries a CRC-32 (IEEE 802.3, zlib.crc32) over bytes 1..DLC-1 of every earlier
frame of the plan, in send order, with the counter nibble (low 4 bits of byte 1) set to 0.
A receiver accepts a plan only when every frame arrived intact and that CRC matches.

Packing and sealing are apart. `pack_*` fill every signal but the E2E header (counter 0, CRC 0),
so a plan can be packed on the planning loop's thread; `seal` gives a frame its message's next
alive counter and its CRC, and is called by the sender as it hands the frame to the bus. A plan
that is never sent consumes no counter, and the counters a receiver sees never jump except over
a frame the bus refused (the plan CRC leaves the counter nibble out, so it is fixed at packing).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from importlib import resources
from typing import Any

import cantools
import numpy as np

from tiwm.errors import TiwmError
from tiwm.io.can.e2e import COUNTER_MODULO, e2e_protect
from tiwm.io.plan import EngineKind, Plan, Precision, State, Status

# each value table's signal and the enum that names its entries
VALUE_TABLES = {"STATUS": Status, "STATE": State, "PRECISION": Precision, "ENGINE": EngineKind}

# Message roles per set. The layouts come from the DBC; only the names are code.
MESSAGE_SETS: dict[bool, dict[str, Any]] = {
    False: {
        "control": "TIWM_CONTROL_TARGET",
        "heartbeat": ("TIWM_HEARTBEAT", "TIWM_HEARTBEAT_INFO", "TIWM_HEARTBEAT_CONFIG"),
        "header": "TIWM_PLAN_HEADER",
        "source": "TIWM_PLAN_SOURCE",
        "points": "TIWM_PLAN_POINT",
        "commit": "TIWM_PLAN_COMMIT",
    },
    True: {
        "control": "TIWM_FD_CONTROL_TARGET",
        "heartbeat": ("TIWM_FD_HEARTBEAT",),
        "header": "TIWM_FD_PLAN_HEADER",
        "source": None,
        "points": "TIWM_FD_PLAN_POINTS",
        "commit": "TIWM_FD_PLAN_COMMIT",
    },
}


class ProtocolError(TiwmError, ValueError):
    pass


def dbc_path():
    return resources.files("tiwm.io.can") / "tiwm.dbc"


def load_database():
    with resources.as_file(dbc_path()) as path:
        return cantools.database.load_file(str(path), strict=True)


@dataclass
class Frame:
    arbitration_id: int
    data: bytes  # unsealed (counter 0, CRC 0) until Protocol.seal
    name: str


@dataclass
class Heartbeat:
    """What the heartbeat frames carry (the runtime's loop keeps most of it current; the sender adds
    its own counts when it packs one)."""

    state: State = State.INIT
    received: int = 0
    rejected: int = 0
    deadline_misses: int = 0
    bundle_hash: str = ""
    precision: Precision = Precision.FP32
    limits_hash: str = ""
    source_conflict: bool = False
    engine: EngineKind = EngineKind.CPU


class Layout:
    """One message's signals compiled from the DBC once: the raw value of each field is put at its
    bit position with integer arithmetic, exactly as cantools' encode does (round half to even of
    (value - offset) / scale, two's complement in the field), without its per-call overhead."""

    def __init__(self, msg):
        self.name, self.length = msg.name, msg.length
        self.words = -(-msg.length // 8)
        self.fields = {}
        for sig in msg.signals:
            if sig.byte_order != "little_endian" or sig.is_float or sig.multiplexer_ids:
                raise ProtocolError(f"{msg.name}.{sig.name}: only plain little-endian integer signals are packed")
            scaled = type(sig.conversion).__name__ == "LinearConversion"
            self.fields[sig.name] = (sig.start, sig.length, (1 << sig.length) - 1, scaled, sig.scale, sig.offset)
        self._compiled: dict = {}

    def pack(self, values: dict) -> bytearray:
        """One frame, CRC byte 0 left to the caller."""
        word = 0
        for name, value in values.items():
            start, _, mask, scaled, scale, offset = self.fields[name]
            raw = round((value - offset) / scale) if scaled else round(value)
            word |= (raw & mask) << start
        return bytearray(word.to_bytes(self.length, "little"))

    def pack_many(self, names: tuple[str, ...], values: np.ndarray) -> bytearray:
        """len(values) frames at once: values [n, len(names)], one column per signal; n * length bytes."""
        start, length, mask, scaled, scale, offset = self._columns(names)
        v = np.asarray(values, np.float64)
        raw = np.where(scaled, np.round((v - offset) / scale), v).astype(np.int64)
        raw = (raw & mask).astype(np.uint64)
        words = np.zeros((len(v), self.words), np.uint64)
        word, bit = start // 64, (start % 64).astype(np.uint64)
        for w in np.unique(word):
            cols = word == w
            words[:, w] = np.bitwise_or.reduce(raw[:, cols] << bit[cols], axis=1)
            spill = cols & (start % 64 + length > 64)  # a field crossing into the next 64-bit word
            if spill.any():
                words[:, w + 1] |= np.bitwise_or.reduce(raw[:, spill] >> (np.uint64(64) - bit[spill]), axis=1)
        data = words.astype("<u8").view(np.uint8).reshape(len(v), self.words * 8)[:, : self.length]
        return bytearray(data.tobytes())

    def _columns(self, names: tuple[str, ...]):
        if names not in self._compiled:
            f = [self.fields[n] for n in names]
            self._compiled[names] = (
                np.array([x[0] for x in f]),
                np.array([x[1] for x in f]),
                np.array([x[2] for x in f], np.int64),
                np.array([x[3] for x in f]),
                np.array([x[4] for x in f], np.float64),
                np.array([x[5] for x in f], np.float64),
            )
        return self._compiled[names]


def _value_tables(messages) -> tuple[dict, dict]:
    """From the DBC's value tables: each table's code by name, and its enum member by code. Every
    message that carries a table must agree with the others, and name every member of its enum."""
    codes: dict[str, dict[str, int]] = {}
    for msg in messages:
        for sig in msg.signals:
            enum = VALUE_TABLES.get(sig.name)
            if enum is None or not sig.choices:
                continue
            table = {str(label): int(code) for code, label in sig.choices.items()}
            if set(table) != {m.value for m in enum}:
                raise ProtocolError(
                    f"{msg.name}.{sig.name}: the DBC's values {sorted(table)} do not name "
                    f"{enum.__name__}'s {[m.value for m in enum]}"
                )
            if codes.setdefault(sig.name, table) != table:
                raise ProtocolError(f"{msg.name}.{sig.name}: its value table differs from another message's")
    missing = set(VALUE_TABLES) - set(codes)
    if missing:
        raise ProtocolError(f"the DBC has no value table for {sorted(missing)}")
    names = {t: {code: VALUE_TABLES[t](label) for label, code in table.items()} for t, table in codes.items()}
    return codes, names


def _clip_to(signal, value: float) -> float:
    lo = signal.minimum if signal.minimum is not None else -math.inf
    hi = signal.maximum if signal.maximum is not None else math.inf
    return min(max(value, lo), hi)


class Protocol:
    """Packs plans, control targets and heartbeats into E2E-protected frames, from the DBC."""

    def __init__(self, fd: bool = False, db=None):
        self.fd = fd
        self.db = db or load_database()
        self.roles = MESSAGE_SETS[fd]
        self.msgs = {}
        for names in self.roles.values():
            for name in names if isinstance(names, tuple) else (names,):
                if name is not None:
                    self.msgs[name] = self.db.get_message_by_name(name)
        for msg in self.msgs.values():
            crc_sig, cnt_sig = msg.get_signal_by_name("CRC"), msg.get_signal_by_name("COUNTER")
            if (crc_sig.start, crc_sig.length, cnt_sig.start, cnt_sig.length) != (0, 8, 8, 4):
                raise ProtocolError(f"{msg.name}: E2E signals must be CRC 0|8 and COUNTER 8|4 in the DBC")
            if msg.is_fd != fd:
                raise ProtocolError(f"{msg.name}: frame format does not match the {'FD' if fd else 'classic'} set")
        self.data_id = {name: int(m.dbc.attributes["E2EDataID"].value) for name, m in self.msgs.items()}
        self.codes, self.names = _value_tables(self.msgs.values())
        self.layouts = {name: Layout(m) for name, m in self.msgs.items()}
        self.counters = {name: 0 for name in self.msgs}  # the next alive counter of each message (seal)
        self.control_cycle_s = self._cycle_s(self.roles["control"])
        self.heartbeat_cycle_s = self._cycle_s(self.roles["heartbeat"][0])
        pts = self.msgs[self.roles["points"]]
        self.points_per_frame = sum(1 for s in pts.signals if s.name.startswith("X"))
        self._point_scale = pts.get_signal_by_name("X" if not fd else "X00").scale
        xs = pts.get_signal_by_name("X" if not fd else "X00")
        self._point_raw_limits = (xs.minimum, xs.maximum)
        self._fd_point_names = (
            "CHUNK_INDEX",
            "PLAN_SEQ",
            *(f"{a}{j:02d}" for j in range(self.points_per_frame) for a in "XY"),
        )

    def _cycle_s(self, name: str) -> float:
        cycle_ms = self.msgs[name].cycle_time
        if not cycle_ms:
            raise ProtocolError(f"{name}: the DBC gives it no GenMsgCycleTime")
        return cycle_ms / 1000.0

    # --- framing ----------------------------------------------------------------------------
    def frame(self, name: str, values: dict) -> Frame:
        """One unsealed frame: values (clipped to the DBC's ranges by the callers), counter and CRC 0."""
        return Frame(self.msgs[name].frame_id, bytes(self.layouts[name].pack(values)), name)

    def frames(self, name: str, names: tuple[str, ...], values: np.ndarray) -> list[Frame]:
        """len(values) unsealed frames of one message in one go (the plan's point frames):
        values [n, len(names)]."""
        layout, frame_id, size = self.layouts[name], self.msgs[name].frame_id, self.layouts[name].length
        buf = bytes(layout.pack_many(names, values))
        return [Frame(frame_id, buf[i * size : (i + 1) * size], name) for i in range(len(values))]

    def seal(self, frame: Frame) -> Frame:
        """The frame with its message's next alive counter and its E2E CRC: call it once per frame,
        as the frame goes to the bus."""
        counter = self.counters[frame.name]
        self.counters[frame.name] = (counter + 1) % COUNTER_MODULO
        data = bytearray(frame.data)
        data[1] = (data[1] & 0xF0) | counter
        e2e_protect(data, self.data_id[frame.name])
        return Frame(frame.arbitration_id, bytes(data), frame.name)

    def sealed(self, frames: list[Frame]) -> list[Frame]:
        """Every frame sealed in order, as a bus would carry them (tools and tests)."""
        return [self.seal(f) for f in frames]

    def _clipped(self, name: str, values: dict) -> dict:
        msg = self.msgs[name]
        return {k: _clip_to(msg.get_signal_by_name(k), v) if isinstance(v, float) else v for k, v in values.items()}

    def quantize(self, points: np.ndarray) -> np.ndarray:
        """Points as they will arrive: rounded to the DBC's resolution and clipped to its range."""
        lo, hi = self._point_raw_limits
        return np.clip(np.round(np.asarray(points, np.float64) / self._point_scale) * self._point_scale, lo, hi)

    # --- plans ------------------------------------------------------------------------------
    def pack_plan(self, plan: Plan) -> list[Frame]:
        r = self.roles
        n = len(plan.points)
        status = self.codes["STATUS"][plan.status]
        pts = self.quantize(plan.points)
        if not self.fd:
            frames = [
                self.frame(
                    r["header"],
                    self._clipped(
                        r["header"],
                        {
                            "STATUS": status,
                            "N_POINTS": n,
                            "PLAN_SEQ": plan.plan_seq & 0xFFFF,
                            "POINT_DT": plan.point_dt,
                            "LATENCY": float(plan.latency_ms),
                        },
                    ),
                ),
                self.frame(
                    r["source"],
                    {
                        "SCENE_SEQ": plan.scene_seq & 0xFFFFF,
                        "CAPTURE_TIME_US": (plan.capture_time_ns // 1000) & 0xFFFFFFFF,
                    },
                ),
            ]
            values = np.column_stack([np.arange(n), np.full(n, plan.plan_seq & 0xFF), pts])
            frames += self.frames(r["points"], ("POINT_INDEX", "PLAN_SEQ", "X", "Y"), values)
            commit = {"PLAN_SEQ": plan.plan_seq & 0xFFFF}
        else:
            frames = [
                self.frame(
                    r["header"],
                    self._clipped(
                        r["header"],
                        {
                            "STATUS": status,
                            "N_POINTS": n,
                            "POINT_DT": plan.point_dt,
                            "PLAN_SEQ": plan.plan_seq & 0xFFFFFFFF,
                            "SCENE_SEQ": plan.scene_seq & 0xFFFFFFFF,
                            "CAPTURE_TIME_US": plan.capture_time_ns // 1000,
                            "LATENCY": float(plan.latency_ms),
                        },
                    ),
                )
            ]
            k = self.points_per_frame
            chunks = math.ceil(n / k)
            values = np.zeros((chunks, 2 + 2 * k))
            values[:, 0], values[:, 1] = np.arange(chunks), plan.plan_seq & 0xFFFF
            grid = np.zeros((chunks * k, 2))
            grid[:n] = pts
            values[:, 2:] = grid.reshape(chunks, 2 * k)  # X00, Y00, X01, Y01, ... as _fd_point_names
            frames += self.frames(r["points"], self._fd_point_names, values)
            commit = {"PLAN_SEQ": plan.plan_seq & 0xFFFFFFFF}
        commit["PLAN_CRC"] = plan_crc(frames)
        frames.append(self.frame(r["commit"], commit))
        return frames

    def control_resolution(self) -> dict[str, float]:
        """The wire's step of each control signal (the DBC's scale), for the command gate."""
        msg = self.msgs[self.roles["control"]]
        return {k: msg.get_signal_by_name(f"TARGET_{k.upper()}").scale for k in ("speed", "accel", "curvature")}

    def pack_control(
        self,
        plan_seq: int,
        status: str,
        speed: float,
        accel: float,
        curvature: float,
        actuator_delay_ms: float,
        clamped: bool = False,
    ) -> Frame:
        name = self.roles["control"]
        values = {
            "STATUS": self.codes["STATUS"][status],
            "PLAN_SEQ": plan_seq & (0xFFFFFFFF if self.fd else 0xFF),
            "TARGET_SPEED": float(speed),
            "TARGET_ACCEL": float(accel),
            "TARGET_CURVATURE": float(curvature),
            "CLAMPED": int(clamped),
        }
        if self.fd:
            values["ACTUATOR_DELAY"] = float(actuator_delay_ms)
        return self.frame(name, self._clipped(name, values))

    def pack_heartbeat(self, beat: Heartbeat, *, plans_sent: int, uptime_s: float, gate_clamps: int) -> list[Frame]:
        c = self.codes
        received, rejected, deadline_misses = beat.received, beat.rejected, beat.deadline_misses
        common = {
            "STATE": c["STATE"][beat.state],
            "BUNDLE_HASH": int(beat.bundle_hash[:8] or "0", 16),
            "PRECISION": c["PRECISION"][beat.precision],
            "LIMITS_HASH": int(beat.limits_hash[:8] or "0", 16),
            "SOURCE_CONFLICT": int(beat.source_conflict),
            "ENGINE": c["ENGINE"][beat.engine],
        }
        if self.fd:
            m = 0xFFFFFFFF
            name = self.roles["heartbeat"][0]
            return [
                self.frame(
                    name,
                    self._clipped(
                        name,
                        {
                            **common,
                            "SCENES_RECEIVED": received & m,
                            "SCENES_REJECTED": rejected & m,
                            "PLANS_SENT": plans_sent & m,
                            "DEADLINE_MISSES": deadline_misses & m,
                            "UPTIME": float(uptime_s),
                            "GATE_CLAMPS": gate_clamps & m,
                            "SOURCE_CONFLICT": common["SOURCE_CONFLICT"],
                            "ENGINE": common["ENGINE"],
                        },
                    ),
                )
            ]
        m = 0xFFFF
        hb, info, config = self.roles["heartbeat"]
        return [
            self.frame(
                hb,
                {
                    "STATE": common["STATE"],
                    "SCENES_RECEIVED": received & m,
                    "SCENES_REJECTED": rejected & m,
                    "PLANS_SENT": plans_sent & m,
                },
            ),
            self.frame(
                info,
                {
                    "PRECISION": common["PRECISION"],
                    "FD": 0,
                    "DEADLINE_MISSES": deadline_misses & m,
                    "BUNDLE_HASH": common["BUNDLE_HASH"],
                },
            ),
            self.frame(
                config,
                {
                    "GATE_CLAMPS": gate_clamps & m,
                    "LIMITS_HASH": common["LIMITS_HASH"],
                    "SOURCE_CONFLICT": common["SOURCE_CONFLICT"],
                    "ENGINE": common["ENGINE"],
                },
            ),
        ]


def plan_crc(frames: list[Frame]) -> int:
    """CRC-32 over bytes 1..n-1 of each frame, with the counter nibble zeroed."""
    value = 0
    for f in frames:
        body = bytearray(f.data[1:])
        body[0] &= 0xF0
        value = zlib.crc32(body, value)
    return value
