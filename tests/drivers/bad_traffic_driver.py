"""A live runtime under bad traffic, run inside a private network namespace by test_reliability.py.

Separate processes: tiwm-router, tiwm-runtime (CAN on udp_multicast), tiwm-scenes (the valid
10 Hz stream) and bad_publisher.py (a second publisher on the same key). This process reads
the runtime's plans on CAN and the scene key itself, and writes one JSON document.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
import can  # noqa: E402
from helpers import finish, spawn, spawn_router, stop, wait_for, zenoh_session  # noqa: E402

from tiwm.io.can.receiver import PlanReceiver  # noqa: E402
from tiwm.io.scene.schema import SceneError, decode_scene  # noqa: E402
from tiwm.io.zenoh import messages as plan_msg  # noqa: E402
from tiwm.io.zenoh.transport import Keys  # noqa: E402

VALID_SCENES = 120  # 12 s at 10 Hz
BAD_SECONDS = 8.0


def main() -> None:
    bundle, out = sys.argv[1], Path(sys.argv[2])
    ep = "tcp/127.0.0.1:7447"
    group = "239.74.163.2"
    keys = Keys("ego")
    bus = can.Bus(interface="udp_multicast", channel=group)
    rx, done = PlanReceiver(False, max_delta_counter=1), threading.Event()  # any counter gap is an error
    can_plans: list[int] = []
    valid_seqs: list[int] = []
    map_id: list[str] = []
    states: list[str] = []

    def receive():
        while not done.is_set():
            m = bus.recv(0.1)
            if m is not None:
                can_plans.extend(v.scene_seq for k, v in rx.feed(m.arbitration_id, bytes(m.data)) if k == "plan")

    def on_scene(sample):
        try:
            h = decode_scene(sample.payload.to_bytes()).header
        except SceneError:
            return
        if not valid_seqs:
            map_id.append(h.map_id)  # the first scenes are the valid stream's, before any bad one
        if h.map_id == map_id[0]:
            valid_seqs.append(h.seq)

    def on_status(sample):
        s = plan_msg.decode_status(sample.payload.to_bytes())
        if not states or states[-1] != s.state:
            states.append(s.state)

    threading.Thread(target=receive, daemon=True).start()
    router = spawn_router(ep)
    stats = out.with_suffix(".runtime.json")
    runtime = spawn(
        "tiwm-runtime", "--zenoh", ep, "--model", bundle, "-i", "udp_multicast", "-c", group, "--stats-json", str(stats)
    )
    result: dict = {}
    with zenoh_session(ep) as session:
        subs = [session.declare_subscriber(keys.scene, on_scene), session.declare_subscriber(keys.status, on_status)]
        result["warmed_up"] = wait_for(lambda: "WARMING" in states, 60)
        valid = spawn(
            "tiwm-scenes",
            "--zenoh",
            ep,
            "--count",
            str(VALID_SCENES),
            "--rate",
            "10",
            "--seed",
            "4",
            "--quiet",
            "--wait",
            "10",
        )
        # the bad publisher joins once the runtime is ACTIVE on the valid stream (a slow machine warms up longer)
        result["active"] = wait_for(lambda: "ACTIVE" in states and len(valid_seqs) >= 20, 60)
        bad = spawn(sys.executable, str(Path(__file__).parent / "bad_publisher.py"), ep, str(BAD_SECONDS))
        rc, bad_out, bad_err = finish(bad, BAD_SECONDS + 60)
        result["bad_publisher"] = {"rc": rc, "stderr": bad_err[-2000:], **(json.loads(bad_out) if rc == 0 else {})}
        rc, _, err = finish(valid, VALID_SCENES / 10 + 30)
        result["valid_publisher"] = {"rc": rc, "stderr": err[-2000:]}
        wait_for(lambda: states and states[-1] == "STALE", 10)
        time.sleep(0.5)
        for s in subs:
            s.undeclare()
    rc, _, err = stop(runtime, 30)
    done.set()
    stop(router)
    bus.shutdown()
    runtime_stats = json.loads(stats.read_text()) if stats.is_file() else {}
    result.update(
        runtime_rc=rc,
        runtime_stderr=err[-2000:],
        states=states,
        valid_seqs=valid_seqs,
        can_plans=can_plans,
        can_errors=rx.errors,
        counters=runtime_stats.get("counters", {}),
        unreconciled=runtime_stats.get("unreconciled"),
        rejected=runtime_stats.get("rejected", {}),
        records=[
            {"scene_seq": r["scene_seq"], "history_seqs": r["history_seqs"]} for r in runtime_stats.get("records", [])
        ],
    )
    out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
