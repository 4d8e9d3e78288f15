"""One stream, one source: a live runtime beside a second publisher, run inside a private network
namespace by test_reliability.py. `python source_driver.py CASE BUNDLE OUT_DIR`.

Separate processes: tiwm-router, tiwm-runtime (CAN on udp_multicast, --stats-json), tiwm-canmon
(the separate receiver that counts plans on CAN), and per CASE:
  replay_flood  tiwm-scenes at 10 Hz, and replay_publisher.py re-publishing older valid scenes and
                bit flips of live ones at 300 Hz for 6 s
  second_live   tiwm-scenes at 10 Hz, and 2 s later a second tiwm-scenes with its own seed and seq
  restart       tiwm-scenes at 10 Hz, stopped after 40 scenes and started again (seq back, time on)
  clock_step    stepped_publisher.py: 40 scenes 3 s ahead of the wall clock, then 60 at true time
This process watches the status topic (states, source conflicts). Writes OUT_DIR/CASE.json.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))
from helpers import BIN, finish, spawn, spawn_router, stop, wait_for, zenoh_session  # noqa: E402

from tiwm.io.zenoh import messages as plan_msg  # noqa: E402
from tiwm.io.zenoh.transport import Keys  # noqa: E402

EP = "tcp/127.0.0.1:7447"
CAN = ["-i", "udp_multicast", "-c", "239.74.163.2"]


def _to_file(cmd: list[str], path: Path) -> tuple[subprocess.Popen, object]:
    sink = open(path, "w")  # a file, not a pipe: a full pipe would stall the process
    return subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, text=True), sink


def _scenes(count: int, seed: int) -> subprocess.Popen:
    return spawn(
        "tiwm-scenes",
        "--zenoh",
        EP,
        "--count",
        str(count),
        "--rate",
        "10",
        "--seed",
        str(seed),
        "--quiet",
        "--wait",
        "10",
    )


def run_case(case: str) -> dict:
    """Start the second publisher(s) for `case`; returns what they reported, once all have ended."""
    out: dict = {}
    if case == "replay_flood":
        live = _scenes(100, 4)
        time.sleep(3.0)  # the runtime is planning when the replays start
        bad = spawn(sys.executable, str(HERE / "replay_publisher.py"), EP, "6")
        rc, text, err = finish(bad, 60)
        out["second"] = {"rc": rc, "stderr": err[-1000:], **(json.loads(text) if rc == 0 else {})}
        out["live_rc"] = finish(live, 30)[0]
        out["live_scenes"] = [100]
    elif case == "second_live":
        live = _scenes(100, 4)
        time.sleep(2.0)
        other = _scenes(60, 5)
        out["second"] = {"rc": finish(other, 30)[0]}
        out["live_rc"] = finish(live, 30)[0]
        out["live_scenes"] = [100]
    elif case == "restart":
        first = _scenes(40, 4)
        out["live_rc"] = finish(first, 30)[0]
        again = _scenes(60, 4)  # the same stream restarted: seq from 0, time moving on
        out["second"] = {"rc": finish(again, 30)[0]}
        out["live_scenes"] = [40, 60]
    elif case == "clock_step":
        stepped = spawn(sys.executable, str(HERE / "stepped_publisher.py"), EP, "40", "60", "3.0")
        out["live_rc"] = finish(stepped, 60)[0]
        out["second"] = {"rc": 0}
        out["live_scenes"] = [40, 60]
    else:
        raise SystemExit(f"unknown case {case!r}")
    return out


def main() -> None:
    case, bundle, out_dir = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    keys = Keys("ego")
    router = spawn_router(EP)
    mon, mon_sink = _to_file(
        [str(BIN / "tiwm-canmon"), *CAN, "--json", "--max-delta-counter", "1"], out_dir / f"{case}.canmon.jsonl"
    )
    stats = out_dir / f"{case}.runtime.json"
    runtime, rt_sink = _to_file(
        [str(BIN / "tiwm-runtime"), "--zenoh", EP, "--model", bundle, *CAN, "--stats-json", str(stats)],
        out_dir / f"{case}.runtime.log",
    )
    states: list[str] = []
    conflicts: set[str] = set()
    lock = threading.Lock()

    def on_status(sample):
        s = plan_msg.decode_status(sample.payload.to_bytes())
        with lock:
            if not states or states[-1] != s.state:
                states.append(s.state)
            conflicts.update(s.source_conflicts)

    with zenoh_session(EP) as session:
        sub = session.declare_subscriber(keys.status, on_status)
        warmed = wait_for(lambda: "WARMING" in states, 60)
        result = {"case": case, "warmed_up": warmed, **run_case(case)}
        wait_for(lambda: states and states[-1] == "STALE", 10)
        time.sleep(0.5)
        sub.undeclare()
    rc, _, _ = stop(runtime, 20)
    time.sleep(0.5)
    mon_rc, _, _ = stop(mon, 10)
    stop(router)
    for sink in (mon_sink, rt_sink):
        sink.close()
    events = [json.loads(x) for x in (out_dir / f"{case}.canmon.jsonl").read_text().splitlines() if x.startswith("{")]
    result.update(
        runtime_rc=rc,
        canmon_rc=mon_rc,
        states=states,
        source_conflicts=sorted(conflicts),
        runtime_log=(out_dir / f"{case}.runtime.log").read_text()[-3000:],
        can_plans=[e["scene_seq"] for e in events if e["event"] == "plan"],
        can_summary=events[-1],
        runtime_stats=json.loads(stats.read_text()) if stats.is_file() else {},
    )
    (out_dir / f"{case}.json").write_text(json.dumps(result))


if __name__ == "__main__":
    main()
