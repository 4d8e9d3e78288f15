"""Router kill/restart, run inside a private network namespace by test_reliability.py.

tiwm-router, tiwm-runtime and tiwm-scenes (both clients of the router, as with zenohd in
production) in their own processes; this process reads the runtime's CAN heartbeats and plans
on udp_multicast. The router is SIGKILLed mid-stream and restarted 2 s later.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
import can  # noqa: E402
from helpers import spawn, spawn_router, stop  # noqa: E402

from tiwm.io.can.receiver import PlanReceiver  # noqa: E402


def main() -> None:
    bundle, out = sys.argv[1], Path(sys.argv[2])
    ep = "tcp/127.0.0.1:7447"
    can_args = ["-i", "udp_multicast", "-c", "239.74.163.2"]
    events: list[tuple[float, str, object]] = []
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2")
    rx, done = PlanReceiver(False), threading.Event()

    def receive():
        while not done.is_set():
            m = bus.recv(0.1)
            if m is None:
                continue
            for kind, v in rx.feed(m.arbitration_id, bytes(m.data)):
                if kind == "plan":
                    events.append((time.monotonic(), "plan", v.scene_seq))
                elif kind == "heartbeat" and "STATE" in v:
                    events.append((time.monotonic(), "state", str(rx.proto.names["STATE"][int(v["STATE"])])))

    threading.Thread(target=receive, daemon=True).start()
    router = spawn_router(ep)
    stats = Path(out).with_suffix(".runtime.json")
    runtime = spawn(
        "tiwm-runtime",
        "--zenoh",
        ep,
        "--zenoh-mode",
        "client",
        "--model",
        bundle,
        *can_args,
        "--stats-json",
        str(stats),
    )
    pub = spawn(
        "tiwm-scenes",
        "--zenoh",
        ep,
        "--zenoh-mode",
        "client",
        "--rate",
        "10",
        "--count",
        "200",
        "--quiet",
        "--wait",
        "60",
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and sum(1 for e in events if e[1] == "plan") < 20:
        time.sleep(0.1)
    router.send_signal(signal.SIGKILL)
    router.wait()
    killed = time.monotonic()
    time.sleep(2.0)
    router = spawn_router(ep)
    restarted = time.monotonic()
    while time.monotonic() < restarted + 10 and not any(t > restarted and k == "plan" for t, k, _ in events):
        time.sleep(0.05)
    time.sleep(1.0)
    final = [v for t, k, v in events if k == "state"][-1:]  # while the stream still plays: it goes STALE after
    pub.send_signal(signal.SIGTERM)
    pub.wait(timeout=20)
    rc, rt_out, rt_err = stop(runtime, 30)
    done.set()
    stop(router)
    bus.shutdown()
    after = [t for t, k, _ in events if k == "plan" and t > restarted]
    outage_states = sorted({v for t, k, v in events if k == "state" and killed < t < restarted + 0.5})
    out.write_text(
        json.dumps(
            {
                "stale_seen_during_outage": "STALE" in outage_states,
                "heartbeat_states": outage_states,
                "resumed_after_s": (after[0] - restarted) if after else None,
                "final_state": final[0] if final else None,
                "runtime_rc": rc,
                "runtime_stderr": rt_err[-2000:],
                "counters": json.loads(stats.read_text())["counters"] if stats.is_file() else {},
                "plans": sum(1 for e in events if e[1] == "plan"),
            }
        )
    )


if __name__ == "__main__":
    main()
