"""End-to-end driver, run inside a private network namespace by test_runtime_e2e.py.

Separate processes: tiwm-router, tiwm-runtime (CAN on udp_multicast), tiwm-canmon, and two
tiwm-scenes streams one after the other. This process watches the scene, plan and status keys.
Prints one JSON document with everything the test checks.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import BIN, spawn, spawn_router, stop, wait_for, zenoh_session  # noqa: E402

from tiwm.io.zenoh import messages as plan_msg  # noqa: E402
from tiwm.io.zenoh.transport import Keys  # noqa: E402


def main() -> None:
    bundle, out_dir = sys.argv[1], Path(sys.argv[2])
    streams = [(int(c), int(s)) for c, s in (x.split(":") for x in sys.argv[3].split(","))]
    ep = "tcp/127.0.0.1:7447"
    can = ["-i", "udp_multicast", "-c", "239.74.163.2"]
    keys = Keys("ego")
    router = spawn_router(ep)
    mon_log = out_dir / "canmon.jsonl"
    mon_sink = open(mon_log, "w")  # a file, not a pipe: a full pipe would stall canmon's reading
    mon = subprocess.Popen(
        [str(BIN / "tiwm-canmon"), *can, "--json", "--heartbeats"], stdout=mon_sink, stderr=subprocess.PIPE, text=True
    )
    runtime = spawn(
        "tiwm-runtime", "--zenoh", ep, "--model", bundle, *can, "--stats-json", str(out_dir / "runtime.json")
    )
    scenes, plans, states = [], [], []
    lock = threading.Lock()

    def on_scene(sample):
        with lock:
            scenes.append(sample.payload.to_bytes().hex())

    def on_plan(sample):
        with lock:
            p = plan_msg.decode_plan(sample.payload.to_bytes())
            plans.append({"plan_seq": p.plan_seq, "scene_seq": p.scene_seq, "status": p.status})

    def on_status(sample):
        s = plan_msg.decode_status(sample.payload.to_bytes())
        with lock:
            if not states or states[-1] != s.state:
                states.append(s.state)

    result = {}
    with zenoh_session(ep) as session:
        subs = [
            session.declare_subscriber(keys.scene, on_scene),
            session.declare_subscriber(keys.plan, on_plan),
            session.declare_subscriber(keys.status, on_status),
        ]
        ok = wait_for(lambda: "WARMING" in states, 60)
        result["warmed_up"] = ok
        stream_marks = []
        for count, seed in streams:
            stream_marks.append(len(scenes))
            pub = spawn(
                "tiwm-scenes", "--zenoh", ep, "--count", str(count), "--rate", "10", "--seed", str(seed), "--quiet"
            )
            try:
                pub.wait(timeout=count / 10 + 30)
            except subprocess.TimeoutExpired:
                pass
            rc, _, err = stop(pub)
            result.setdefault("publishers", []).append({"rc": rc, "stderr": err[-500:]})
            wait_for(lambda: states and states[-1] == "STALE", 10)
        time.sleep(0.5)
        for s in subs:
            s.undeclare()
    rc, out, err = stop(runtime, 20)
    result["runtime"] = {"rc": rc, "stdout": out[-4000:], "stderr": err[-2000:]}
    time.sleep(0.3)
    rc, _, err = stop(mon, 10)
    mon_sink.close()
    result["canmon"] = {
        "rc": rc,
        "events": [json.loads(x) for x in mon_log.read_text().splitlines() if x.startswith("{")],
        "stderr": err[-2000:],
    }
    stop(router)
    result.update(scenes=scenes, plans=plans, states=states, stream_marks=stream_marks)
    (out_dir / "e2e.json").write_text(json.dumps(result))


if __name__ == "__main__":
    main()
