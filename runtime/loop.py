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
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from tiwm.io.can.protocol import Heartbeat
from tiwm.io.plan import EngineKind, Plan, State, Status
from tiwm.io.scene.raster import Rasterizer
from tiwm.io.scene.schema import SceneError, decode_scene, points_to_bytes
from tiwm.io.zenoh import messages as plan_msg
from tiwm.safety.limits import VehicleLimits, load_limits
from tiwm.safety.plan_check import DEVIATION_BASE_S, PlanPose, check_plan

from .postprocess import InvalidPlan, postprocess
from .records import PlanRecords
from .ring import TokenRing
from .stream import NEW_TIMELINE, LiveStream

STAGES = ("decode", "raster", "encode", "plan", "post", "check", "pack", "send")
DEFAULT_BUDGET_MS = 15.0  # above the default engine's worst tick measured on 2 cores (13.7 ms; docs/benchmark.md)
STALE_PERIODS = 3  # watchdog: no accepted scene for this many expected periods -> STALE
RESET_PERIODS = 3  # a capture-time gap longer than this many periods resets the ring
DEGRADE_DROP_RATIO = 0.2  # openpilot degrades above 20 % dropped frames
DROP_EMA_ALPHA = 0.1
STATUS_PERIOD_S = 0.1
RATE_LIMIT_SHARE = 0.9  # scenes closer than 0.9 / max_rate to the last encoded one are not encoded
QUEUE_CAPACITY = 8  # scenes waiting per source queue of the subscriber


