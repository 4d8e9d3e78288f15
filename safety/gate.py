"""The command gate: every control target is clamped to the vehicle limits and rate-limited
against the last target sent, so a step in the plan becomes a ramp.

The rule, for a target (v, a, k) at time `now`, with dt = min(now - last, cycle):
  speed      0 <= v <= speed.max; and last.v - decel(last.v) dt <= v <= last.v + accel(last.v) dt;
             and no faster than lets the curvature follow: curvature_max(v) + curvature_rate_max(v) dt >= |last.k|
  accel      -decel(v) <= a <= accel(v); |a - last.a| <= jerk(v) dt
  curvature  |k| <= curvature_max(v); |k - last.k| <= curvature_rate_max(v) dt
Values land on the wire's grid inside those bounds, so the decoded frame obeys them exactly.
After more than RESET_CYCLES without a target (a withdrawn or expired plan) the next one has no
predecessor and is only clamped. The gate only bounds what a plan asks for: with no plan it
gives nothing, so it never invents motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .control import control_target
from .limits import VehicleLimits

RESET_CYCLES = 2.5  # a gap longer than this many cycles starts the rate limits afresh
CHECK_GAP_CYCLES = 2.0  # a receiver checks rates across gaps up to this (below RESET_CYCLES: jitter)
BISECT_STEPS = 30


@dataclass(frozen=True)
class Resolution:
    """The wire's step for each control signal (the DBC's scale)."""

    speed: float = 0.0
    accel: float = 0.0
    curvature: float = 0.0


@dataclass(frozen=True)
class ControlCommand:
    speed: float  # m/s
    accel: float  # m/s^2
    curvature: float  # 1/m
    clamped: tuple[str, ...] = ()  # what the gate changed, by kind


@dataclass
class _Last:
    time: float
    speed: float
    accel: float
    curvature: float


def _grid(lo: float, hi: float, step: float) -> tuple[float, float] | None:
    """The first and last grid points of `step` inside [lo, hi] (the interval itself for step 0)."""
    if lo > hi + 1e-12:
        return None
    if step <= 0:
        return lo, hi
    q_lo, q_hi = math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9)
    return (q_lo * step, q_hi * step) if q_lo <= q_hi else None


def _bounded(
    value: float, absolute: tuple[float, float], rate: tuple[float, float] | None, step: float
) -> tuple[float, bool]:
    """`value` on the wire's grid inside the absolute bounds and, where they meet them, the rate bounds.

    Returns (value, rate bounds held). Where the two do not meet, the absolute bounds win.
    """
    grid = _grid(*absolute, step)
    window = None
    if rate is not None:
        lo, hi = max(absolute[0], rate[0]), min(absolute[1], rate[1])
        window = _grid(lo, hi, step)
        if window is None and lo <= hi + 1e-12 and grid is not None:
            # the bounds meet but are narrower than one wire step: the nearest grid point holds them
            # to the wire's resolution, as a receiver checks them
            nearest = min(max(round((lo + hi) / 2 / step) * step, grid[0]), grid[1])
            window = (nearest, nearest)
    feasible = window is not None or rate is None
    if window is None:
        window = grid or (absolute[0], absolute[0])
        if rate is not None:  # as close to the rate bounds as the absolute bounds allow
            value = min(max(value, rate[0]), rate[1])
    lo, hi = window
    value = min(max(value, lo), hi)
    if step > 0:
        value = min(max(round(value / step) * step, lo), hi)
    return value, feasible


@dataclass
class CommandGate:
    """`cycle_s` is the control target's cycle (the DBC's, tiwm.io.can.protocol.Protocol.control_cycle_s)."""

    limits: VehicleLimits
    resolution: Resolution
    cycle_s: float
    clamps: dict = field(default_factory=dict)  # by kind
    commands: int = 0
    commands_clamped: int = 0
    _last: _Last | None = None

    def command(self, speed: float, accel: float, curvature: float, now: float) -> ControlCommand:
        lim, res = self.limits, self.resolution
        last = self._last
        if last is not None and now - last.time > RESET_CYCLES * self.cycle_s:
            last = None
        dt = min(max(now - last.time, 0.0), self.cycle_s) if last is not None else 0.0
        clamped: list[str] = []
        wanted = {"speed": speed, "accel": accel, "curvature": curvature}
        for name, value in wanted.items():
            if not math.isfinite(value):
                wanted[name] = 0.0 if last is None else getattr(last, name)
                clamped.append(f"{name}_nonfinite")
        # speed: the limit, the acceleration it takes to get there, and a curvature that can follow
        rate = None
        if last is not None:
            a_max, d_max, _ = lim.longitudinal.at(last.speed)
            lo, hi = last.speed - d_max * dt, last.speed + a_max * dt
            rate = (lo, self._speed_for_curvature(abs(last.curvature), max(lo, 0.0), hi, dt, res.curvature))
        v, ok_v = _bounded(wanted["speed"], (0.0, lim.speed.max_mps), rate, res.speed)
        # acceleration and jerk
        a_max, d_max, j_max = lim.longitudinal.at(v)
        rate = (last.accel - j_max * dt, last.accel + j_max * dt) if last is not None else None
        a, ok_a = _bounded(wanted["accel"], (-d_max, a_max), rate, res.accel)
        # curvature and its rate
        k_max, r = lim.curvature_max(v), lim.curvature_rate_max(v) * dt
        rate = (last.curvature - r, last.curvature + r) if last is not None else None
        k, ok_k = _bounded(wanted["curvature"], (-k_max, k_max), rate, res.curvature)
        for name, got, step, ok in (
            ("speed", v, res.speed, ok_v),
            ("accel", a, res.accel, ok_a),
            ("curvature", k, res.curvature, ok_k),
        ):
            if abs(got - wanted[name]) > step / 2 + 1e-12:
                clamped.append(name)
            if not ok:
                clamped.append(f"{name}_rate_infeasible")
        self._last = _Last(now, v, a, k)
        self.commands += 1
        if clamped:
            self.commands_clamped += 1
            for kind in clamped:
                self.clamps[kind] = self.clamps.get(kind, 0) + 1
        return ControlCommand(v, a, k, tuple(clamped))

    def target(self, points, dt: float, t: float, now: float) -> ControlCommand:
        """The plan's control target at t seconds after its start (tiwm.safety.control), bounded."""
        return self.command(*control_target(points, dt, t), now)

    def _speed_for_curvature(self, last_k: float, lo: float, hi: float, dt: float, step: float) -> float:
        """The highest speed in [lo, hi] at which |curvature| can still come down from last_k in time
        (with one wire step to spare, so that a grid point lies inside the curvature's bounds)."""
        lim = self.limits

        def reachable(v: float) -> bool:
            return lim.curvature_max(v) + lim.curvature_rate_max(v) * dt >= last_k + step

        if hi <= lo or reachable(hi) or not reachable(lo):
            return hi
        for _ in range(BISECT_STEPS):  # reachable() is monotone: it only gets harder as v grows
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if reachable(mid) else (lo, mid)
        return lo


