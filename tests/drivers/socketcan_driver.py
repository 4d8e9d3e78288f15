"""SocketCAN, run inside a software-emulated VM by test_vehicle.py (the host kernel has no CAN).

In the VM: vcan0 (MTU 72, so it carries CAN FD too); then, classic and FD in turn, tiwm-router,
tiwm-runtime -i socketcan -c vcan0 on the CPU EP, candump -L capturing the bus, tiwm-canmon -i
socketcan reading it, and a short recorded scene stream played slowly (the emulated CPU takes
seconds a tick). Writes each capture, each monitor's events and one JSON document to OUT.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import BIN, spawn, spawn_router, stop  # noqa: E402

EP = "tcp/127.0.0.1:7447"
SCENES = 12  # 2 Hz: four to fill the history, then a plan from each
SLOW = "0.2"  # replay speed: a scene every 2.5 s; an emulated tick takes seconds, the queue holds the rest
DRAIN_S = 30.0  # after the stream: the queued scenes' ticks, so that SIGINT finds the loop idle
ROUTER_START_S = 300.0  # an emulated CPU under a loaded host takes minutes to import zenoh


def sh(cmd: str) -> None:
    subprocess.run(["bash", "-c", cmd], check=True)


def make_recording(path: Path) -> None:
    from tiwm.io.recording import RecordingWriter
    from tiwm.io.scene.schema import encode
    from tiwm.world.synthetic import generate

    world, samples = generate(seed=21, count=SCENES, rate_hz=2)
    with RecordingWriter(path, "ego", 10**18) as rec:
        rec.add("map", 0, encode(world.to_message()))
        for i, s in enumerate(samples):
            rec.add("scene", int(i * 0.5e9), encode(s.scene))


def run(bundle: str, out: Path, fd: bool) -> dict:
    name = "fd" if fd else "classic"
    router = spawn_router(EP, ROUTER_START_S)
    capture = open(out / f"{name}.candump", "w")
    dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=capture)
    mon_log = open(out / f"{name}.canmon.jsonl", "w")
    mon = subprocess.Popen(
        [str(BIN / "tiwm-canmon"), "-i", "socketcan", "-c", "vcan0", "--json", *(["--fd"] if fd else [])],
        stdout=mon_log,
    )
    stats = out / f"{name}.runtime.json"
    runtime = spawn(
        "tiwm-runtime",
        "--zenoh",
        EP,
        "--model",
        bundle,
        "-i",
        "socketcan",
        "-c",
        "vcan0",
        *(["--fd"] if fd else []),
        "--engine",
        "cpu",
        "--threads",
        "2",
        "--budget-ms",
        "60000",
        "--max-scene-age-ms",
        "0",
        "--stats-json",
        str(stats),
    )
    deadline = time.monotonic() + 300
    lines: list[str] = []
    while time.monotonic() < deadline and runtime.poll() is None:
        line = runtime.stdout.readline()
        lines.append(line)
        if "-> WARMING" in line:
            break
    t0 = time.monotonic()
    scenes = spawn("tiwm-scenes", "--zenoh", EP, "--replay", str(out / "rec.mcap"), "--speed", SLOW, "--quiet")
    scenes.wait(timeout=300)
    time.sleep(DRAIN_S)
    rc, rout, err = stop(runtime, 60)
    time.sleep(0.5)
    for p in (mon, dump):
        p.terminate()
        p.wait(timeout=10)
    capture.close()
    mon_log.close()
    stop(router)
    return {
        "rc": rc,
        "stderr": err[-2000:],
        "stdout": ("".join(lines) + rout)[-3000:],
        "stream_s": time.monotonic() - t0,
        "stats": json.loads(stats.read_text()) if stats.is_file() else {},
    }


def main() -> None:
    bundle, out = sys.argv[1], Path(sys.argv[2])
    sh("ip link set lo up")
    sh("modprobe vcan && ip link add vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set vcan0 up")
    make_recording(out / "rec.mcap")
    result = {"classic": run(bundle, out, False), "fd": run(bundle, out, True)}
    result["link"] = subprocess.run(["ip", "-details", "link", "show", "vcan0"], capture_output=True, text=True).stdout
    (out / "socketcan.json").write_text(json.dumps(result))


if __name__ == "__main__":
    main()