@dataclass
class RuntimeConfig:
    vehicle: str
    budget_ms: float = DEFAULT_BUDGET_MS
    max_rate_hz: float = 20.0
    warmup_runs: int = 5
    freeze_gc: bool = True
    max_scene_age_s: float | None = 1.0  # a scene captured longer ago (wall clock) is stale
    keep_records: int = 100_000
    limits: VehicleLimits = field(default_factory=load_limits)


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
    """One tick per scene, from `scenes` (get, pending, prefer, received, dropped: a BoundedSubscriber),
    to `sender` (a CanSender) and `publish` (plan and status payloads: Publishers), with maps from
    `maps` (a MapCache). `heartbeat` is what the sender's heartbeat carries, kept current here."""

    def __init__(
        self,
        engine,
        sender,
        protocol,
        config: RuntimeConfig,
        *,
        scenes,
        publish,
        maps,
        heartbeat: Heartbeat,
        log=print,
    ):
        self.engine, self.sender, self.proto, self.cfg = engine, sender, protocol, config
        self.sub, self.publish, self.maps, self.heartbeat = scenes, publish, maps, heartbeat
        self.spec = engine.spec
        self.log = log
        self.bundle_hash = engine.bundle.short_hash
        self.precision = engine.precision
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
        self._started = time.monotonic()
        self._next_status = 0.0
        heartbeat.state, heartbeat.bundle_hash, heartbeat.precision = self.state, self.bundle_hash, self.precision
        heartbeat.limits_hash, heartbeat.engine = config.limits.short_hash, EngineKind(engine.name.upper())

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
            engine=self.engine.name,
            engine_detail=self.engine.describe(),
            control=dict(self.sender.last_control),
        )
        try:
            self.publish.status(msg)
        except Exception:  # a closing session must not take the loop down
            pass

    def _set_state(self, state: State) -> None:
        if state != self.state:
            self.log(f"tiwm-runtime: state {self.state} -> {state}")
            self.state = self.heartbeat.state = state
            if state in (State.STALE, State.FAULT, State.WARMING):
                self.sender.withdraw()
                self._last_valid = None

    def _fault(self, reason: str, message: str) -> None:
        self.counters.faults += 1
        self.counters.skip(reason)
        self.log(f"tiwm-runtime: {message}")
        self._set_state(State.FAULT)

    # --- one tick -------------------------------------------------------------------------------
    def tick(self, payload: bytes, arrival_ns: int, arrival_wall_ns: int, source: str | None = None) -> None:
        c, sw = self.counters, Stopwatch()
        arrival_s, period = arrival_ns / 1e9, self.expected_period_s
        if self.stream.foreign(source, arrival_s, period):  # another publisher while ours is alive: not decoded
            c.reject("foreign_source")
            return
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
            return
        h = scene.header
        if timeline in NEW_TIMELINE:  # bound anew, or a timeline the old one gave way to: history is void
            self.sub.prefer(self.stream.source)
            if self._last_capture_ns is not None:
                self.ring.clear()
                c.resets += 1
            self._periods.clear()
            self._last_capture_ns = None
            self._last_valid = None
        if (
            self._last_capture_ns is not None
            and 0 < h.capture_time_ns - self._last_capture_ns < RATE_LIMIT_SHARE * 1e9 / self.cfg.max_rate_hz
        ):
            c.skip("rate_limited")  # faster than the ring is sized for: decimate, keep CPU bounded
            return
        # --- the stream's timing: period, drops, gaps -------------------------------------------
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
        sw.lap("decode")
        # --- rasterize the newest frame in its own ego frame, encode it once, ring it -------------
        self.rasterizer.rasterize(scene, out=self.bev)
        sw.lap("raster")
        try:
            tokens = self.engine.encode(self.bev)
        except Exception as exc:  # ORT failure: count, fault, keep serving
            return self._fault("inference_error", f"encoder failed: {exc}")
        self.ring.push(h.capture_time_ns, h.seq, tokens)
        sw.lap("encode")
        # --- plan only over a complete strided history -------------------------------------------
        history, seqs = self.ring.history(h.capture_time_ns)
        if history is None:
            needed = (self.spec.history.frames - 1) * self.spec.history.stride_s - self.spec.history.tolerance_s
            warming = self.ring.span_s() < needed
            c.skip("warming" if warming else "history_gap")
            self._set_state(State.WARMING if warming else State.DEGRADED)
            return
        try:
            raw = self.engine.plan(history)
            sw.lap("plan")
            points, headings, replaced = postprocess(raw)
        except InvalidPlan as exc:
            return self._fault("invalid_plan", f"plan rejected: {exc}")
        except Exception as exc:  # ORT failure: count, fault, keep serving
            return self._fault("inference_error", f"planner failed: {exc}")
        sw.lap("post")
        # --- the plan's own physics: a plan that fails is sent flagged INVALID, never as OK -------
        dt = self.spec.trajectory.dt_s
        pose = PlanPose(h.capture_time_ns, scene.ego.x, scene.ego.y, scene.ego.yaw)
        reference = self._last_valid
        if reference is not None and h.capture_time_ns - reference[1].capture_time_ns > DEVIATION_BASE_S * 1e9:
            reference = None
        failed = check_plan(points, dt, self.cfg.limits.plan_check, pose, reference)
        for v in failed:
            c.plan_check[v.check] = c.plan_check.get(v.check, 0) + 1
        if not failed:
            self._last_valid = (points, pose)
        sw.lap("check")
        ready_ns = time.monotonic_ns()
        latency_ms = (ready_ns - arrival_ns) / 1e6
        late = latency_ms > self.cfg.budget_ms
        conflict = bool(self.stream.conflicts(arrival_s))  # a second publisher on the key: say so
        degraded = self.drop_ratio > DEGRADE_DROP_RATIO or bool(failed) or conflict
        status = Status.INVALID if failed else Status.LATE if late else Status.DEGRADED if degraded else Status.OK
        plan = Plan(self._plan_seq, h.seq, h.capture_time_ns, status, points, self.spec.trajectory.dt_s, latency_ms)
        frames = self.proto.pack_plan(plan)
        sw.lap("pack")
        age_at_ready_s = (time.time_ns() - h.capture_time_ns) / 1e9  # capture to now by the wall clocks
        self.sender.submit(plan, frames, ready_ns / 1e9, age_at_ready_s)
        sw.lap("send")
        c.planned += 1
        c.late += late
        c.invalid += bool(failed)
        c.outliers_replaced += replaced
        self._set_state(State.DEGRADED if degraded else State.ACTIVE)
        frame_age_ms = (time.time_ns() - h.capture_time_ns) / 1e6
        msg = plan_msg.PlanMessage(
            version=plan_msg.PLAN_VERSION,
            plan_seq=self._plan_seq,
            scene_seq=h.seq,
            capture_time_ns=h.capture_time_ns,
            status=status,
            points=points_to_bytes(points),
            headings=np.asarray(headings, "<f4").tobytes(),
            point_dt=self.spec.trajectory.dt_s,
            latency_ms=latency_ms,
            frame_age_ms=frame_age_ms,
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
        self.engine.warm_up(self.cfg.warmup_runs, stop)
        self.rasterizer.rasterize(_empty_scene(self.cfg.vehicle), out=self.bev)
        if self.cfg.freeze_gc:
            gc.collect()
            gc.freeze()  # everything allocated so far is permanent: keep it out of collections
            gc.disable()  # collect young objects when idle instead (below), never mid-tick
        self._set_state(State.WARMING)

    def run(self, stop: threading.Event) -> None:
        self.warm_up(stop)
        while not stop.is_set():
            now = time.monotonic()
            last = self.stream.last_accept_s  # the watchdog starts with the first accepted scene
            watchdog_s = STALE_PERIODS * self.expected_period_s
            deadline = self._next_status if last is None else min(self._next_status, last + watchdog_s)
            item = self.sub.get(timeout=max(0.0, deadline - now))
            if item is not None:
                self.tick(*item)
                if self.state == State.STALE and self.stream.last_accept_s != last:  # accepted: the stream is back
                    self._set_state(State.WARMING)
            self._update_heartbeat()
            now = time.monotonic()
            last = self.stream.last_accept_s
            if last is not None and now - last >= watchdog_s and self.state != State.STALE:
                self._set_state(State.STALE)
            if now >= self._next_status:
                self.publish_status()
                self._next_status = now + STATUS_PERIOD_S
            if self.cfg.freeze_gc and self.sub.pending() == 0:
                gc.collect(0)

    def close(self) -> None:
        """STOPPED on the status topic (the heartbeat says it too); the inputs and outputs
        belong to whoever handed them in."""
        self._set_state(State.STOPPED)
        self.publish_status()
        gc.enable()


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


def _empty_scene(vehicle: str):
    from tiwm.io.scene.schema import Header, Pose, Scene

    return Scene(Header(1, vehicle, 0, 1, "warmup", 0), Pose(0.0, 0.0, 0.0), [], b"")