def command_gate(protocol, limits: VehicleLimits) -> CommandGate:
    """The command gate for a wire's control target: its resolution and cycle from the DBC.
    `protocol` has control_resolution() and control_cycle_s (tiwm.io.can.protocol.Protocol)."""
    return CommandGate(limits, Resolution(**protocol.control_resolution()), protocol.control_cycle_s)


def violations(
    previous: ControlCommand | None,
    current: ControlCommand,
    limits: VehicleLimits,
    cycle_s: float,
    gap_s: float | None,
    eps: float = 1e-9,
) -> list[str]:
    """An independent check of one decoded control target against the limits (a receiver's view).

    `previous` is the target before it and `gap_s` the time between them; rates are checked when
    the gap is at most CHECK_GAP_CYCLES (the gate limits each step to one cycle's worth).
    """
    out = []
    v, a, k = current.speed, current.accel, current.curvature
    a_max, d_max, j_max = limits.longitudinal.at(v)
    if not (-eps <= v <= limits.speed.max_mps + eps):
        out.append("speed")
    if not (-d_max - eps <= a <= a_max + eps):
        out.append("accel")
    if abs(k) > limits.curvature_max(v) + eps:
        out.append("curvature")
    if previous is not None and gap_s is not None and gap_s <= CHECK_GAP_CYCLES * cycle_s:
        pa, pd, _ = limits.longitudinal.at(previous.speed)
        if not (previous.speed - pd * cycle_s - eps <= v <= previous.speed + pa * cycle_s + eps):
            out.append("speed_rate")
        if abs(a - previous.accel) > j_max * cycle_s + eps:
            out.append("jerk")
        if abs(k - previous.curvature) > limits.curvature_rate_max(v) * cycle_s + eps:
            out.append("curvature_rate")
    return out


@dataclass
class ControlChecker:
    """Checks a stream of received control targets against the limits, as panda checks every frame."""

    limits: VehicleLimits
    cycle_s: float
    checked: int = 0
    violations: dict = field(default_factory=dict)  # by kind
    _previous: tuple[float, ControlCommand] | None = None

    def feed(self, speed: float, accel: float, curvature: float, timestamp: float) -> list[str]:
        current = ControlCommand(speed, accel, curvature)
        gap = timestamp - self._previous[0] if self._previous else None
        found = violations(self._previous[1] if self._previous else None, current, self.limits, self.cycle_s, gap)
        self._previous = (timestamp, current)
        self.checked += 1
        for kind in found:
            self.violations[kind] = self.violations.get(kind, 0) + 1
        return found
