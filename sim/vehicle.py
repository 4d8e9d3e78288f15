"""The simulated vehicle: a kinematic bicycle driven by the runtime's control targets.

As Autoware's simple_planning_simulator models a vehicle (DELAY_STEER_ACC): the plant takes an
acceleration and a steering angle, each through a dead time (the actuator delay) and a first-order
lag, and saturates both. A low-level controller in front of it turns a control target (speed,
acceleration and curvature, TIWM_CONTROL_TARGET) into those inputs: the target acceleration plus
a proportional correction towards the target speed, and the steering angle whose bicycle curvature
is the target curvature. The state is the rear axle's pose, which a bicycle model turns about and
which is the pose a scene carries (nuPlan's convention: its ego raster, ours too, draws the box
4.049 m ahead of it and 1.127 m behind); `center()` gives the box centre.

When no fresh target arrives (the caller decides: tiwm.sim.closed_loop), the vehicle runs the
minimal-risk manoeuvre: a bounded deceleration to standstill (Autoware's emergency stop operator:
-2.5 m/s^2 reached at -1.5 m/s^3), holding the steering angle it had (the operator keeps the last
steering command: it knows no route, so neither does this one).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, replace

from tiwm.world.synthetic import EGO_REAR_AXLE_TO_CENTER_M

SUBSTEP_S = 0.005  # integration step: 10x finer than the world's


@dataclass(frozen=True)
class VehicleParams:
    wheelbase_m: float = 2.8
    rear_axle_to_center_m: float = EGO_REAR_AXLE_TO_CENTER_M  # nuPlan's ego: 1.461 m
    # dead times: the runtime's default actuator.delay_s is 0.2 s; a vehicle whose delay differs is a
    # sensitivity case, not the default
    accel_delay_s: float = 0.2
    steer_delay_s: float = 0.2
    accel_time_constant_s: float = 0.1  # Autoware's sample vehicle (simulator_model.param.yaml)
    steer_time_constant_s: float = 0.27  # ditto
    accel_max_mps2: float = 4.0
    decel_max_mps2: float = 8.0
    steer_max_rad: float = 0.61  # 35 degrees at the tyre: a 5.0 m turning radius at the rear axle
    steer_rate_max_rad_s: float = 5.0  # Autoware's steer_rate_lim
    speed_gain_per_s: float = 1.0  # the low-level controller's pull towards the target speed
    mrm_decel_mps2: float = 2.5  # Autoware's emergency stop operator: target acceleration -2.5 m/s^2 ...
    mrm_jerk_mps3: float = 1.5  # ... at a jerk of -1.5 m/s^3

    def slower(self, delay_s: float = 0.4, lag_factor: float = 2.0) -> VehicleParams:
        """A slower actuator: longer dead times and lags than the runtime compensates."""
        return replace(
            self,
            accel_delay_s=delay_s,
            steer_delay_s=delay_s,
            accel_time_constant_s=self.accel_time_constant_s * lag_factor,
            steer_time_constant_s=self.steer_time_constant_s * lag_factor,
        )


@dataclass(frozen=True)
class Target:
    """A control target as it arrived (monotonic seconds since the run began)."""

    time_s: float
    speed: float
    accel: float
    curvature: float


class Vehicle:
    """x, y, yaw at the rear axle, speed v >= 0, acceleration a and steering angle delta (the plant's
    outputs after lag and saturation). advance() integrates to a time; the inputs in effect are the
    targets that arrived at least one dead time earlier."""

    def __init__(self, params: VehicleParams, x: float, y: float, yaw: float, speed: float, time_s: float):
        """(x, y, yaw) is the rear axle's pose, as a scene gives it."""
        self.p = params
        self.x, self.y, self.yaw = x, y, yaw
        self.v, self.a, self.delta = speed, 0.0, 0.0
        self.t = time_s
        self._targets: collections.deque[Target] = collections.deque(maxlen=64)  # 6 s at 10 Hz
        self.mrm_since: float | None = None  # the minimal-risk manoeuvre, and when it began
        self._mrm_accel = 0.0
        self._mrm_steer = 0.0

    # --- inputs -----------------------------------------------------------------------------------
    def command(self, target: Target) -> None:
        self._targets.append(target)

    def start_mrm(self) -> None:
        if self.mrm_since is None:
            self.mrm_since, self._mrm_accel, self._mrm_steer = self.t, min(self.a, 0.0), self.delta

    def end_mrm(self) -> None:
        self.mrm_since = None

    # --- state ------------------------------------------------------------------------------------
    def pose(self) -> tuple[float, float, float]:
        """The rear axle's pose: what the scenes carry."""
        return self.x, self.y, self.yaw

    def center(self) -> tuple[float, float]:
        c = self.p.rear_axle_to_center_m
        return self.x + c * math.cos(self.yaw), self.y + c * math.sin(self.yaw)

    @property
    def curvature(self) -> float:
        return math.tan(self.delta) / self.p.wheelbase_m

    def advance(self, until_s: float) -> None:
        while self.t < until_s - 1e-9:
            dt = min(SUBSTEP_S, until_s - self.t)
            self._step(dt)

    # --- the model --------------------------------------------------------------------------------
    def _inputs(self) -> tuple[float, float]:
        """(acceleration, steering angle) asked of the plant now."""
        p = self.p
        if self.mrm_since is not None:
            # ramp to the bounded deceleration, hold it to standstill, hold the wheel
            self._mrm_accel = max(-p.mrm_decel_mps2, self._mrm_accel - p.mrm_jerk_mps3 * SUBSTEP_S)
            return (self._mrm_accel if self.v > 0.0 else 0.0), self._mrm_steer
        accel, steer = 0.0, self.delta  # before the first target takes effect: coast, hold the wheel
        lon = self._newest(p.accel_delay_s)
        if lon is not None:
            since = self.t - (lon.time_s + p.accel_delay_s)  # the target speed moves on with its acceleration
            accel = lon.accel + p.speed_gain_per_s * (lon.speed + lon.accel * since - self.v)
        lat = self._newest(p.steer_delay_s)
        if lat is not None:
            steer = math.atan(p.wheelbase_m * lat.curvature)
        return accel, steer

    def _newest(self, delay_s: float) -> Target | None:
        """The newest target that arrived at least delay_s ago: the one in effect on that channel."""
        for tgt in reversed(self._targets):
            if tgt.time_s + delay_s <= self.t:
                return tgt
        return None

    def _step(self, dt: float) -> None:
        p = self.p
        accel_in, steer_in = self._inputs()
        accel_in = min(max(accel_in, -p.decel_max_mps2), p.accel_max_mps2)
        steer_in = min(max(steer_in, -p.steer_max_rad), p.steer_max_rad)
        if self.mrm_since is not None:
            self.a = accel_in  # the manoeuvre's own profile is already smooth
        else:
            self.a += (accel_in - self.a) * min(1.0, dt / p.accel_time_constant_s)
        d_delta = (steer_in - self.delta) * min(1.0, dt / p.steer_time_constant_s)
        max_step = p.steer_rate_max_rad_s * dt
        self.delta += min(max(d_delta, -max_step), max_step)
        if self.v <= 0.0 and self.a < 0.0:
            self.a = 0.0  # standing: no reverse
        v_next = max(0.0, self.v + self.a * dt)
        v_mid = 0.5 * (self.v + v_next)
        self.yaw += v_mid * math.tan(self.delta) / p.wheelbase_m * dt
        self.x += v_mid * math.cos(self.yaw) * dt
        self.y += v_mid * math.sin(self.yaw) * dt
        self.v = v_next
        self.t += dt
