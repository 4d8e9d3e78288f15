"""The on-vehicle loop, top to bottom: receive, decode, rasterize, encode the newest frame,
plan over the token ring, post-process, check, emit on CAN and Zenoh.

The loop is the core: it opens nothing. Its scene source, its publishers, its map source and its
CAN sender are handed in (tiwm.runtime.cli wires the real ones; the tests also use fakes), and it
keeps what the heartbeat says in a Heartbeat the sender reads on its own cycle.
Every plan is stamped with its frame id (scene seq), frame age, latency and stage times.
States: INIT -> WARMING -> ACTIVE, with DEGRADED, STALE and FAULT (docs/architecture.md).
Every received scene ends in exactly one bucket, and every plan handed to the sender in exactly one
outcome (the runtime checks both at exit: reconcile()):
    received = dropped (queue overflow) + rejected (by reason) + unplanned (by reason) + planned (+ pending)
    planned  = plans_sent + plans_failed + plans_superseded + plans_expired + plans_withdrawn
"""

from __future__ import annotations

import collections
import gc
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from tiwm.io.bundle.spec import EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.host.supervisor import Supervisor
from tiwm.io.plan import EngineKind, Plan, Precision, State, Status
from tiwm.io.scene.raster import Rasterizer
from tiwm.io.scene.schema import Header, Pose, Scene, SceneError, decode_scene, points_to_bytes
from tiwm.io.zenoh import messages as plan_msg
from tiwm.safety.limits import VehicleLimits, load_limits
from tiwm.safety.plan_check import DEVIATION_BASE_S, EgoMotion, Obstacle, PlanPose, Vehicle, check_plan

from .invalid import DEFAULT_POLICY, sender_targets
from .postprocess import InvalidPlan, filter_plan, forward
from .records import PlanRecords
from .ring import TokenRing
from .seams import MapSource, Outputs, PlanModel, SceneSource, Sender
from .smoother import SpeedCap, retime
from .state import SERVES_NO_PLAN, Event, next_state
from .stream import NEW_TIMELINE, LiveStream

STAGES = plan_msg.STAGES
TICK_PROBE_RUNS = 10  # warm ticks timed at start, after the warm-up, each one stream period after the last
#                     (the loop's ticks run 1.5-1.8x slower than back-to-back ones): the budget follows from them
BUDGET_TICK_FACTOR = 2.0  # the auto budget: this many times the warm tick's median (robust to the odd slow run) ...
BUDGET_AROUND_TICK_MS = 5.0  # ... plus decode, raster and post-processing around it (3.4 ms at p50 on 2 cores)
STALE_PERIODS = 3  # watchdog: no accepted scene for this many expected periods -> STALE
RESET_PERIODS = 3  # a capture-time gap longer than this many periods resets the ring
DEGRADE_DROP_RATIO = 0.2  # openpilot degrades above 20 % dropped frames
DROP_EMA_ALPHA = 0.1
STATUS_PERIOD_S = 0.1
RATE_LIMIT_SHARE = 0.9  # scenes closer than 0.9 / max_rate to the last encoded one are not encoded
QUEUE_CAPACITY = 8  # scenes waiting per source queue of the subscriber
MOTION_MAX_GAP_S = 0.5  # the ego's speed from its last two poses only when they are this close in time


@dataclass
class RuntimeConfig:
    vehicle: str
    budget_ms: float | None = None  # None: from the warm tick measured at start (budget())
    max_rate_hz: float = 20.0
    warmup_runs: int = 5
    freeze_gc: bool = True
    max_scene_age_s: float | None = 1.0  # a scene captured longer ago (wall clock) is stale
    # a simulator's lockstep: the scenes are the clock. The status after every scene (its outcome), and
    # no silence watchdog on the wall clock (a simulator that pauses is not a silent stream)
    lockstep: bool = False
    keep_records: int = 100_000
    limits: VehicleLimits = field(default_factory=load_limits)
    invalid_policy: str = DEFAULT_POLICY  # what each output does with an INVALID plan (tiwm.runtime.invalid)
    velocity_smoother: bool = True  # re-time the model's path from the ego's measured speed (tiwm.runtime.smoother)
    speed_limits: bool = True  # and keep it to the scene's route_speed_limits


