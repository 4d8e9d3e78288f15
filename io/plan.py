"""What the runtime emits, shared by the runtime, the CAN protocol and the Zenoh messages.

The names are code; the numbers on the wire are the value tables of io/can/tiwm.dbc, which
the CAN protocol reads (a test ties each enum to every table that carries it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class State(StrEnum):
    """The runtime's state machine (docs/architecture.md)."""

    INIT = "INIT"
    WARMING = "WARMING"
    ACTIVE = "ACTIVE"
    DEGRADED = "DEGRADED"
    STALE = "STALE"
    FAULT = "FAULT"
    STOPPED = "STOPPED"


class Status(StrEnum):
    """A plan's, and its control targets', status."""

    OK = "OK"
    WARMING = "WARMING"
    DEGRADED = "DEGRADED"
    LATE = "LATE"
    STALE = "STALE"
    FAULT = "FAULT"
    INVALID = "INVALID"  # the plan failed the plan check (docs/safety.md)


class Precision(StrEnum):
    """What the encoder computes in."""

    FP32 = "FP32"
    INT8 = "INT8"
    MIXED = "MIXED"
    BF16 = "BF16"


class EngineKind(StrEnum):
    """The inference engine in use (tiwm.engine)."""

    CPU = "CPU"
    OPENVINO = "OPENVINO"  # ONNX Runtime's OpenVINO EP
    OPENVINO_NATIVE = "OPENVINO_NATIVE"  # OpenVINO's own runtime on the bundle's ONNX files

    @classmethod
    def of(cls, engine: str) -> EngineKind:
        """The value for a tiwm.engine name ("openvino-native" -> OPENVINO_NATIVE)."""
        return cls(engine.upper().replace("-", "_"))


@dataclass
class Plan:
    plan_seq: int
    scene_seq: int
    capture_time_ns: int
    status: Status
    points: np.ndarray  # [P, 2] metres, ego frame
    point_dt: float
    latency_ms: float

    def standstill(self) -> Plan:
        """This plan's stop, served in its place where it may not be followed: every point at the ego,
        flagged DEGRADED (the command gate brings the car to it within the vehicle limits)."""
        return dataclasses.replace(self, status=Status.DEGRADED, points=np.zeros_like(self.points))
