"""What the runtime publishes on Zenoh: tiwm/<vehicle>/plan and tiwm/<vehicle>/status (msgpack)."""

from __future__ import annotations

import msgspec

PLAN_VERSION = 2
STAGES = ("decode", "raster", "encode", "plan", "post", "check", "pack", "send")  # a plan's stages_ms, in order


class PlanMessage(msgspec.Struct, forbid_unknown_fields=True):
    version: int
    plan_seq: int
    scene_seq: int  # frame id: the newest scene in the history
    capture_time_ns: int
    status: str  # OK / DEGRADED / LATE / INVALID (CAN status names)
    points: bytes  # float32 LE (x, y) pairs, m, ego frame of the scene, at dt, 2dt, ...
    headings: bytes  # float32 LE, rad, per point (median method)
    point_dt: float
    latency_ms: float  # scene arrival to plan ready
    frame_age_ms: float  # capture time to plan ready (wall clocks)
    stages_ms: dict[str, float]  # decode, raster, encode, plan, post
    outliers_replaced: int
    bundle_hash: str
    failed_checks: list[str]  # the plan check's findings (status INVALID when any)


class StatusMessage(msgspec.Struct, forbid_unknown_fields=True):
    version: int
    state: str  # INIT WARMING ACTIVE DEGRADED STALE FAULT STOPPED
    time_ns: int
    counters: dict[str, int]
    rejected: dict[str, int]  # by reason
    drop_ratio: float  # smoothed share of scenes missing from the stream (seq gaps)
    bundle_hash: str
    precision: str  # FP32 / INT8 / MIXED / BF16: what the encoder computes in
    last_plan_seq: int
    uptime_s: float
    plan_check: dict[str, int]  # plans that failed each check of the plan check
    gate_clamps: dict[str, int]  # control targets the command gate changed, by what it changed
    limits: dict  # the vehicle limits in force (the limits file's values)
    limits_hash: str
    source: str  # the bound scene source ("zid:eid" of its publisher, or "anonymous"); "" before the first
    source_conflicts: list[str]  # other sources publishing on the scene key within the last second
    engine: str  # openvino or cpu (tiwm.engine)
    engine_detail: str  # why that engine, its float precision, the sessions' build times
    control: dict  # the last control target sent on CAN (after the command gate), {} before the first


_enc = msgspec.msgpack.Encoder()


def encode(msg) -> bytes:
    return _enc.encode(msg)


def decode_plan(data: bytes) -> PlanMessage:
    return msgspec.msgpack.decode(data, type=PlanMessage)


def decode_status(data: bytes) -> StatusMessage:
    return msgspec.msgpack.decode(data, type=StatusMessage)