@dataclass(frozen=True)
class TickProbe:
    """The warm tick (encode + plan) as the runtime measured it at start, on its own cores."""

    runs: int
    p50_ms: float
    p99_ms: float

    @classmethod
    def of(cls, times_ms: list[float]) -> TickProbe:
        if not times_ms:  # stopped during the warm-up
            return cls(0, float("nan"), float("nan"))
        p50, p99 = np.percentile(times_ms, [50, 99])
        return cls(len(times_ms), float(p50), float(p99))


def budget(asked_ms: float | None, tick: TickProbe, export_tick_ms: float | None) -> tuple[float, str]:
    """The latency budget and the start line that says where it came from: `asked_ms` (--budget-ms) as
    given, with a warning where the warm tick's p99 already exceeds it; else BUDGET_TICK_FACTOR times
    the warm tick's median plus BUDGET_AROUND_TICK_MS, rounded up to a whole millisecond."""
    measured = f"warm tick p50 {tick.p50_ms:.1f} / p99 {tick.p99_ms:.1f} ms over {tick.runs} runs" + (
        f", the export measured {export_tick_ms:.1f} ms p50" if export_tick_ms else ""
    )
    if asked_ms is not None:
        if tick.p99_ms > asked_ms:
            return asked_ms, (
                f"WARNING: --budget-ms {asked_ms:g} is below the {measured.replace(' over', ' measured over', 1)}: "
                "most plans will be flagged LATE; leave --budget-ms out to derive the budget from the tick"
            )
        return asked_ms, f"budget {asked_ms:g} ms (--budget-ms; {measured})"
    if not tick.runs:
        return float("inf"), "budget: none (the warm-up was stopped before a tick was timed)"
    auto = float(math.ceil(BUDGET_TICK_FACTOR * tick.p50_ms + BUDGET_AROUND_TICK_MS))
    return auto, (
        f"budget {auto:g} ms (auto: {BUDGET_TICK_FACTOR:g} x the median of the {measured} + "
        f"{BUDGET_AROUND_TICK_MS:g} ms around the tick)"
    )


@dataclass
class Counters:
    planned: int = 0
    late: int = 0
    rejected: dict = field(default_factory=dict)
    unplanned: dict = field(default_factory=dict)
    resets: int = 0
    faults: int = 0
    outliers_replaced: int = 0
    invalid: int = 0  # plans sent flagged INVALID (failed the plan check)
    plan_check: dict = field(default_factory=dict)  # failed checks, by check

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def skip(self, reason: str) -> None:
        self.unplanned[reason] = self.unplanned.get(reason, 0) + 1


class Stopwatch:
    def __init__(self):
        self.t = time.perf_counter()
        self.ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] = (now - self.t) * 1e3
        self.t = now


