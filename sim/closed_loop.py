"""One closed-loop scenario: the synthetic world publishes scenes over Zenoh, a planner (the real
tiwm-runtime process, or a baseline) answers on a real python-can bus, and a vehicle model drives
the ego from the control targets it receives: in lockstep on simulated time (tiwm.sim.lockstep, the
default), or on the wall clock (`--clock wall`).

    world (20 Hz) --scene, 10 Hz, Zenoh--> tiwm-runtime --CAN (udp_multicast)--> PlanReceiver (E2E)
        ^                                                                              |
        +------------------------- vehicle model <-- control target (fresh, valid) ---+

The simulator is the vehicle's side of the bus: it accepts a control target only when every E2E
check passes and its status allows, and runs its minimal-risk manoeuvre when targets stop or the
runtime is unhealthy (tiwm.sim.mrm). Faults are injected from here (tiwm.sim.faults); the history
(tiwm.sim.history) keeps what the score is computed from.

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
from tiwm.io.recording import RecordingWriter
from tiwm.io.scene.schema import SCHEMA_VERSION, Header, Pose, Scene, encode, points_to_bytes, speeds_to_bytes
from tiwm.io.zenoh.transport import BoundedSubscriber, Keys, MapServer, make_config, open_session
from tiwm.world.synthetic import EGO_LENGTH_M, EGO_WIDTH_M, SIM_DT, SIM_HZ

from . import baselines
from .faults import Faults
from .geometry import MapGeometry
from .history import EGO_SCHEMA, History, agents_of
from .lockstep import CLOCKS, INVALID_POLICY, LockstepClock, SimulatedSender
from .metrics import EgoTrack, score_scenario
from .mrm import Supervisor
from .scenario import ExpertLog, Scenario
from .vehicle import Vehicle, VehicleParams
from .wallclock import WallClock

BIN = Path(sys.executable).parent
ENDPOINT = "tcp/127.0.0.1:7447"  # inside the scenario's own namespace
GROUP = "239.74.163.2"
VEHICLE = "ego"
SCENE_EVERY = 2  # world steps per scene: 10 Hz
READY_TIMEOUT_S = 120.0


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
        route, limits = points_to_bytes(self.path.points[near]), speeds_to_bytes(self.path.legal[near])
        return Scene(header, Pose(x, y, yaw), agents, route, route_speed_limits=limits)


class RuntimePlanner:
    """The deployed artefact: tiwm-runtime as its own process, CAN on udp_multicast."""

    reports_status = True  # its status after every scene says what it made of it (--lockstep)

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
            history = History(rec, outputs, wall0, scenario.lead_in_s)
            loop = _Loop(scenario, log, world, params, listener, planner, pub, history, wall0)
            if clock == "lockstep":
                policy = _runtime_option(runtime_args, "--invalid-plan") or INVALID_POLICY
                sender = SimulatedSender(scenario.fd, latency_s + scenario.extra_latency_s, invalid_policy=policy)
                loop.clock = LockstepClock(sender, planner, loop.put, loop.poll)
            else:
                loop.clock = WallClock(t0, scenario.extra_latency_s, loop.put)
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
    arrays = history.arrays(log.ego)
    np.savez_compressed(
        out_dir / "history.npz",
        rows=arrays["rows"],
        expert=arrays["expert"],
        agents=arrays["agents"],
        agent_steps=arrays["agent_steps"],
    )
    return result


class _Loop:
    """20 Hz world steps and a scene every second one, on a clock (tiwm.sim.lockstep's or
    tiwm.sim.wallclock's). Each step: the clock begins it; the car takes its control targets and its
    supervisor (tiwm.sim.mrm) decides on the minimal-risk manoeuvre; the vehicle moves; the world
    places the ego and moves its agents; the scene goes out (unless a fault, tiwm.sim.faults, holds
    it back); the history keeps it all."""

    clock: LockstepClock | WallClock

    def __init__(self, scenario, log, world, params, listener, planner, pub, history: History, wall0_ns: int):
        self.sc, self.log, self.world, self.params = scenario, log, world, params
        self.listener, self.planner, self.pub, self.history, self.wall0_ns = listener, planner, pub, history, wall0_ns
        self.supervisor = Supervisor(scenario.lead_in_s)
        self.faults = Faults(scenario, planner)
        self.vehicle: Vehicle | None = None
        self.states: collections.defaultdict[str, float] = collections.defaultdict(float)  # scored s by runtime state

    def run(self) -> None:
        for step in range(self.sc.steps):
            now = step * SIM_DT
            self.clock.begin_step(now)
            self._take_events()
            for tgt in self.clock.due(now):
                self.supervisor.follow(self.vehicle, tgt.time_s, tgt.status, tgt.speed, tgt.accel, tgt.curvature)
            engaged = step >= self.sc.engage_step
            if step == self.sc.engage_step:
                self._engage(step, now)
            state = self.clock.runtime_state(now)
            pose, speed, accel, kappa = self._drive(now, state) if engaged else self._replay(step)
            self.world.place_ego(step, pose, speed, engaged)
            mrm = bool(self.vehicle is not None and self.vehicle.mrm_since is not None)
            target_speed = self.supervisor.target_speed
            self.history.step((now, *pose, speed, accel, kappa, mrm, engaged, target_speed))
            if step % SCENE_EVERY == 0:
                self._scene(step, now, pose, engaged)
                self.history.ego(now, pose, speed, accel, kappa, target_speed, mrm, state, engaged)
            self.poll()
            self.world.advance()
        self.faults.restore()

    # --- the phases of a step --------------------------------------------------------------------
    def _take_events(self) -> None:
        """The bus's frames, as the car's receiver assembled them."""
        names = self.listener.rx.proto.names
        for kind, value, arrival in self.listener.drain():
            if kind == "control" and self.clock.follows_bus_targets:
                status = names["STATUS"][int(value["STATUS"])]
                speed, accel, kappa = value["TARGET_SPEED"], value["TARGET_ACCEL"], value["TARGET_CURVATURE"]
                self.supervisor.follow(self.vehicle, arrival, status, speed, accel, kappa)
            elif kind == "heartbeat" and "STATE" in value:
                self.clock.heartbeat(arrival, names["STATE"][int(value["STATE"])])
            elif kind == "plan":
                self.clock.on_plan(value)
                self.history.plan(value, arrival)

    def _engage(self, step: int, now: float) -> None:
        """The vehicle model takes over from the log, in its state: speed, steering, acceleration."""
        log = self.log
        x, y, yaw, speed, _ = log.ego[step]
        self.vehicle = Vehicle(self.params, x, y, yaw, speed, now)
        kappa = _path_curvature(self.world.path, float(log.ego[step, 4]))
        self.vehicle.delta = math.atan(self.params.wheelbase_m * kappa)
        if step + 1 < len(log.ego):
            self.vehicle.a = float(log.ego[step + 1, 3] - speed) * SIM_HZ

    def _drive(self, now: float, state: str) -> tuple:
        v = self.vehicle
        assert v is not None
        self.supervisor.check(v, now, state)
        v.advance(now)
        self.states[state] += SIM_DT
        return v.pose(), v.v, v.a, v.curvature

    def _replay(self, step: int) -> tuple:
        """The lead-in: the ego where the log has it."""
        log = self.log
        x, y, yaw, speed, s = (float(v) for v in log.ego[step])
        accel = float(log.ego[min(step + 1, len(log.ego) - 1), 3] - speed) * SIM_HZ
        return (x, y, yaw), speed, accel, _path_curvature(self.world.path, s)

    def _scene(self, step: int, now: float, pose, engaged: bool) -> None:
        agents = self.world.agents(step)
        self.history.agents(step, agents)
        if engaged and not self.faults.at(now - self.sc.lead_in_s):
            return
        scene = self.world.scene(step // SCENE_EVERY, self.wall0_ns + int(round(now * 1e9)), pose, agents)
        self.clock.publish(step, now, scene, encode(scene))

    # --- what the clocks call ----------------------------------------------------------------------
    def put(self, payload: bytes, scene: Scene, step: int) -> None:
        """A scene onto Zenoh, into the recording, and to an in-process planner."""
        self.pub.put(payload, source_info=zenoh.SourceInfo(self.pub.id, scene.header.seq))
        self.history.scene(payload, scene, step)
        self.planner.on_scene(scene, step)

    def poll(self, wait_s: float = 0.0) -> None:
        """The bus's events, and the runtime's outputs on Zenoh (waiting up to wait_s for a status)."""
        self._take_events()
        status = self.history.runtime_outputs(wait_s)
        if status is not None:
            self.clock.on_status(status)

    # --- the result ------------------------------------------------------------------------------
    def result(self, geo: MapGeometry, planner_out: dict) -> dict:
        sc, log = self.sc, self.log
        rows = np.array(self.history.rows, dtype=float)
        scored = [(k, ag) for k, ag in self.history.samples if k >= sc.engage_step]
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
            "mrm": self.supervisor.events,
            "mrm_s": float(sum(rows[idx, 7]) / SIM_HZ * SCENE_EVERY),
            "runtime_states_s": {k: round(v, 2) for k, v in self.states.items()},
            "targets_followed": self.supervisor.followed,
            "targets_ignored": self.supervisor.ignored,
            "plans_received": len(self.history.received_plans),
            "faults": self.faults.log,
            "planner": planner_out,
        } | self.clock.result(rows)


def _runtime_option(args: tuple[str, ...], name: str) -> str | None:
    """The value of one of tiwm-runtime's options among its arguments (NAME=VALUE or NAME VALUE)."""
    for i, a in enumerate(args):
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
        if a == name and i + 1 < len(args):
            return args[i + 1]
    return None


def _path_curvature(path, s: float) -> float:
    ds = 2.0
    h0, h1 = np.interp([s - ds, s + ds], path.s, path.heading)
    return float((h1 - h0) / (2 * ds))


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
