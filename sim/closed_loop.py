"""One closed-loop scenario: the synthetic world publishes scenes over Zenoh, a planner (the real
tiwm-runtime process, or a baseline) answers on a real python-can bus, and a vehicle model drives
the ego from the control targets it receives: in lockstep on simulated time (tiwm.sim.lockstep, the
default), or on the wall clock (`--clock wall`).

    world (20 Hz) --scene, 10 Hz, Zenoh--> tiwm-runtime --CAN (udp_multicast)--> PlanReceiver (E2E)
        ^                                                                              |
        +------------------------- vehicle model <-- control target (fresh, valid) ---+

The simulator is the vehicle's side of the bus: it accepts a control target only when every E2E
check passes and its status is OK, DEGRADED or LATE. When no such target arrived within 0.5 s
(Autoware's vehicle_cmd_gate heartbeat timeout), or the runtime says STALE or FAULT (or stops:
its heartbeat on the wall clock, its status after each scene in lockstep),
the vehicle runs its minimal-risk manoeuvre (tiwm.sim.vehicle) and resumes when a fresh target and
a healthy heartbeat return; every manoeuvre is counted. Faults are injected from here: the runtime
killed, the scene stream stalled, the CAN bus refusing frames (the namespace's multicast route
removed, as the benchmark's outage does).

It runs inside a private network namespace (udp_multicast must never leave the machine):
`python -m tiwm.sim.closed_loop` is what tiwm-sim starts there, one process per scenario, each
with its own router, runtime process and buses.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import zenoh

from tiwm.io.can.receiver import PlanReceiver
from tiwm.io.host.netns import wait_listening
from tiwm.io.plan import Plan, State, Status
from tiwm.io.recording import RecordingWriter
from tiwm.io.scene.schema import SCHEMA_VERSION, Header, Pose, Scene, encode, points_to_bytes
from tiwm.io.zenoh.messages import decode_status
from tiwm.io.zenoh.transport import BoundedSubscriber, Keys, MapServer, make_config, open_session

from . import baselines
from .geometry import MapGeometry
from .lockstep import CLOCKS, OUTCOME_TIMEOUT_S, PLAN_FRAMES_TIMEOUT_S, SERVES_NO_PLAN, SimulatedSender
from .metrics import Agents, EgoTrack, score_scenario
from .scenario import CAN_REFUSAL_S, SCENE_STALL_S, ExpertLog, Scenario
from .vehicle import Target, Vehicle, VehicleParams
from .world import EGO_LENGTH_M, EGO_WIDTH_M, SIM_DT, SIM_HZ

BIN = Path(sys.executable).parent
ENDPOINT = "tcp/127.0.0.1:7447"  # inside the scenario's own namespace
GROUP = "239.74.163.2"
MULTICAST_ROUTE = "224.0.0.0/4"
VEHICLE = "ego"
FRESH_S = 0.5  # Autoware vehicle_cmd_gate: a command older than this is a timeout
FOLLOWED = (Status.OK, Status.DEGRADED, Status.LATE)
SCENE_EVERY = 2  # world steps per scene: 10 Hz
READY_TIMEOUT_S = 120.0
EGO_SCHEMA = {
    "type": "object",
    "title": "tiwm.sim.Ego",
    "properties": {
        k: {"type": "number"}
        for k in ("t_s", "x", "y", "yaw", "speed_mps", "accel_mps2", "curvature_per_m", "target_speed_mps")
    }
    | {"mrm": {"type": "boolean"}, "runtime_state": {"type": "string"}, "engaged": {"type": "boolean"}},
}


class CanListener:
    """The vehicle's side of the bus: every frame through the project's receiver (E2E, counters,
    whole plans); control targets, heartbeats and plans with their arrival time."""

    def __init__(self, fd: bool, t0: float):
        self.bus = can.Bus(interface="udp_multicast", channel=GROUP, fd=fd)
        self.rx = PlanReceiver(fd)
        self.t0 = t0
        self._events: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tiwm-sim-can", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        offset = time.monotonic() - time.time()  # the kernel stamps frames on the wall clock
        while not self._done.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None or msg.is_error_frame:
                continue
            arrival = (msg.timestamp + offset if msg.timestamp else time.monotonic()) - self.t0
            events = self.rx.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp)
            if events:
                with self._lock:
                    self._events.extend((kind, value, arrival) for kind, value in events)

    def drain(self) -> list:
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=1.0)
        self.bus.shutdown()


class World:
    """The other agents: a replay of the expert's log (non-reactive) or the world's own IDM and
    right-of-way rules answering the ego where the vehicle model put it (reactive)."""

    def __init__(self, scenario: Scenario, log: ExpertLog):
        self.scenario, self.log = scenario, log
        self.sim = scenario.world() if scenario.reactive else None
        self.path = log.world.paths[log.route_index]
        self.ego_s = float(log.ego[0, 4])

    def agents(self, step: int) -> list:
        return self.sim.agents() if self.sim is not None else self.log.agents[min(step, len(self.log.agents) - 1)]

    def place_ego(self, step: int, pose, speed: float, engaged: bool) -> None:
        if self.sim is not None and engaged:
            self.sim.set_ego(float(pose[0]), float(pose[1]), float(pose[2]), speed)
        if self.sim is not None:
            self.ego_s = self.sim.ego.s
        else:
            self.ego_s, _ = self.path.project(pose[0], pose[1], self.ego_s)

    def advance(self) -> None:
        if self.sim is not None:
            self.sim.step()

    def scene(self, seq: int, capture_ns: int, pose, agents) -> Scene:
        near = np.abs(self.path.s - self.ego_s) <= 120.0  # the route as tiwm-scenes gives it
        header = Header(SCHEMA_VERSION, VEHICLE, seq, capture_ns, self.log.world.map_id, 1)
        x, y, yaw = (float(v) for v in pose)
        return Scene(header, Pose(x, y, yaw), agents, points_to_bytes(self.path.points[near]))


class RuntimePlanner:
    """The deployed artefact: tiwm-runtime as its own process, CAN on udp_multicast."""

    def __init__(self, bundle: Path, fd: bool, out_dir: Path, extra_args: tuple[str, ...], lockstep: bool):
        self.stats_path = out_dir / "runtime.json"
        args = [str(BIN / "tiwm-runtime"), "--zenoh", ENDPOINT, "--model", str(bundle), "-i", "udp_multicast"]
        args += ["-c", GROUP, "--stats-json", str(self.stats_path), *(["--fd"] if fd else []), *extra_args]
        if lockstep:  # each scene's outcome on the status; the scenes' simulated time is its clock
            args += ["--lockstep"]
        self.proc = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1")
        )
        self.warmed = threading.Event()
        self.stdout: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.stdout.append(line.rstrip())
            if "-> WARMING" in line:
                self.warmed.set()
        self.warmed.set()

    def ready(self, timeout: float) -> bool:
        return self.warmed.wait(timeout) and self.proc.poll() is None

    def on_scene(self, scene: Scene, step: int) -> None:
        pass  # it reads the scenes off Zenoh itself

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        self.proc.kill()

    def abort(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()

    def finish(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            _, err = self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        stats = json.loads(self.stats_path.read_text()) if self.stats_path.is_file() else {}
        return {
            "rc": self.proc.returncode,
            "counters": stats.get("counters", {}),
            "unreconciled": stats.get("unreconciled"),
            "plan_check": stats.get("plan_check", {}),
            "gate_clamps": stats.get("gate_clamps", {}),
            "latency_ms": [r["latency_ms"] for r in stats.get("records", [])],
            "stderr": err[-1500:],
        }


def _set_multicast_route(present: bool) -> None:
    subprocess.run(["ip", "route", "add" if present else "del", MULTICAST_ROUTE, "dev", "lo"], check=True)


def run(
    scenario: Scenario,
    bundle: Path | None,
    out_dir: Path,
    runtime_args: tuple[str, ...] = (),
    logs: Path | None = None,
    clock: str = "lockstep",
    latency_s: float = 0.0,
) -> dict:
    """The scenario, start to end; the score and everything behind it (also written to out_dir).
    In lockstep the first control target from a plan comes latency_s (plus the scenario's extra
    latency) after its scene's capture."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log = ExpertLog.cached(scenario, logs)
    geo = MapGeometry(log.world)
    world = World(scenario, log)
    params = VehicleParams().slower() if scenario.slow_actuator else VehicleParams()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    router = subprocess.Popen([str(BIN / "tiwm-router"), "--listen", ENDPOINT], stdout=subprocess.DEVNULL, env=env)
    planner: RuntimePlanner | baselines.Baseline | None = None
    listener: CanListener | None = None
    session = None
    outputs: dict[str, BoundedSubscriber] = {}
    server: MapServer | None = None
    try:
        wait_listening(ENDPOINT)
        session = open_session(make_config([ENDPOINT], "client"))
        keys = Keys(VEHICLE)
        map_payload = encode(log.world.to_message())
        server = MapServer(session, keys.map, map_payload)
        pub = session.declare_publisher(keys.scene)
        outputs = {k: BoundedSubscriber(session, key, 64) for k, key in (("plan", keys.plan), ("status", keys.status))}
        if scenario.planner == "runtime":
            if bundle is None:
                raise ValueError("the runtime planner needs a bundle")
            planner = RuntimePlanner(bundle, scenario.fd, out_dir, runtime_args, clock == "lockstep")
            if not planner.ready(READY_TIMEOUT_S):
                raise RuntimeError(f"tiwm-runtime did not start: {planner.finish()['stderr']}")
            deadline = time.monotonic() + 20
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
        else:
            planner = baselines.make(scenario.planner, log, GROUP, scenario.fd)
        listener = CanListener(scenario.fd, time.monotonic())
        time.sleep(0.2)  # the listener has joined the group before the first scene
        t0, wall0 = time.monotonic(), time.time_ns()
        listener.t0 = t0
        with RecordingWriter(
            out_dir / "run.mcap",
            VEHICLE,
            wall0,
            ("scene", "map", "plan", "status"),
            {"/sim/ego": ("tiwm.sim.Ego", EGO_SCHEMA)},
        ) as rec:
            rec.add("map", 0, map_payload)
            loop = _Loop(scenario, log, world, params, listener, planner, pub, rec, outputs, t0, wall0)
            if clock == "lockstep":
                loop.lockstep = SimulatedSender(scenario.fd, latency_s + scenario.extra_latency_s)
            loop.run()
        planner_out = planner.finish()
    finally:
        if listener is not None:
            listener.close()
        if planner is not None:
            planner.abort()  # after finish(): nothing left to stop
        for sub in outputs.values():
            sub.close()
        if server is not None:
            server.close()
        if session is not None:
            session.close()
        router.terminate()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
    result = loop.result(geo, planner_out)
    result["scenario"] = scenario.to_dict()
    result["name"] = scenario.name
    result["clock"] = {"kind": clock, "latency_s": latency_s if clock == "lockstep" else None}
    result["situation"] = log.situation(scenario)
    result["receiver"] = {
        "errors": listener.rx.errors,
        "plans": listener.rx.plans,
        "lost_frames": listener.rx.lost_frames,
    }
    (out_dir / "result.json").write_text(json.dumps(result))
    arrays = loop.arrays()
    np.savez_compressed(
        out_dir / "history.npz",
        rows=arrays["rows"],
        expert=arrays["expert"],
        agents=arrays["agents"],
        agent_steps=arrays["agent_steps"],
    )
    return result


