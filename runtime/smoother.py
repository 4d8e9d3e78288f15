"""The velocity smoother: the model's path, driven from the ego's measured speed.

The model sees rasters only, with no ego status (the paper's design), so its plan starts at the speed
it believes in: the demo model v3 plans about 8.4 m/s whatever the ego does. Autoware's planning
pipeline has the same gap between a planner and a controller, and closes it the same way: where the
plan's speed is off the ego's, its velocity smoother takes the ego's current speed as the profile's
initial state (an engage speed from standstill) and re-times the path within acceleration limits.
Here the limits are the vehicle limits' [smoother], with no harder braking than [longitudinal]
allows. The path's geometry stays the model's, and so does its speed wherever the limits let the ego
reach it. A plan the ego cannot follow (a stop shorter than the braking allows) stays one: its
points hold at the path's end and the plan check judges the stop. A plan that still moves at its end
goes on straight at its last speed, for an ego that covers its path sooner than the model did.

Where the scene carries the legal limits along its route, the profile keeps to them as Autoware's
smoother keeps to the lanelets' limits: the model never sees them. An ego above a lower limit slows
to it at the smoother's deceleration."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from tiwm.io.scene.schema import Scene, points_from_bytes, speeds_from_bytes
from tiwm.safety.limits import VehicleLimits
from tiwm.safety.plan_check import start_speed


class SpeedCap(NamedTuple):
    """The legal limit ahead: limit[i] holds from `along[i]` metres along the route from the ego on."""

    along: np.ndarray
    limit: np.ndarray

    @classmethod
    def of_scene(cls, scene: Scene) -> SpeedCap | None:
        """From a scene's route and its per-point limits, from the route point nearest the ego; None
        where the scene carries no limits."""
        if scene.route_speed_limits is None or not scene.route:
            return None
        route, limits = points_from_bytes(scene.route), speeds_from_bytes(scene.route_speed_limits)
        near = int(np.argmin(np.hypot(route[:, 0] - scene.ego.x, route[:, 1] - scene.ego.y)))
        ahead = route[near:].astype(np.float64)
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ahead, axis=0), axis=1))])
        return cls(along, limits[near:].astype(np.float64))

    def at(self, along: np.ndarray) -> np.ndarray:
        return self.limit[np.clip(np.searchsorted(self.along, along, side="right") - 1, 0, len(self.limit) - 1)]


def profile(steps: np.ndarray, wanted: np.ndarray, speed: float, limits: VehicleLimits) -> np.ndarray:
    """The speed at each vertex of a path of `steps` (metres): `wanted` there where the limits allow,
    starting at the ego's `speed`, or at the engage speed where a standing ego's plan moves off.

    Both passes run on squared speeds, where each is a running minimum along the path (v² grows by
    2·a·ds at most), so numpy does them at once; only a stop harder than planned, whose bound depends
    on the speed reached, goes on vertex by vertex from where it first binds."""
    sm = limits.smoother
    steps = np.asarray(steps, np.float64)
    along = np.concatenate([[0.0], np.cumsum(steps)])
    # backward: every slowdown the plan asks for is reachable at the smoother's deceleration
    slack = np.asarray(wanted, np.float64) ** 2 + 2.0 * sm.decel_mps2 * along
    want2 = np.minimum.accumulate(slack[::-1])[::-1] - 2.0 * sm.decel_mps2 * along
    want = np.sqrt(np.maximum(want2, 0.0))
    start = sm.engage_mps if speed < sm.engage_mps <= want[0] else speed
    # forward: from the ego's speed, within the smoother's acceleration
    base = np.concatenate([[start**2], want2[1:]]) - 2.0 * sm.accel_mps2 * along
    v = np.sqrt(np.maximum(np.minimum.accumulate(base) + 2.0 * sm.accel_mps2 * along, 0.0))
    # a harder stop than planned stops is the model's to ask, up to what the automation may command
    lon = limits.longitudinal
    decel = np.interp(v[:-1], lon.speed_mps, lon.decel_max_mps2)
    floor2 = np.maximum(v[:-1] ** 2 - 2.0 * decel * steps, 0.0)
    binding = np.flatnonzero(floor2 > want2[1:])
    if binding.size == 0:
        return v
    out = v[: binding[0] + 1].tolist()
    for i in range(binding[0], len(steps)):
        reach = out[-1] ** 2 + 2.0 * sm.accel_mps2 * steps[i]
        floor = max(out[-1] ** 2 - 2.0 * lon.at(out[-1])[1] * steps[i], 0.0)
        out.append(min(max(want[i + 1], math.sqrt(floor)), math.sqrt(reach)))
    return np.array(out)


def retime(
    points: np.ndarray, dt: float, speed: float, limits: VehicleLimits, cap: SpeedCap | None = None
) -> np.ndarray:
    """The plan's points (ego frame, one every `dt` from `dt` on) re-timed along the same path from the
    ego's speed: where the ego is at each of those times under the smoothed profile. A plan that starts
    within `replan_deviation_mps` of the ego's speed, and nowhere exceeds `cap`, is the model's own
    (near standstill, its centimetres of noise are no speed to drive at)."""
    speed = max(speed, 0.0)
    path = np.vstack([[0.0, 0.0], np.asarray(points, np.float64)])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    wanted = np.concatenate([steps[:1], steps]) / dt  # the model's own speed at each vertex
    legal = None
    if cap is not None:  # reached from the ego's speed at the smoother's deceleration, then held
        along = np.concatenate([[0.0], np.cumsum(steps)])
        legal = np.maximum(cap.at(along), np.sqrt(np.maximum(speed**2 - 2.0 * limits.smoother.decel_mps2 * along, 0.0)))
    speeding = legal is not None and bool((wanted > legal).any())
    deviation = abs(start_speed(points, dt, limits.plan_check.window_s) - speed)
    if not speeding and deviation <= limits.smoother.replan_deviation_mps:
        return points
    if legal is not None:
        wanted = np.minimum(wanted, legal)
    if steps[-1] > 0:  # the straight tail at the last speed: as long as the whole horizon at it
        tail = path[-1] + (path[-1] - path[-2]) * len(points)
        path, steps, wanted = (
            np.vstack([path, tail]),
            np.append(steps, steps[-1] * len(points)),
            np.append(wanted, wanted[-1]),
        )
    v = profile(steps, wanted, speed, limits)
    moving = v[:-1] + v[1:]
    seconds = np.divide(2.0 * steps, moving, out=np.full_like(steps, np.inf), where=moving > 1e-9)
    seconds[steps == 0.0] = 0.0
    arrive = np.concatenate([[0.0], np.cumsum(seconds)])  # the time at each vertex
    t = np.arange(1, len(points) + 1) * dt
    seg = np.clip(np.searchsorted(arrive, t, side="right") - 1, 0, len(steps) - 1)
    tau = np.minimum(t - arrive[seg], np.where(np.isfinite(seconds[seg]), seconds[seg], 0.0))
    accel = np.divide(v[seg + 1] ** 2 - v[seg] ** 2, 2.0 * steps[seg], out=np.zeros_like(tau), where=steps[seg] > 0)
    along = np.minimum(v[seg] * tau + 0.5 * accel * tau**2, steps[seg])
    share = np.divide(along, steps[seg], out=np.zeros_like(along), where=steps[seg] > 0)
    out = path[seg] + (path[seg + 1] - path[seg]) * share[:, None]
    out[t >= arrive[-1]] = path[-1]  # beyond the path's end the ego holds there
    return out.astype(points.dtype, copy=False)
