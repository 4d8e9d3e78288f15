"""Vehicle limits: a versioned TOML (or JSON) file, validated with the path of every bad field.

The defaults (`vehicle_limits.toml` beside this module) are conservative passenger-car values;
their sources are named in the file and in docs/safety.md.
"""

from __future__ import annotations

import hashlib
import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from tiwm.errors import TiwmError

LIMITS_FORMAT = "tiwm-vehicle-limits"
LIMITS_VERSION = 2  # 2: [steering] replaced [curvature], whose limits now follow from it
DEFAULT_LIMITS = "vehicle_limits.toml"

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]


class LimitsError(TiwmError, ValueError):
    """A limits file that is missing, malformed or inconsistent; the message names the field."""


class Speed(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    max_mps: Positive


class Longitudinal(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    speed_mps: tuple[NonNegative, ...]
    accel_max_mps2: tuple[Positive, ...]
    decel_max_mps2: tuple[Positive, ...]
    jerk_max_mps3: tuple[Positive, ...]

    def __post_init__(self):
        n = len(self.speed_mps)
        if n == 0 or any(b <= a for a, b in zip(self.speed_mps, self.speed_mps[1:])):
            raise ValueError("speed_mps must be one or more strictly increasing anchors")
        for name in ("accel_max_mps2", "decel_max_mps2", "jerk_max_mps3"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} values for {n} speed anchors")

    def at(self, speed: float) -> tuple[float, float, float]:
        """(acceleration, deceleration, jerk) limits at `speed`, interpolated between anchors."""
        s = self.speed_mps
        return (
            float(np.interp(speed, s, self.accel_max_mps2)),
            float(np.interp(speed, s, self.decel_max_mps2)),
            float(np.interp(speed, s, self.jerk_max_mps3)),
        )


class Lateral(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    accel_max_mps2: Positive
    jerk_max_mps3: Positive
    min_speed_mps: Positive = 1.0  # below it, the speed-dependent limits use this speed


class Steering(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The bicycle model's steering: the curvature limits follow from it (curvature = tan(angle) / wheelbase)."""

    wheelbase_m: Positive
    angle_max_rad: Annotated[float, msgspec.Meta(gt=0, lt=1.5)]
    rate_max_rad_s: Positive

    @property
    def curvature_max(self) -> float:
        return math.tan(self.angle_max_rad) / self.wheelbase_m

    @property
    def curvature_rate_max(self) -> float:
        """d(tan(angle) / wheelbase)/dt is at least rate / wheelbase: the bound at every angle."""
        return self.rate_max_rad_s / self.wheelbase_m


class Actuator(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    delay_s: Annotated[float, msgspec.Meta(ge=0, le=2.0)]


class Smoother(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The velocity smoother's limits (tiwm.runtime.smoother): how it takes the ego to the plan's speed."""

    accel_mps2: Positive = 1.0
    decel_mps2: Positive = 2.5
    engage_mps: NonNegative = 0.25
    replan_deviation_mps: NonNegative = 1.0  # the model's timing is kept while its start is this close


class PlanCheck(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    window_s: Positive
    speed_max_mps: Positive
    accel_max_mps2: Positive
    decel_max_mps2: Positive
    jerk_max_mps3: Positive
    lateral_accel_max_mps2: Positive
    heading_jump_max_rad: Positive
    heading_min_speed_mps: NonNegative
    deviation_max_m: Positive
    deviation_horizon_s: Positive
    # Autoware's planning validator (planning_validator.param.yaml), on the points at least
    # VALIDATOR_SPACING_M apart; the ego's measured speed where the scene source knows it
    interval_max_m: Positive
    relative_angle_max_rad: Positive
    curvature_max_per_m: Positive
    steering_rate_max_rad_s: Positive
    velocity_deviation_max_mps: Positive
    distance_deviation_max_m: Positive
    longitudinal_deviation_max_m: Positive
    forward_length_decel_mps2: Positive
    collision_margin_m: NonNegative
    collision_horizon_s: NonNegative  # 0: the collision check is off


class VehicleLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    format: Literal["tiwm-vehicle-limits"]
    version: int
    name: str
    speed: Speed
    longitudinal: Longitudinal
    lateral: Lateral
    steering: Steering
    actuator: Actuator
    plan_check: PlanCheck
    smoother: Smoother = Smoother()  # optional: version 2 files without it keep Autoware's defaults

    def curvature_max(self, speed: float) -> float:
        """|curvature| limit at `speed`: the steering lock, or the lateral acceleration v^2 k."""
        v = max(speed, self.lateral.min_speed_mps)
        return min(self.steering.curvature_max, self.lateral.accel_max_mps2 / v**2)

    def curvature_rate_max(self, speed: float) -> float:
        """|d curvature / dt| limit at `speed`: the steering rate, or the lateral jerk v^2 dk/dt."""
        v = max(speed, self.lateral.min_speed_mps)
        return min(self.steering.curvature_rate_max, self.lateral.jerk_max_mps3 / v**2)

    def to_dict(self) -> dict:
        return msgspec.to_builtins(self)

    @property
    def sha256(self) -> str:
        """The hash of the limits' values (not of the file's text): comments and layout do not count."""
        return hashlib.sha256(msgspec.json.encode(self)).hexdigest()

    @property
    def short_hash(self) -> str:
        """First 8 hex digits of sha256 (the heartbeat's LIMITS_HASH)."""
        return self.sha256[:8]


class _Versioned(msgspec.Struct):
    format: str = ""
    version: int = 0


def _decode(data: bytes, suffix: str, where: str) -> VehicleLimits:
    decode = msgspec.json.decode if suffix == ".json" else msgspec.toml.decode
    try:
        head = decode(data, type=_Versioned)
        if head.format == LIMITS_FORMAT and head.version != LIMITS_VERSION:
            hint = " (version 1's [curvature] limits now follow from [steering])" if head.version == 1 else ""
            raise LimitsError(f"{where}: version {head.version}; this build reads version {LIMITS_VERSION}{hint}")
        return decode(data, type=VehicleLimits)
    except msgspec.ValidationError as exc:
        raise LimitsError(f"{where}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise LimitsError(f"{where}: not valid {'JSON' if suffix == '.json' else 'TOML'}: {exc}") from None


def load_limits(path: str | Path | None = None) -> VehicleLimits:
    """Read and validate a limits file (.toml or .json); None reads the packaged defaults."""
    if path is None:
        data = (resources.files("tiwm.safety") / DEFAULT_LIMITS).read_bytes()
        return _decode(data, ".toml", f"tiwm.safety/{DEFAULT_LIMITS}")
    path = Path(path)
    if path.suffix not in (".toml", ".json"):
        raise LimitsError(f"{path}: a limits file is .toml or .json")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LimitsError(f"{path}: {exc.strerror or exc}") from None
    return _decode(data, path.suffix, str(path))