class _Loop:
    """20 Hz world steps, a scene every second step: paced by the wall clock, or in lockstep with the
    planner (`lockstep` set: each scene waits for its plan, and the targets come on simulated time)."""

    def __init__(self, scenario, log, world, params, listener, planner, pub, rec, outputs, t0, wall0):
        self.sc, self.log, self.world, self.params = scenario, log, world, params
        self.listener, self.planner, self.pub, self.rec, self.outputs = listener, planner, pub, rec, outputs
        self.t0, self.wall0 = t0, wall0
        self.lockstep: SimulatedSender | None = None
        self.vehicle: Vehicle | None = None
        self.last_target: tuple[float, float] | None = None  # (time s, speed) of the last followed target
        self.last_heartbeat: tuple[float, State] | None = None
        self.rows: list[tuple] = []  # per step: t, x, y, yaw, v, a, kappa, mrm, engaged, target speed
        self.step_starts: list[float] = []  # wall clock: when each step began (s since t0)
        self.samples: list[tuple[int, list]] = []  # (step, agents) at each scene
        self.states: collections.defaultdict[str, float] = collections.defaultdict(float)  # scored s by runtime state
        self.mrm_events: list[dict] = []
        self.received_plans: list[dict] = []
        self.scene_poses: dict[int, tuple] = {}
        self.targets_followed = self.targets_ignored = 0
        self.pending_scenes: collections.deque = collections.deque()  # (publish at s, seq, payload, scene)
        self.fault_log: list[str] = []
        # lockstep: the plans off the bus by scene, the runtime's newest status, what it has planned so far
        self.plans_by_seq: dict[int, Plan] = {}
        self.status = None
        self.scenes_published = self.planned_seen = self.misses = 0
        self.died_at: float | None = None  # when the planner was first seen dead (simulated s)

    # --- the vehicle's inputs -------------------------------------------------------------------
    def _take_events(self) -> None:
        names = self.listener.rx.proto.names
        for kind, value, arrival in self.listener.drain():
            if kind == "control" and self.lockstep is None:
                status = names["STATUS"][int(value["STATUS"])]
                self._follow(arrival, status, value["TARGET_SPEED"], value["TARGET_ACCEL"], value["TARGET_CURVATURE"])
            elif kind == "heartbeat" and "STATE" in value:
                self.last_heartbeat = (arrival, names["STATE"][int(value["STATE"])])
            elif kind == "plan":
                if self.lockstep is not None:
                    self.plans_by_seq[value.scene_seq] = value
                self.received_plans.append(
                    {"t_s": arrival, "scene_seq": value.scene_seq, "status": str(value.status), "points": value.points}
                )

    def _follow(self, time_s: float, status: str, speed: float, accel: float, curvature: float) -> None:
        """A control target as the vehicle's side takes it: followed when its status allows."""
        if status not in FOLLOWED:
            self.targets_ignored += 1
            return
        self.targets_followed += 1
        self.last_target = (time_s, speed)
        if self.vehicle is not None:
            self.vehicle.command(Target(time_s, speed, accel, curvature))

    def _runtime_state(self, now: float) -> str:
        if self.lockstep is not None:  # what the planner said after the newest scene
            if not self.planner.alive():  # its heartbeat stops: the car notices it FRESH_S later
                self.died_at = now if self.died_at is None else self.died_at
                if now - self.died_at > FRESH_S:
                    return "NO_HEARTBEAT"
            if isinstance(self.planner, RuntimePlanner):
                return self.status.state if self.status is not None else str(State.INIT)
            return str(State.ACTIVE)
        if self.last_heartbeat is None or now - self.last_heartbeat[0] > FRESH_S:
            return "NO_HEARTBEAT"
        return str(self.last_heartbeat[1])

    def _supervise(self, now: float, state: str) -> None:
        """The minimal-risk manoeuvre: entered on a stale target or an unhealthy heartbeat, left when both recover."""
        v = self.vehicle
        assert v is not None
        arrived = self.last_target[0] if self.last_target is not None else -math.inf
        fresh = now - arrived <= FRESH_S
        healthy = state not in ("STALE", "FAULT", "NO_HEARTBEAT")
        if v.mrm_since is None and not (fresh and healthy):
            why = "no fresh target" if not fresh else f"heartbeat {state}"
            v.start_mrm()
            self.mrm_events.append({"start_s": now - self.sc.lead_in_s, "why": why, "end_s": None})
        elif v.mrm_since is not None and fresh and healthy and arrived > v.mrm_since:
            v.end_mrm()
            self.mrm_events[-1]["end_s"] = now - self.sc.lead_in_s

    # --- lockstep ------------------------------------------------------------------------------
    def _await_plan(self, seq: int) -> Plan | None:
        """The plan the planner made of scene seq, as the bus delivered it; None when it made none
        (warming, a rejected scene, dead) or missed (no answer in time: counted)."""
        if not self.planner.alive():
            return None
        if isinstance(self.planner, RuntimePlanner):
            deadline = time.monotonic() + OUTCOME_TIMEOUT_S
            while not self._runtime_done(self.scenes_published):
                if not self.planner.alive():
                    return None
                if time.monotonic() > deadline:
                    self.misses += 1
                    return None
                self._record_outputs(wait_s=0.01)
            planned = self.status.counters["planned"]
            made, self.planned_seen = planned > self.planned_seen, planned
            if not made:
                return None
        deadline = time.monotonic() + PLAN_FRAMES_TIMEOUT_S
        while seq not in self.plans_by_seq:
            if time.monotonic() > deadline:
                self.misses += 1
                return None
            time.sleep(0.001)
            self._take_events()
        plan = self.plans_by_seq[seq]
        self.plans_by_seq = {k: p for k, p in self.plans_by_seq.items() if k > seq}
        return plan

    def _runtime_done(self, scenes: int) -> bool:
        """Whether the runtime's newest status counts `scenes` scenes taken and finished."""
        c = self.status.counters if self.status is not None else None
        return c is not None and c["received"] - c["pending"] >= scenes

    # --- faults ----------------------------------------------------------------------------------
    def _faults(self, scored_s: float, step: int) -> bool:
        """Inject the scenario's fault; whether the scene of this step is published."""
        fault, at = self.sc.fault, self.sc.fault_at_s
        if fault == "runtime_killed" and scored_s >= at and "killed" not in self.fault_log:
            self.planner.kill()
            self.fault_log.append("killed")
        elif fault == "can_refusal":
            if at <= scored_s < at + CAN_REFUSAL_S and "route_removed" not in self.fault_log:
                _set_multicast_route(False)
                self.fault_log.append("route_removed")
            elif (
                scored_s >= at + CAN_REFUSAL_S
                and "route_removed" in self.fault_log
                and "route_back" not in self.fault_log
            ):
                _set_multicast_route(True)
                self.fault_log.append("route_back")
        elif fault == "scene_stall":
            return not (at <= scored_s < at + SCENE_STALL_S)
        return True

    # --- the loop --------------------------------------------------------------------------------
    def run(self) -> None:
        sc, log = self.sc, self.log
        engage = sc.engage_step
        for step in range(sc.steps):
            now = step * SIM_DT
            if self.lockstep is None:
                delay = self.t0 + now - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                self.step_starts.append(time.monotonic() - self.t0)
                self._flush_scenes(time.monotonic() - self.t0)
                self._take_events()
            else:
                self._take_events()
                for tgt in self.lockstep.due(now):
                    self._follow(tgt.time_s, tgt.status, tgt.speed, tgt.accel, tgt.curvature)
            engaged = step >= engage
            if step == engage:
                x, y, yaw, speed, _ = log.ego[step]
                self.vehicle = Vehicle(self.params, x, y, yaw, speed, now)
                kappa = _path_curvature(self.world.path, float(log.ego[step, 4]))
                self.vehicle.delta = math.atan(self.params.wheelbase_m * kappa)
                if step + 1 < len(log.ego):
                    self.vehicle.a = float(log.ego[step + 1, 3] - speed) * SIM_HZ
            state = self._runtime_state(now)
            if engaged:
                assert self.vehicle is not None
                self._supervise(now, state)
                self.vehicle.advance(now)
                pose, speed = self.vehicle.pose(), self.vehicle.v
                accel, kappa = self.vehicle.a, self.vehicle.curvature
                self.states[state] += SIM_DT
            else:
                x, y, yaw, speed, s = (float(v) for v in log.ego[step])
                pose = (x, y, yaw)
                accel = float(log.ego[min(step + 1, len(log.ego) - 1), 3] - speed) * SIM_HZ
                kappa = _path_curvature(self.world.path, float(s))
            self.world.place_ego(step, pose, speed, engaged)
            mrm = bool(self.vehicle is not None and self.vehicle.mrm_since is not None)
            target_speed = float(self.last_target[1]) if self.last_target else math.nan
            self.rows.append((now, *pose, speed, accel, kappa, mrm, engaged, target_speed))
            if step % SCENE_EVERY == 0:
                agents = self.world.agents(step)
                self.samples.append((step, agents))
                publish = self._faults(now - sc.lead_in_s, step) if engaged else True
                if publish:
                    self._publish(step, now, pose, agents)
                self._record_ego(now, pose, speed, accel, kappa, target_speed, mrm, state, engaged)
            self._record_outputs()
            self.world.advance()
        if "route_removed" in self.fault_log and "route_back" not in self.fault_log:
            _set_multicast_route(True)

    def _publish(self, step: int, now: float, pose, agents) -> None:
        """The scene of this step: on the wall clock after its extra latency; in lockstep at once, then
        its plan awaited and handed to the simulated control cycle."""
        seq = step // SCENE_EVERY
        scene = self.world.scene(seq, self.wall0 + int(round(now * 1e9)), pose, agents)
        self.scene_poses[seq] = pose
        if self.lockstep is None:
            self.pending_scenes.append((now + self.sc.extra_latency_s, seq, encode(scene), scene, step))
            self._flush_scenes(time.monotonic() - self.t0)
            return
        self._put(encode(scene), scene, step)
        self.scenes_published += 1
        plan = self._await_plan(seq)
        if plan is not None:
            self.lockstep.take(plan, now)
        if not self.planner.alive() or self._runtime_state(now) in SERVES_NO_PLAN:  # as its sender would
            self.lockstep.withdraw()

    def _record_ego(self, now, pose, speed, accel, kappa, target_speed, mrm, state, engaged) -> None:
        self.rec.add_json(
            "/sim/ego",
            int(now * 1e9),
            {
                "t_s": now - self.sc.lead_in_s,
                "x": pose[0],
                "y": pose[1],
                "yaw": pose[2],
                "speed_mps": speed,
                "accel_mps2": accel,
                "curvature_per_m": kappa,
                "target_speed_mps": target_speed if math.isfinite(target_speed) else -1.0,
                "mrm": mrm,
                "runtime_state": state,
                "engaged": engaged,
            },
        )

    def _flush_scenes(self, now: float) -> None:
        while self.pending_scenes and self.pending_scenes[0][0] <= now + 1e-4:
            _, seq, payload, scene, step = self.pending_scenes.popleft()
            self._put(payload, scene, step)

    def _put(self, payload: bytes, scene: Scene, step: int) -> None:
        self.pub.put(payload, source_info=zenoh.SourceInfo(self.pub.id, scene.header.seq))
        self.rec.add("scene", int(step * SIM_DT * 1e9), payload, publish_ns=scene.header.capture_time_ns)
        self.planner.on_scene(scene, step)

    def _record_outputs(self, wait_s: float = 0.0) -> None:
        """The runtime's plans and status into the recording (the newest status kept, for lockstep)."""
        for kind, sub in self.outputs.items():
            timeout = wait_s if kind == "status" else 0
            while (item := sub.get(timeout=timeout)) is not None:
                self.rec.add(kind, item[2] - self.wall0, item[0])
                if kind == "status":
                    self.status = decode_status(item[0])
                timeout = 0

    # --- the result ------------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        """What the score was computed from (rescore() reads it back): the ego each step, the expert,
        and the agents at each scene (id, pedestrian, x, y, yaw, length, width, speed; NaN-padded)."""
        rows = np.array(self.rows, dtype=float)
        width = max((len(ag) for _, ag in self.samples), default=0)
        agents = np.full((len(self.samples), width, 8), np.nan)
        for i, (_, ag) in enumerate(self.samples):
            a = agents_of(ag)
            agents[i, : len(ag)] = np.stack([a.id, a.vru, a.x, a.y, a.yaw, a.length, a.width, a.speed], axis=1)
        steps = np.array([k for k, _ in self.samples])
        return {"rows": rows, "expert": self.log.ego[: len(rows)], "agents": agents, "agent_steps": steps}

    def _late_steps(self, rows: np.ndarray) -> int | None:
        """Wall clock: the steps that began more than a step after their time. Lockstep: None, the
        world waits for its planner by design."""
        if self.lockstep is not None:
            return None
        nominal = rows[: len(self.step_starts), 0]
        return int(np.sum(np.asarray(self.step_starts) - nominal > SIM_DT))

    def result(self, geo: MapGeometry, planner_out: dict) -> dict:
        sc, log = self.sc, self.log
        rows = np.array(self.rows, dtype=float)
        scored = [(k, ag) for k, ag in self.samples if k >= sc.engage_step]
        idx = np.array([k for k, _ in scored])
        ego = EgoTrack(
            t=rows[idx, 0] - sc.lead_in_s,
            x=rows[idx, 1],
            y=rows[idx, 2],
            yaw=rows[idx, 3],
            v=rows[idx, 4],
            a_lon=rows[idx, 5],
            a_lat=rows[idx, 4] ** 2 * rows[idx, 6],
            length=EGO_LENGTH_M,
            width=EGO_WIDTH_M,
            rear_axle_to_center=self.params.rear_axle_to_center_m,
        )
        expert = expert_track(log, idx, sc)
        agents = [agents_of(ag) for _, ag in scored]
        score = score_scenario(geo, ego, agents, expert, log.world.paths[log.route_index])
        return {
            "score": score.score,
            "metrics": score.metrics,
            "details": score.details,
            "collisions": [c.__dict__ for c in score.collisions],
            "mrm": self.mrm_events,
            "mrm_s": float(sum(rows[idx, 7]) / SIM_HZ * SCENE_EVERY),
            "runtime_states_s": {k: round(v, 2) for k, v in self.states.items()},
            "targets_followed": self.targets_followed,
            "targets_ignored": self.targets_ignored,
            "plans_received": len(self.received_plans),
            "faults": self.fault_log,
            "planner": planner_out,
            "late_steps": self._late_steps(rows),
            "lockstep_misses": self.misses if self.lockstep is not None else None,
            # lockstep: the gate that bounded the targets the car followed (the runtime's own, in
            # planner.gate_clamps, bounded its wall-clock targets, which the car did not follow)
            "sim_gate": self.lockstep.gate_stats() if self.lockstep is not None else None,
        }


def _path_curvature(path, s: float) -> float:
    ds = 2.0
    h0, h1 = np.interp([s - ds, s + ds], path.s, path.heading)
    return float((h1 - h0) / (2 * ds))


def agents_of(agents: list) -> Agents:
    n = len(agents)
    get = lambda f: np.array([getattr(a, f) for a in agents], float) if n else np.zeros(0)  # noqa: E731
    return Agents(
        id=np.array([a.id for a in agents], int) if n else np.zeros(0, int),
        vru=np.array([a.type == "pedestrian" for a in agents], bool) if n else np.zeros(0, bool),
        x=get("x"),
        y=get("y"),
        yaw=get("yaw"),
        length=get("length"),
        width=get("width"),
        speed=np.hypot(get("vx"), get("vy")),
    )


def expert_track(log: ExpertLog, steps: np.ndarray, scenario: Scenario) -> EgoTrack:
    """The expert's own run at the scored samples, as the metrics read an ego."""
    e = log.ego[steps]
    path = log.world.paths[log.route_index]
    accel = np.gradient(log.ego[:, 3], SIM_DT)[steps]
    kappa = np.array([_path_curvature(path, s) for s in e[:, 4]])
    return EgoTrack(
        t=steps * SIM_DT - scenario.lead_in_s,
        x=e[:, 0],
        y=e[:, 1],
        yaw=e[:, 2],
        v=e[:, 3],
        a_lon=accel,
        a_lat=e[:, 3] ** 2 * kappa,
        length=EGO_LENGTH_M,
        width=EGO_WIDTH_M,
        rear_axle_to_center=VehicleParams().rear_axle_to_center_m,
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tiwm.sim.closed_loop")
    p.add_argument("--scenario", required=True, help="the Scenario as JSON")
    p.add_argument("--bundle", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--runtime-arg", action="append", default=[], help="passed to tiwm-runtime")
    p.add_argument("--logs", type=Path, help="where the run keeps its expert logs (ExpertLog.cached)")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="simulated time (default) or the wall clock's")
    p.add_argument("--latency-ms", type=float, default=0.0, help="lockstep: capture to the first control target")
    return p


def main(argv: list[str] | None = None) -> int:
    """One scenario inside the caller's private network namespace (tiwm-sim starts this)."""
    a = build_parser().parse_args(argv)
    scenario = Scenario.from_dict(json.loads(a.scenario))
    result = run(scenario, a.bundle, a.out, tuple(a.runtime_arg), a.logs, a.clock, a.latency_ms / 1e3)
    print(json.dumps({"name": result["name"], "score": result["score"]}), flush=True)
    if not os.environ.get("TIWM_SIM_KEEP"):
        shutil.rmtree(a.out / "tmp", ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
