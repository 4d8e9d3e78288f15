"""The CAN trajectory protocol: io/can/tiwm.dbc is the source of truth, read by cantools.

Every frame is protected by AUTOSAR E2E Profile 11 (the profile AUTOSAR defines for CAN),
DataIDMode BOTH, header at offset 0: byte 0 is the CRC-8 SAE J1850 over the 16-bit data ID
(low byte, then high byte) and bytes 1..DLC-1; bits 8..11 hold the 4-bit counter (0..14, one
per message). The data IDs are the DBC attribute E2EDataID. The CRC is computed and checked by
`autosar-e2e` (an independent implementation of the AUTOSAR E2E library, with a C core).

A plan is a header, (classic only) a source frame, the point frames and a commit frame.
The commit carries a CRC-32 (IEEE 802.3, zlib.crc32) over bytes 1..DLC-1 of every earlier
frame of the plan, in send order, with the counter nibble (low 4 bits of byte 1) set to 0.
A receiver accepts a plan only when every frame arrived intact and that CRC matches.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from importlib import resources

import cantools
import numpy as np
from e2e.p11 import E2E_P11_DATAID_BOTH, e2e_p11_check, e2e_p11_protect

COUNTER_MODULO = 15  # Profile 11: counter values 0..14
MAX_BAD_COUNTERS = 5  # opendbc: a message is invalid after 5 bad counters in a row
MAX_DELTA_COUNTER = 3  # a step of 2..3 is accepted with the loss counted; more is a wrong sequence
STATUS = ("OK", "WARMING", "DEGRADED", "LATE", "STALE", "FAULT", "INVALID")
STATE = ("INIT", "WARMING", "ACTIVE", "DEGRADED", "STALE", "FAULT", "STOPPED")
PRECISION = ("FP32", "INT8", "MIXED", "BF16")
ENGINE = ("CPU", "OPENVINO")

# Message roles per set. The layouts come from the DBC; only the names are code.
MESSAGE_SETS = {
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


class ProtocolError(ValueError):
    pass


def dbc_path():
    return resources.files("tiwm.io.can") / "tiwm.dbc"


def load_database():
    with resources.as_file(dbc_path()) as path:
        return cantools.database.load_file(str(path), strict=True)


def e2e_protect(data: bytearray, data_id: int) -> None:
    """Write the Profile 11 CRC into byte 0 (the counter is already in place)."""
    e2e_p11_protect(data, data_id, data_id_mode=E2E_P11_DATAID_BOTH, increment_counter=False)


def e2e_check(data: bytes, data_id: int) -> bool:
    """The Profile 11 check of a received frame."""
    return e2e_p11_check(bytearray(data), data_id, data_id_mode=E2E_P11_DATAID_BOTH)


@dataclass
class Plan:
    plan_seq: int
    scene_seq: int
    capture_time_ns: int
    status: str
    points: np.ndarray  # [P, 2] metres, ego frame
    point_dt: float
    latency_ms: float


@dataclass
class Frame:
    arbitration_id: int
    data: bytes
    name: str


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
        for role, names in self.roles.items():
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
        self.layouts = {name: Layout(m) for name, m in self.msgs.items()}
        self.counters = {name: 0 for name in self.msgs}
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

    # --- framing ----------------------------------------------------------------------------
    def frame(self, name: str, values: dict) -> Frame:
        """One frame: values (clipped to the DBC's ranges by the callers), the counter, then the CRC."""
        counter = self.counters[name]
        self.counters[name] = (counter + 1) % COUNTER_MODULO
        data = self.layouts[name].pack({**values, "COUNTER": counter})
        e2e_protect(data, self.data_id[name])
        return Frame(self.msgs[name].frame_id, bytes(data), name)

    def frames(self, name: str, names: tuple[str, ...], values: np.ndarray) -> list[Frame]:
        """len(values) frames of one message in one go (the plan's point frames), each with its own
        counter: values [n, len(names)], the counter column added here."""
        n = len(values)
        first = self.counters[name]
        self.counters[name] = (first + n) % COUNTER_MODULO
        layout, data_id, frame_id = self.layouts[name], self.data_id[name], self.msgs[name].frame_id
        counters = ((first + np.arange(n)) % COUNTER_MODULO)[:, None]
        buf = layout.pack_many((*names, "COUNTER"), np.hstack([values, counters]))
        view, size, out = memoryview(buf), layout.length, []
        for i in range(n):
            chunk = view[i * size : (i + 1) * size]
            e2e_protect(chunk, data_id)
            out.append(Frame(frame_id, bytes(chunk), name))
        return out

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
        status = STATUS.index(plan.status)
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
            "STATUS": STATUS.index(status),
            "PLAN_SEQ": plan_seq & (0xFFFFFFFF if self.fd else 0xFF),
            "TARGET_SPEED": float(speed),
            "TARGET_ACCEL": float(accel),
            "TARGET_CURVATURE": float(curvature),
            "CLAMPED": int(clamped),
        }
        if self.fd:
            values["ACTUATOR_DELAY"] = float(actuator_delay_ms)
        return self.frame(name, self._clipped(name, values))

    def pack_heartbeat(
        self,
        state: str,
        received: int,
        rejected: int,
        plans_sent: int,
        deadline_misses: int,
        bundle_hash: str,
        precision: str,
        uptime_s: float,
        gate_clamps: int = 0,
        limits_hash: str = "",
        source_conflict: bool = False,
        engine: str = "CPU",
    ) -> list[Frame]:
        common = {
            "STATE": STATE.index(state),
            "BUNDLE_HASH": int(bundle_hash[:8] or "0", 16),
            "PRECISION": PRECISION.index(precision),
            "LIMITS_HASH": int(limits_hash[:8] or "0", 16),
            "SOURCE_CONFLICT": int(source_conflict),
            "ENGINE": ENGINE.index(engine),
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


# --- receiving ---------------------------------------------------------------------------------
@dataclass
class ReceivedPlan:
    plan_seq: int
    status: str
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

    def __init__(self, fd: bool = False, db=None):
        self.proto = Protocol(fd, db)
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
        if 1 < step <= MAX_DELTA_COUNTER:
            self.lost_frames += step - 1
            return True  # frames were lost; this one is new
        return False  # a repeat or a jump: a replayed or out-of-sequence frame is dropped

    def feed(self, arbitration_id: int, data: bytes, timestamp: float = 0.0) -> list[tuple[str, object]]:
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
                status=STATUS[int(h["STATUS"])],
                points=np.array([pending.points[i] for i in range(n)], np.float64).reshape(n, 2),
                point_dt=float(h["POINT_DT"]),
                latency_ms=float(h["LATENCY"]),
                scene_seq=int(src["SCENE_SEQ"]) if "SCENE_SEQ" in src else None,
                capture_time_us=int(src["CAPTURE_TIME_US"]) if "CAPTURE_TIME_US" in src else None,
                timestamp=timestamp,
            )
            return [("plan", plan)]
        return []


