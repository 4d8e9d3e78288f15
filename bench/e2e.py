"""End-to-end harness: a real tiwm-router and tiwm-runtime in their own processes; this process
puts scenes on Zenoh and receives the runtime's CAN frames on udp_multicast. Three figures per plan:
- the compute path, from the Zenoh put of its scene to its last frame handed to the bus driver (and
  to the first control target made from it), stamped by the runtime's sender;
- the bus time that a real bus adds to that, from the DBC and the bit rates with stuffing bounds
  (udp_multicast has none: tiwm.io.can.load);
- end to end, to the arrival of its last CAN frame here: the kernel's receive timestamp of the
  commit frame (SO_TIMESTAMPNS), so that this process's own decoding is not counted.

udp_multicast must never leave the machine: run this inside a private network namespace
(`python -m tiwm.bench.e2e` re-executes itself under `unshare -n` when it can).
It also serves the soak test: per-minute latency percentiles and RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

from tiwm.io.can.load import plan_bus_time_ms
from tiwm.io.can.receiver import PlanReceiver
from tiwm.io.host import netns
from tiwm.io.host.netns import wait_listening
from tiwm.io.scene.schema import encode
from tiwm.io.zenoh.transport import Keys, MapServer, make_config, open_session
from tiwm.world.synthetic import iter_scenes

BIN = Path(sys.executable).parent
GROUP = "239.74.163.2"
MULTICAST_ROUTE = "224.0.0.0/4"  # netns.SETUP routes it to loopback
NS_MARK = "TIWM_BENCH_IN_NAMESPACE"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proc_status(pid: int) -> dict[str, int]:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS", "VmHWM")):
                out[line.split(":")[0]] = int(line.split()[1]) * 1024
    except OSError:
        pass
    return out


def _thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU seconds by thread name (threads of one name summed): where a process spends its CPU."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return float("nan")


def percentiles(values) -> dict:
    v = np.asarray(list(values), float)
    if len(v) == 0:
        return {"n": 0}
    return {
        "n": int(len(v)),
        "p50": float(np.percentile(v, 50)),
        "p90": float(np.percentile(v, 90)),
        "p99": float(np.percentile(v, 99)),
        "p99.9": float(np.percentile(v, 99.9)),
        "max": float(v.max()),
    }


def run(
    bundle: Path,
    rate_hz: float,
    seconds: float,
    agents: int = 64,
    map_polygons: int = 300,
    seed: int = 11,
    budget_ms: float | None = None,
    runtime_args: tuple[str, ...] = (),
    can_outage_s: tuple[float, float] | None = None,
    viewer: bool = False,
    progress=None,
) -> dict:
    """Stream `seconds` of scenes at `rate_hz` through a runtime process; returns every figure.

    can_outage_s=(start, end): between those stream times the namespace's multicast route is
    removed, so the runtime's real udp_multicast bus refuses every frame (CanOperationError) and
    cannot be reopened until the route is back; the loop's timing is reported per phase.
    viewer=True attaches tiwm-view (a Foxglove server with one WebSocket client subscribed to
    every channel), as a developer watching the vehicle would; its own CPU is reported apart.
    """
    if can_outage_s and not os.environ.get(NS_MARK):
        raise RuntimeError("a CAN outage changes routes: only inside the harness's own namespace")
    outage_steps = [(can_outage_s[0], "del"), (can_outage_s[1], "add")] if can_outage_s else []
    ep = f"tcp/127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"tiwm-e2e-{os.getpid()}-{time.monotonic_ns()}"
    tmp.mkdir(parents=True)
    stats_path = tmp / "runtime.json"
    router = subprocess.Popen([str(BIN / "tiwm-router"), "--listen", ep], stdout=subprocess.DEVNULL, env=env)
    runtime = view = None
    bus = None
    try:
        wait_listening(ep)
        if viewer:
            view, watcher = _start_viewer(ep, bundle, env)
        # the scenes first: made while the runtime times its warm tick, they would set its budget
        vehicles = agents - agents // 4
        world, gen = iter_scenes(
            seed,
            rate_hz,
            "ego",
            vehicles=vehicles,
            pedestrians=agents - vehicles,
            map_polygons=map_polygons,
            base_time_ns=time.time_ns(),
        )
        count = int(seconds * rate_hz)
        scenes = [next(gen) for _ in range(count)]
        agents_seen = [len(sc.agents) for sc in scenes]
        budget = ["--budget-ms", str(budget_ms)] if budget_ms is not None else []
        runtime = subprocess.Popen(
            [
                str(BIN / "tiwm-runtime"),
                "--zenoh",
                ep,
                "--model",
                str(bundle),
                "-i",
                "udp_multicast",
                "-c",
                GROUP,
                *budget,
                "--stats-json",
                str(stats_path),
                "--quiet",
                *runtime_args,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        bus = can.Bus(interface="udp_multicast", channel=GROUP)
        rx = PlanReceiver(fd="--fd" in runtime_args)
        arrivals: dict[int, int] = {}  # scene seq -> wall ns of the commit frame's arrival (kernel timestamp)
        stop_rx = threading.Event()

        def receive():
            while not stop_rx.is_set():
                msg = bus.recv(timeout=0.1)
                if msg is None:
                    continue
                for kind, value in rx.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp):
                    if kind == "plan":
                        arrivals[value.scene_seq] = round(value.timestamp * 1e9)

        rx_thread = threading.Thread(target=receive, daemon=True)
        rx_thread.start()
        puts: dict[int, int] = {}
        rss: list[tuple[float, int]] = []
        with open_session(make_config([ep], "client")) as session:
            keys = Keys("ego")
            server = MapServer(session, keys.map, encode(world.to_message()))
            pub = session.declare_publisher(keys.scene)
            _wait_warm(runtime, session, keys, pub)
            base_ns = time.time_ns() + int(0.5e9)  # captured as they are put, as a live perception stack does
            for i, sc in enumerate(scenes):
                sc.header.capture_time_ns = base_ns + round(i * 1e9 / rate_hz)
            payloads = [encode(sc) for sc in scenes]
            cpu0, t0 = _cpu_seconds(runtime.pid), time.monotonic() + (base_ns - time.time_ns()) / 1e9
            harness0 = time.process_time()
            view_cpu0 = _cpu_seconds(view.pid) if view else 0.0
            threads0 = _thread_cpu_seconds(runtime.pid)
            for i, payload in enumerate(payloads):
                delay = t0 + i / rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                puts[i] = time.time_ns()
                pub.put(payload)
                if outage_steps and i / rate_hz >= outage_steps[0][0]:
                    subprocess.run(["ip", "route", outage_steps.pop(0)[1], MULTICAST_ROUTE, "dev", "lo"], check=True)
                if i % max(1, int(rate_hz * 10)) == 0:
                    rss.append((time.monotonic() - t0, _proc_status(runtime.pid).get("VmRSS", 0)))
                if progress:
                    progress(1)
            time.sleep(1.0)
            harness1 = time.process_time()
            cpu1 = _cpu_seconds(runtime.pid)
            view_cpu1 = _cpu_seconds(view.pid) if view else 0.0
            threads1 = _thread_cpu_seconds(runtime.pid)
            status = _proc_status(runtime.pid)
            rss.append((time.monotonic() - t0, status.get("VmRSS", 0)))
            pub.undeclare()
            server.close()
        stop_rx.set()
        rx_thread.join(timeout=2)
        runtime.send_signal(signal.SIGINT)
        out, err = runtime.communicate(timeout=30)
        stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    finally:
        if bus is not None:
            bus.shutdown()
        if viewer:
            watcher.set()
        for p in (runtime, view, router):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    e2e = {seq: (arrivals[seq] - puts[seq]) / 1e6 for seq in arrivals if seq in puts}
    records = stats.get("records", [])
    # the compute path: the scene's put to its plan's last frame handed to the bus driver, and to the
    # first control target made from it (the runtime stamps both, on this machine's wall clock)
    scene_of = {r["plan_seq"]: r["scene_seq"] for r in records}
    handed, control = {}, {}
    for s in stats.get("sends", []):
        seq = scene_of.get(s["plan_seq"])
        if seq in puts:
            handed[seq] = (s["handed_ns"] - puts[seq]) / 1e6
            if s["control_ns"]:
                control[seq] = (s["control_ns"] - puts[seq]) / 1e6
    fd = "--fd" in runtime_args
    planned = stats.get("counters", {}).get("planned", 0)
    minutes: dict[int, list[float]] = {}
    for seq, ms in e2e.items():
        minutes.setdefault(int((puts[seq] - puts[0]) / 60e9), []).append(ms)
    phases = {}
    if can_outage_s:
        a, b = (round(x * rate_hz) for x in can_outage_s)
        for name, lo, hi in (("before", 0, a), ("during", a, b), ("after", b, count)):
            recs = [r for r in records if lo <= r["scene_seq"] < hi]
            phases[name] = {
                "scenes": hi - lo,
                "plans": len(recs),
                "plans_received": sum(1 for q in e2e if lo <= q < hi),
                "runtime_latency_ms": percentiles(r["latency_ms"] for r in recs),
                "late": sum(1 for r in recs if r["late"]),
            }
    return {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "agents": agents,
        "map_polygons": map_polygons,
        "scenes": count,
        "can_outage_s": can_outage_s,
        "can_outage_phases": phases,
        "agents_in_scenes": {"min": min(agents_seen), "max": max(agents_seen)},
        "map_polygons_in_map": len(world.features),
        "plans_received": len(e2e),
        "fd": fd,
        "compute_path_ms": percentiles(handed.values()),
        "control_path_ms": percentiles(control.values()),
        "bus_time_ms": plan_bus_time_ms(fd),
        "end_to_end_ms": percentiles(e2e.values()),
        "runtime_latency_ms": percentiles(r["latency_ms"] for r in records),
        "stages_ms": {
            **{
                s: percentiles(r[s] for r in records if s in r)
                for s in ("decode", "raster", "encode", "plan", "post", "check", "pack", "send")
            },
            "control": percentiles(stats.get("sender", {}).get("control_ms", [])),
        },
        "deadline_misses": sum(1 for r in records if r["late"]),
        "budget_ms": stats.get("budget_ms", budget_ms),
        "engine": stats.get("engine"),
        "peak_rss_mb": status.get("VmHWM", 0) / 2**20,
        "cpu_ms_per_tick": (cpu1 - cpu0) * 1e3 / max(1, count),
        "viewer_cpu_ms_per_tick": (view_cpu1 - view_cpu0) * 1e3 / max(1, count) if viewer else None,
        "harness_cpu_ms_per_tick": (harness1 - harness0) * 1e3 / max(1, count),
        "cpu_ms_per_tick_by_thread": dict(
            sorted(
                ((k, round((v - threads0.get(k, 0.0)) * 1e3 / max(1, count), 2)) for k, v in threads1.items()),
                key=lambda kv: -kv[1],
            )
        ),
        "counters": stats.get("counters", {}),
        "can_errors": rx.errors,
        "can_lost_frames": rx.lost_frames,
        "rss_mb_over_time": [(round(t, 1), v / 2**20) for t, v in rss],
        "per_minute": {m: percentiles(v) for m, v in sorted(minutes.items())},
        "planned": planned,
        "runtime_stderr": err[-2000:],
        "e2e_samples_ms": [round(v, 3) for v in e2e.values()],
        "compute_path_samples_ms": [round(v, 3) for v in handed.values()],
    }


def _start_viewer(ep: str, bundle: Path, env: dict) -> tuple[subprocess.Popen, threading.Event]:
    """tiwm-view on a free port, and a Foxglove-protocol client subscribed to all its channels."""
    port = _free_port()
    view = subprocess.Popen(
        [str(BIN / "tiwm-view"), "--zenoh", ep, "--model", str(bundle), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        env=env,
    )
    wait_listening(f"tcp/127.0.0.1:{port}")
    done = threading.Event()

    def watch():
        from websockets.sync.client import connect

        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            subscribed: set[int] = set()
            while not done.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str) and '"advertise"' in frame:
                    new = [c["id"] for c in json.loads(frame)["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in new]}))

    threading.Thread(target=watch, daemon=True).start()
    return view, done


def _wait_warm(runtime: subprocess.Popen, session, keys: Keys, pub, timeout: float = 120.0) -> None:
    """The runtime is subscribed (matching) and warm: its first status comes after its warm-up and
    the timing of its budget, both of which run after the subscription is declared."""
    statuses = threading.Event()
    sub = session.declare_subscriber(keys.status, lambda _sample: statuses.set())
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if runtime.poll() is not None:
                raise RuntimeError(f"tiwm-runtime exited: {runtime.communicate()[1][-2000:]}")
            if pub.matching_status.matching and statuses.is_set():
                return
            time.sleep(0.05)
        raise RuntimeError("tiwm-runtime did not subscribe and warm up")
    finally:
        sub.undeclare()


def namespace_unavailable() -> str | None:
    """None inside the harness's own namespace, or where one can be made."""
    return None if os.environ.get(NS_MARK) else netns.namespace_unavailable()


def run_isolated(out: Path, timeout: float, **kwargs) -> dict:
    """run() inside a fresh private network namespace; the result comes back through `out`."""
    if os.environ.get(NS_MARK):
        result = run(**kwargs)
        out.write_text(json.dumps(result))
        return result
    args = [
        sys.executable,
        "-m",
        "tiwm.bench.e2e",
        "--out",
        str(out),
        "--json-args",
        json.dumps({k: (str(v) if isinstance(v, Path) else v) for k, v in kwargs.items()}),
    ]
    res = netns.run_in_namespace(netns.command(args), timeout=timeout, env=dict(os.environ, **{NS_MARK: "1"}))
    if res.returncode != 0:
        raise RuntimeError(f"end-to-end run failed: {res.stderr[-3000:]}")
    return json.loads(out.read_text())


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--json-args", required=True)
    a = p.parse_args()
    kwargs = json.loads(a.json_args)
    kwargs["bundle"] = Path(kwargs["bundle"])
    kwargs["runtime_args"] = tuple(kwargs.get("runtime_args", ()))
    a.out.write_text(json.dumps(run(**kwargs)))


if __name__ == "__main__":
    main()
