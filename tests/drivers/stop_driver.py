"""SIGTERM in each state of the runtime, run inside a private network namespace by test_lifecycle.py.
`python stop_driver.py CASE BUNDLE OUT.json`.

  serving          planning a 10 Hz stream
  bus_failing      planning while the multicast route is gone, so every CAN send fails
  router_gone      the Zenoh router killed (SIGKILL) under it
  stuck_inference  BUNDLE's encoder runs for minutes: the runtime is inside that ONNX Runtime call
Writes the exit code, the seconds from SIGTERM to exit, and the runtime's last output.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import BIN, spawn, spawn_router, wait_for  # noqa: E402

EP = "tcp/127.0.0.1:7447"
CAN = ["-i", "udp_multicast", "-c", "239.74.163.2"]
ROUTE = ["ip", "route", "{}", "224.0.0.0/4", "dev", "lo"]


def main() -> None:
    case, bundle, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    router = spawn_router(EP)
    log = out.with_suffix(".log")
    sink = open(log, "w")
    runtime = subprocess.Popen(
        [str(BIN / "tiwm-runtime"), "--zenoh", EP, "--model", bundle, *CAN],
        stdout=sink,
        stderr=subprocess.STDOUT,
        text=True,
    )
    scenes = None
    reached = False
    if case == "stuck_inference":
        # inside the encoder: timing the engines for auto, or the warm-up after the start line
        reached = wait_for(lambda: any(m in log.read_text() for m in ("vehicle limits", "engine auto: timing")), 60)
        time.sleep(1.0)
    else:
        reached = wait_for(lambda: "-> WARMING" in log.read_text(), 60)
        scenes = spawn("tiwm-scenes", "--zenoh", EP, "--rate", "10", "--quiet")
        planning = ("-> ACTIVE", "-> DEGRADED")  # random weights plan INVALID: DEGRADED
        reached = reached and wait_for(lambda: any(m in log.read_text() for m in planning), 30)
        if case == "bus_failing":
            subprocess.run([a.format("del") for a in ROUTE], check=True)
            time.sleep(1.5)  # the sender fails, closes the bus, and backs off reopening it
        elif case == "router_gone":
            router.kill()
            router.wait()
            time.sleep(1.5)
    t0 = time.monotonic()
    runtime.send_signal(signal.SIGTERM)
    try:
        rc = runtime.wait(timeout=30)
    except subprocess.TimeoutExpired:
        runtime.kill()
        rc = runtime.wait()
    took = time.monotonic() - t0
    for p in (scenes, router):
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()
    sink.close()
    if case == "bus_failing":
        subprocess.run([a.format("add") for a in ROUTE], check=False)
    out.write_text(
        json.dumps({"case": case, "reached": reached, "rc": rc, "seconds": took, "log": log.read_text()[-3000:]})
    )


if __name__ == "__main__":
    main()