# --- bus load ----------------------------------------------------------------------------------
def frame_time_s(dlc: int, fd: bool, bitrate: int, data_bitrate: int) -> float:
    """Worst-case on-wire time of one standard-ID frame, stuff bits included.

    Classic: 8n + 47 bits plus worst-case stuffing floor((34 + 8n - 1) / 4) (Davis et al. 2007).
    FD (ISO): ~29 bits at the nominal rate (arbitration, ACK, EOF, IFS; stuffing counted);
    ESI, DLC, data, stuff count and CRC (17 or 21 bits plus fixed stuff bits) at the data rate,
    with worst-case dynamic stuffing of a quarter over DLC and data.
    """
    if not fd:
        bits = 8 * dlc + 47 + (34 + 8 * dlc - 1) // 4
        return bits / bitrate
    crc_bits = 17 if dlc <= 16 else 21
    data_bits = 1 + 4 + 8 * dlc
    data_phase = data_bits + data_bits // 4 + 4 + crc_bits + math.ceil(crc_bits / 4) + 1
    return 29 / bitrate + data_phase / data_bitrate


def bus_load(
    fd: bool, replan_hz: float, bitrate: int = 500_000, data_bitrate: int = 2_000_000, points: int = 80, db=None
) -> dict:
    """Bus utilisation of the protocol at a replanning rate (heartbeat and control at their DBC cycles)."""
    proto = Protocol(fd, db)
    r = proto.roles
    busy = 0.0
    for name in (*r["heartbeat"], r["control"]):
        cycle = proto.msgs[name].cycle_time
        busy += (1000.0 / cycle) * frame_time_s(proto.msgs[name].length, fd, bitrate, data_bitrate)
    plan_frames = [r["header"]] + ([r["source"]] if r["source"] else [])
    plan_frames += [r["points"]] * math.ceil(points / proto.points_per_frame) + [r["commit"]]
    plan_s = sum(frame_time_s(proto.msgs[n].length, fd, bitrate, data_bitrate) for n in plan_frames)
    busy += replan_hz * plan_s
    return {
        "fd": fd,
        "replan_hz": replan_hz,
        "bitrate": bitrate,
        "data_bitrate": data_bitrate if fd else None,
        "frames_per_plan": len(plan_frames),
        "plan_ms": plan_s * 1e3,
        "load": busy,
    }
