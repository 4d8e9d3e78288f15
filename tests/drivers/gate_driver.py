"""Command-gate driver, run inside a private network namespace by test_safety.py.

Separate processes: tiwm-router, tiwm-runtime on the given bundle and extra arguments (CAN on udp_multicast),
tiwm-canmon checking every control target against the default vehicle limits, and one
tiwm-scenes stream. Writes gate.json with canmon's events and the runtime's statistics.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import BIN, finish, spawn, spawn_router, stop, wait_for  # noqa: E402

CATCH_UP_S = 0.5  # the last frames in canmon's socket


def main() -> None:
    bundle, out_dir, count, runtime_args = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4:]
    ep = "tcp/127.0.0.1:7447"
    can = ["-i", "udp_multicast", "-c", "239.74.163.2"]
    limits = Path(__file__).parents[2] / "safety" / "vehicle_limits.toml"
    router = spawn_router(ep)
    events = out_dir / "canmon.jsonl"  # a file, not a pipe: a full pipe would stall canmon's reading
    with open(events, "w") as sink:
        mon = subprocess.Popen(
            [str(BIN / "tiwm-canmon"), *can, "--json", "--controls", "--heartbeats", "--vehicle-limits", str(limits)],
            stdout=sink,
            stderr=subprocess.PIPE,
            text=True,
        )
    stats = out_dir / "runtime.json"
    runtime = spawn("tiwm-runtime", "--zenoh", ep, "--model", bundle, *can, "--stats-json", str(stats), *runtime_args)
    lines: list[str] = []
    wait_for(lambda: runtime.poll() is not None or _warmed(runtime, lines), 120)
    pub = spawn("tiwm-scenes", "--zenoh", ep, "--count", str(count), "--rate", "10", "--quiet")
    finish(pub, count / 10 + 30)
    rc, out, err = stop(runtime, 20)
    result = {"runtime": {"rc": rc, "stdout": "".join(lines) + out[-4000:], "stderr": err[-2000:]}}
    time.sleep(CATCH_UP_S)
    rc, _, err = stop(mon, 10)
    result["canmon"] = {
        "rc": rc,
        "stderr": err[-2000:],
        "events": [json.loads(x) for x in events.read_text().splitlines() if x.startswith("{")],
    }
    stop(router)
    result["runtime_stats"] = json.loads(stats.read_text()) if stats.is_file() else {}
    (out_dir / "gate.json").write_text(json.dumps(result))


def _warmed(proc, lines: list[str]) -> bool:
    line = proc.stdout.readline()
    lines.append(line)
    return "-> WARMING" in line


if __name__ == "__main__":
    main()