class Runtime:
    """One tick per scene from `scenes`, to `sender` (CAN) and `publish` (plan and status), with maps
    from `maps`; `heartbeat` is what the sender's heartbeat carries, kept current here; `supervisor`
    hears READY, the watchdog's beats and STOPPING (tiwm.io.host.supervisor). The seams' faces are in
    tiwm.runtime.seams."""

    def __init__(
        self,
        model: PlanModel,
        sender: Sender,
        protocol: Protocol,
        config: RuntimeConfig,
        *,
        scenes: SceneSource,
        publish: Outputs,
        maps: MapSource,
        heartbeat: Heartbeat,
        supervisor: Supervisor | None = None,
        log=print,
    ):
        self.model, self.sender, self.proto, self.cfg = model, sender, protocol, config
        self.sub, self.publish, self.maps, self.heartbeat = scenes, publish, maps, heartbeat
        self.supervisor = supervisor or Supervisor(supervised=False)  # systemd's notifications; none by default
        self.spec = model.spec
        self.log = log
        self.warm_tick = TickProbe.of([])  # measured by warm_up, which sets the budget from it
        self.budget_ms = config.budget_ms if config.budget_ms is not None else float("inf")
        self.bundle_hash = model.bundle.short_hash
        self.precision = model.precision
        h, t = self.spec.history, self.spec.tokens
        self.ring = TokenRing(h.frames, h.stride_s, h.tolerance_s, t.count, t.dim, config.max_rate_hz)
        self.rasterizer = Rasterizer(self.spec)
        self.bev = np.zeros(self.spec.raster_shape, np.float32)
        self.stream = LiveStream(config.max_scene_age_s)
        self.counters = Counters()
        self.state = State.INIT
        self.records = PlanRecords(config.keep_records, h.frames, STAGES)
        self._last_capture_ns: int | None = None
        self._periods: collections.deque = collections.deque(maxlen=16)
        self.drop_ratio = 0.0
        self._plan_seq = 0
        self._last_valid: tuple[np.ndarray, PlanPose] | None = None  # the plan check's reference
        self._last_ego: tuple[int, Pose] | None = None  # the previous scene's capture and ego: its speed
        steer = config.limits.steering
        self.vehicle = Vehicle(steer.wheelbase_m, steer.angle_max_rad, EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M)
        self._started = time.monotonic()
        self._next_status = 0.0
        heartbeat.state, heartbeat.bundle_hash = self.state, self.bundle_hash
        heartbeat.precision = Precision(self.precision)
        heartbeat.limits_hash, heartbeat.engine = (
            config.limits.short_hash,
            EngineKind.of(model.name),
        )

    # --- status -------------------------------------------------------------------------------
    @property
    def expected_period_s(self) -> float:
        return float(np.median(self._periods)) if self._periods else self.spec.history.stride_s

    def _update_heartbeat(self) -> None:
        """The heartbeat's counts (the sender reads them on its cycle; each field is one assignment)."""
        f, c = self.heartbeat, self.counters
        f.received, f.rejected, f.deadline_misses = self.sub.received, sum(c.rejected.values()), c.late
        f.source_conflict = bool(self.stream.conflicts(time.monotonic()))

    def counter_snapshot(self) -> dict[str, int]:
        c = self.counters
        return {
            "received": self.sub.received,
            "dropped": self.sub.dropped,
            "pending": self.sub.pending(),
            "rejected": sum(c.rejected.values()),
            "unplanned": sum(c.unplanned.values()),
            "planned": c.planned,
            "late": c.late,
            "plans_sent": self.sender.stats.plans_sent,
            "plans_failed": self.sender.stats.plans_failed,
            "plans_superseded": self.sender.stats.plans_superseded,
            "plans_expired": self.sender.stats.plans_expired,
            "plans_withdrawn": self.sender.stats.plans_withdrawn,
            "plans_invalid": c.invalid,
            "controls_sent": self.sender.stats.controls_sent,
            "controls_clamped": self.sender.gate.commands_clamped,
            "outliers_replaced": c.outliers_replaced,
            "resets": c.resets,
            "faults": c.faults,
            **{f"{k}s": v for k, v in self.stream.counts.items()},
            **self.sub.counts(),
            "can_frames_failed": self.sender.stats.frames_failed,
            "can_reopens": self.sender.stats.reopens,
            **{f"unplanned_{k}": v for k, v in c.unplanned.items()},
        }

    def publish_status(self) -> None:
        msg = plan_msg.StatusMessage(
            version=plan_msg.PLAN_VERSION,
            state=self.state,
            time_ns=time.time_ns(),
            counters=self.counter_snapshot(),
            rejected=dict(self.counters.rejected),
            drop_ratio=self.drop_ratio,
            bundle_hash=self.bundle_hash,
            precision=self.precision,
            last_plan_seq=self._plan_seq - 1,
            uptime_s=time.monotonic() - self._started,
            plan_check=dict(self.counters.plan_check),
            gate_clamps=dict(self.sender.gate.clamps),
            limits=self.cfg.limits.to_dict(),
            limits_hash=self.cfg.limits.short_hash,
            source=self.stream.source or "",
            source_conflicts=self.stream.conflicts(time.monotonic()),
            engine=self.model.name,
            engine_detail=self.model.describe(),
            control=dict(self.sender.last_control),
        )
        try:
            self.publish.status(msg)
        except Exception:  # a closing session must not take the loop down
            pass

    def _on(self, event: Event) -> None:
        """The state machine (tiwm.runtime.state) takes the event; a state that serves no plan stops
        the sender's control targets from the last one."""
        state = next_state(self.state, event)
        if state != self.state:
            self.log(f"tiwm-runtime: state {self.state} -> {state}")
            self.state = self.heartbeat.state = state
            if state in SERVES_NO_PLAN:
                self.sender.withdraw()
                self._last_valid = None

    def _fault(self, reason: str, message: str) -> None:
        self.counters.faults += 1
        self.counters.skip(reason)
        self.log(f"tiwm-runtime: {message}")
        self._on(Event.FAULT)

    # --- one tick: named phases, each of which may end it ------------------------------------------
    def tick(self, payload: bytes, arrival_ns: int, arrival_wall_ns: int, source: str | None = None) -> None:
        """One scene: admitted, timed against the stream, encoded into the ring, planned, checked, emitted."""
        sw = Stopwatch()
        scene = self._admit(payload, arrival_ns / 1e9, arrival_wall_ns, source)
        if scene is None or not self._time(scene.header):
            return
        motion = self._motion(scene)  # every scene's pose counts, so the first plan has the ego's speed too
        sw.lap("decode")
        found = self._encode(scene, sw)
        if found is None:
            return
        history, seqs = found
        planned = self._plan(history, sw)
        if planned is None:
            return
        points, replaced = planned
        if motion is not None and self.cfg.velocity_smoother:  # the model's path from the ego's speed
            cap = SpeedCap.of_scene(scene) if self.cfg.speed_limits else None
            points = retime(points, self.spec.trajectory.dt_s, motion.speed, self.cfg.limits, cap)
        sw.lap("post")
        failed = self._check(scene, points, motion, sw)
        points, headings = forward(points)  # what goes out: forward only, after the check saw the model's own
        self._emit(scene, points, headings, replaced, failed, arrival_ns, seqs, sw)

    def _admit(self, payload: bytes, arrival_s: float, arrival_wall_ns: int, source: str | None) -> Scene | None:
        """Decoded, validated, of this vehicle, its map in hand, and on the stream we are bound to."""
        c, period = self.counters, self.expected_period_s
        if self.stream.foreign(source, arrival_s, period):  # another publisher while ours is alive: not decoded
            c.reject("foreign_source")
            return None
        try:
            scene = decode_scene(payload)
            if scene.header.vehicle_id != self.cfg.vehicle:
                raise SceneError(
                    "vehicle", f"vehicle {scene.header.vehicle_id!r} is not {self.cfg.vehicle!r}", "$.header.vehicle_id"
                )
            key = (scene.header.map_id, scene.header.map_version)
            if self.rasterizer.map_key != key:
                # wait for the fetch only while no plans are being served
                map_data = self.maps.get(key, wait=self.state in (State.INIT, State.WARMING, State.STALE))
                if map_data is None:
                    raise SceneError("map_unavailable", f"map {key[0]} v{key[1]} is not available", "$.header.map_id")
                self.rasterizer.set_map(map_data)
            timeline = self.stream.admit(scene.header, source, arrival_s, arrival_wall_ns, period)
        except SceneError as exc:
            c.reject(exc.reason)
            return None
        if timeline in NEW_TIMELINE:  # bound anew, or a timeline the old one gave way to: history is void
            self.sub.prefer(self.stream.source)
            if self._last_capture_ns is not None:
                self.ring.clear()
                c.resets += 1
            self._periods.clear()
            self._last_capture_ns = None
            self._last_valid = None
            self._last_ego = None
        return scene

    def _time(self, h: Header) -> bool:
        """The stream's timing: decimate what comes faster than the ring is sized for; learn the period,
        the drops and the gaps (a long one resets the ring). False: the scene is not encoded."""
        c, period = self.counters, self.expected_period_s
        if (
            self._last_capture_ns is not None
            and 0 < h.capture_time_ns - self._last_capture_ns < RATE_LIMIT_SHARE * 1e9 / self.cfg.max_rate_hz
        ):
            c.skip("rate_limited")  # keep CPU bounded under a flood
            return False
        if self._last_capture_ns is not None:
            gap_s = (h.capture_time_ns - self._last_capture_ns) / 1e9
            if gap_s > RESET_PERIODS * period:
                self.ring.clear()
                c.resets += 1
                self._periods.clear()
                self._last_valid = None
            else:
                missed = max(0, round(gap_s / period) - 1)
                for _ in range(missed):
                    self.drop_ratio += DROP_EMA_ALPHA * (1.0 - self.drop_ratio)
                self.drop_ratio += DROP_EMA_ALPHA * (0.0 - self.drop_ratio)
                if missed == 0:
                    self._periods.append(gap_s)
        self._last_capture_ns = h.capture_time_ns
        return True

    def _encode(self, scene: Scene, sw: Stopwatch) -> tuple[np.ndarray, list[int]] | None:
        """Rasterize the newest frame in its own ego frame, encode it once, ring it; the strided
        history when it is complete."""
        h = scene.header
        self.rasterizer.rasterize(scene, out=self.bev)
        sw.lap("raster")
        try:
            tokens = self.model.encode(self.bev)
        except Exception as exc:  # ORT failure: count, fault, keep serving
            self._fault("inference_error", f"encoder failed: {exc}")
            return None
        self.ring.push(h.capture_time_ns, h.seq, tokens)
        sw.lap("encode")
        history, seqs = self.ring.history(h.capture_time_ns)
        if history is None:
            hist = self.spec.history
            warming = self.ring.span_s() < (hist.frames - 1) * hist.stride_s - hist.tolerance_s
            self.counters.skip("warming" if warming else "history_gap")
            self._on(Event.HISTORY_SHORT if warming else Event.HISTORY_GAP)
            return None
        return history, seqs

    def _plan(self, history: np.ndarray, sw: Stopwatch) -> tuple[np.ndarray, int] | None:
        """Plan over the history and filter it (finite, outliers replaced); None (and FAULT) when either fails."""
        try:
            raw = self.model.plan(history)
            sw.lap("plan")
            planned = filter_plan(raw)
        except InvalidPlan as exc:
            self._fault("invalid_plan", f"plan rejected: {exc}")
            return None
        except Exception as exc:  # ORT failure: count, fault, keep serving
            self._fault("inference_error", f"planner failed: {exc}")
            return None
        return planned

    def _motion(self, scene: Scene) -> EgoMotion | None:
        """The ego's measured motion: the scene's twist (ROS 2 odometry), else its last two poses on
        this stream when they are at most MOTION_MAX_GAP_S apart; None when neither."""
        last, self._last_ego = self._last_ego, (scene.header.capture_time_ns, scene.ego)
        if scene.twist is not None:
            return EgoMotion(scene.twist.speed_mps, scene.twist.yaw_rate_rps)
        return None if last is None else pose_motion(last, self._last_ego)

    def _check(self, scene: Scene, points: np.ndarray, motion: EgoMotion | None, sw: Stopwatch) -> list:
        """The plan's physics, and Autoware's validator checks against the ego's motion and the agents
        (a plan that fails is flagged INVALID, never OK; the INVALID policy says what each output does)."""
        h, c = scene.header, self.counters
        pose = PlanPose(h.capture_time_ns, scene.ego.x, scene.ego.y, scene.ego.yaw)
        reference = self._last_valid
        if reference is not None and h.capture_time_ns - reference[1].capture_time_ns > DEVIATION_BASE_S * 1e9:
            reference = None
        checks = self.cfg.limits.plan_check
        # the agents only where the collision check is on: the tick need not copy them otherwise
        agents = scene.agents if checks.collision_horizon_s > 0 else []
        obstacles = [Obstacle(a.x, a.y, a.yaw, a.length, a.width, a.vx, a.vy) for a in agents]
        failed = check_plan(
            points,
            self.spec.trajectory.dt_s,
            checks,
            pose,
            reference,
            self.vehicle,
            motion,
            obstacles,
        )
        for v in failed:
            c.plan_check[v.check] = c.plan_check.get(v.check, 0) + 1
        if not failed:
            self._last_valid = (points, pose)
        sw.lap("check")
        return failed

    def _emit(self, scene, points, headings, replaced: int, failed: list, arrival_ns: int, seqs, sw: Stopwatch):
        """Stamp the plan, pack it and hand it to the CAN sender, then publish it and keep its record."""
        c, h, dt = self.counters, scene.header, self.spec.trajectory.dt_s
        ready_ns = time.monotonic_ns()
        latency_ms = (ready_ns - arrival_ns) / 1e6
        late = latency_ms > self.budget_ms
        conflict = bool(self.stream.conflicts(arrival_ns / 1e9))  # a second publisher on the key: say so
        degraded = self.drop_ratio > DEGRADE_DROP_RATIO or bool(failed) or conflict
        status = Status.INVALID if failed else Status.LATE if late else Status.DEGRADED if degraded else Status.OK
        plan = Plan(self._plan_seq, h.seq, h.capture_time_ns, status, points, dt, latency_ms)
        frames = self.proto.pack_plan(plan)
        sw.lap("pack")
        age_at_ready_s = (time.time_ns() - h.capture_time_ns) / 1e9  # capture to now by the wall clocks
        targets, target_plan = sender_targets(self.cfg.invalid_policy, plan)
        self.sender.send(plan, frames, ready_ns / 1e9, age_at_ready_s, targets, target_plan)
        sw.lap("send")
        c.planned += 1
        c.late += late
        c.invalid += bool(failed)
        c.outliers_replaced += replaced
        self._on(Event.PLANNED_DEGRADED if degraded else Event.PLANNED)
        msg = plan_msg.PlanMessage(
            version=plan_msg.PLAN_VERSION,
            plan_seq=self._plan_seq,
            scene_seq=h.seq,
            capture_time_ns=h.capture_time_ns,
            status=status,
            points=points_to_bytes(points),
            headings=np.asarray(headings, "<f4").tobytes(),
            point_dt=dt,
            latency_ms=latency_ms,
            frame_age_ms=(time.time_ns() - h.capture_time_ns) / 1e6,
            stages_ms={k: round(v, 4) for k, v in sw.ms.items()},
            outliers_replaced=replaced,
            bundle_hash=self.bundle_hash,
            failed_checks=[str(v) for v in failed],
        )
        try:
            self.publish.plan(msg, scene.ego)
        except Exception:  # a closing session must not take the loop down
            pass
        self.records.append(self._plan_seq, h.seq, latency_ms, late, seqs, sw.ms)
        self._plan_seq += 1

    # --- the loop -----------------------------------------------------------------------------
    def warm_up(self, stop: threading.Event | None = None) -> None:
        self.model.warm_up(self.cfg.warmup_runs, stop)
        self.warm_tick = TickProbe.of(self.model.warm_up(TICK_PROBE_RUNS, stop, idle_s=self.spec.history.stride_s))
        self.budget_ms, line = budget(self.cfg.budget_ms, self.warm_tick, self.model.export_tick_ms)
        self.log(f"tiwm-runtime: {line}")
        self.rasterizer.rasterize(_empty_scene(self.cfg.vehicle), out=self.bev)
        if self.cfg.freeze_gc:
            gc.collect()
            gc.freeze()  # everything allocated so far is permanent: keep it out of collections
            gc.disable()  # collect young objects when idle instead (below), never mid-tick
        self._on(Event.WARMED_UP)

    def run(self, stop: threading.Event) -> None:
        """Warm up, tell the supervisor (systemd) we are ready, then one tick per scene; the supervisor's
        watchdog is fed from here, between ticks, so a tick that never ends stops feeding it."""
        self.warm_up(stop)
        self.supervisor.ready(f"warm: {self.model.describe()}")
        while not stop.is_set():
            now = time.monotonic()
            self.supervisor.beat(now)
            last = self.stream.last_accept_s  # the stream's watchdog starts with the first accepted scene
            watchdog_s = STALE_PERIODS * self.expected_period_s
            deadline = min(self._next_status, self.supervisor.next_beat())
            if last is not None and not self.cfg.lockstep:
                deadline = min(deadline, last + watchdog_s)
            item = self.sub.get(timeout=max(0.0, deadline - now))
            if item is not None:
                self.tick(*item)
                if self.stream.last_accept_s != last:  # accepted: a stream that was silent is back
                    self._on(Event.RESUMED)
            self._update_heartbeat()
            if item is not None and self.cfg.lockstep:
                self._next_status = 0.0  # the outcome of this scene goes out now
            now = time.monotonic()
            last = self.stream.last_accept_s
            if last is not None and now - last >= watchdog_s and not self.cfg.lockstep:
                self._on(Event.SILENT)
            if now >= self._next_status:
                self.publish_status()
                self._next_status = now + STATUS_PERIOD_S
            if self.cfg.freeze_gc and self.sub.pending() == 0:
                gc.collect(0)

    def close(self) -> None:
        """STOPPED on the status topic (the heartbeat says it too); the inputs and outputs
        belong to whoever handed them in."""
        self.supervisor.stopping()
        self._on(Event.STOPPED)
        self.publish_status()
        gc.enable()


def pose_motion(last: tuple[int, Pose], now: tuple[int, Pose]) -> EgoMotion | None:
    """The ego's motion from two (capture ns, pose) at most MOTION_MAX_GAP_S apart; None otherwise."""
    if not 0 < now[0] - last[0] <= MOTION_MAX_GAP_S * 1e9:
        return None
    dt, (a, b) = (now[0] - last[0]) / 1e9, (last[1], now[1])
    turned = (b.yaw - a.yaw + math.pi) % (2 * math.pi) - math.pi
    return EgoMotion(((b.x - a.x) * math.cos(b.yaw) + (b.y - a.y) * math.sin(b.yaw)) / dt, turned / dt)


def reconcile(counters: dict[str, int]) -> list[str]:
    """The accounting identities that fail in a counter snapshot (none, when every scene and every
    plan is in exactly one bucket)."""
    c, out = counters, []
    scenes = c["dropped"] + c["rejected"] + c["unplanned"] + c["planned"] + c["pending"]
    if c["received"] != scenes:
        out.append(f"received {c['received']} != dropped + rejected + unplanned + planned + pending {scenes}")
    ends = sum(c[k] for k in ("plans_sent", "plans_failed", "plans_superseded", "plans_expired", "plans_withdrawn"))
    if c["planned"] != ends:
        out.append(f"planned {c['planned']} != sent + failed + superseded + expired + withdrawn {ends}")
    return out


def _empty_scene(vehicle: str) -> Scene:
    return Scene(Header(1, vehicle, 0, 1, "warmup", 0), Pose(0.0, 0.0, 0.0), [], b"")
