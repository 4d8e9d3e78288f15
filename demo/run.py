"""tiwm-demo: router, synthetic scene stream, runtime and CAN monitor, on the embedded default.

CAN crosses processes on udp_multicast, which must never leave this machine, so the demo
re-runs itself inside a private network namespace (root, `unshare -n`) where only loopback
exists. Without one, the runtime's CAN stays in-process (virtual) and the plans are shown
from the Zenoh plan topic instead, and the demo says so. With --view it runs on the host's
loopback the same way (a namespace would hide the viewer from the browser) and adds tiwm-view,
a Foxglove WebSocket server, for the whole duration.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from tiwm.errors import TiwmError, boundary
from tiwm.io.host.netns import command, namespace_unavailable, run_in_namespace, wait_listening

BIN = Path(sys.executable).parent
ENDPOINT = "tcp/127.0.0.1:7447"
CAN = ["-i", "udp_multicast", "-c", "239.74.163.2"]
NS_MARK = "TIWM_DEMO_IN_NAMESPACE"


def _tool(name: str) -> str:
    return str(BIN / name)


def _ensure_bundle(bundle: Path, int8: bool) -> None:
    if (bundle / "manifest.json").is_file():
        print(f"tiwm-demo: using bundle {bundle}", flush=True)
        return
    print(f"tiwm-demo: exporting the embedded default model to {bundle} (once)", flush=True)
    cmd = [_tool("tiwm-export"), "--out", str(bundle)] + (["--int8"] if int8 else [])
    rc = subprocess.run(cmd).returncode
    if rc != 0:
        raise TiwmError(f"the export of {bundle} failed (tiwm-export exit code {rc}; its reason is above)")


def _run_parts(bundle: Path, duration: float, rate: float, can_cross: bool, view_port: int | None = None) -> int:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = []

    def start(*cmd, **kw):
        p = subprocess.Popen(list(cmd), env=env, **kw)
        procs.append(p)
        return p

    try:
        start(_tool("tiwm-router"), "--listen", ENDPOINT, stdout=subprocess.DEVNULL)
        wait_listening(ENDPOINT)
        if view_port is not None:
            start(_tool("tiwm-view"), "--zenoh", ENDPOINT, "--model", str(bundle), "--port", str(view_port))
        can_args = CAN if can_cross else []
        if can_cross:
            start(_tool("tiwm-canmon"), *can_args)
        runtime = start(
            _tool("tiwm-runtime"),
            "--zenoh",
            ENDPOINT,
            "--model",
            str(bundle),
            *can_args,
            stdout=subprocess.PIPE,
            text=True,
        )
        warmed = threading.Event()

        def pump():  # echo the runtime's lines as they come; note when it has warmed up
            for line in runtime.stdout:
                print(line, end="", flush=True)
                if "-> WARMING" in line:
                    warmed.set()
            warmed.set()

        echo = threading.Thread(target=pump, daemon=True)
        echo.start()
        warmed.wait(120)
        if not can_cross:
            start(sys.executable, "-m", "tiwm.demo.plans", ENDPOINT)
        scenes = start(
            _tool("tiwm-scenes"),
            "--zenoh",
            ENDPOINT,
            "--rate",
            str(rate),
            "--count",
            str(int(duration * rate)),
            "--quiet",
        )
        scenes.wait()
        time.sleep(0.5)
        runtime.send_signal(signal.SIGTERM)
        runtime.wait(timeout=20)
        echo.join(timeout=5)
        time.sleep(0.3)
        return runtime.returncode
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


@boundary("tiwm-demo")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-demo",
        description="Run the whole chain on the embedded default: "
        "tiwm-router, tiwm-scenes, tiwm-runtime and tiwm-canmon.",
    )
    p.add_argument("--model", type=Path, default=Path("build/tiwm-int8"), help="bundle (exported if missing)")
    p.add_argument("--fp32", action="store_true", help="export/use an fp32 bundle instead of int8")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of scenes (default 20)")
    p.add_argument("--rate", type=float, default=10.0, help="scene rate in Hz (default 10)")
    p.add_argument(
        "--view",
        action="store_true",
        help="also serve the live view to Foxglove (tiwm-view, the `view` extra) on ws://127.0.0.1:PORT",
    )
    p.add_argument("--view-port", type=int, default=8765, metavar="PORT", help="the viewer's port (default 8765)")
    p.add_argument(
        "--closed-loop",
        type=int,
        nargs="?",
        const=3,
        metavar="N",
        help="drive a simulated car instead: tiwm-sim on N held-out scenarios (default 3), the runtime and "
        "the expert each through the CAN path and the vehicle model, scored as nuPlan scores planners",
    )
    args = p.parse_args(argv)
    if args.fp32 and args.model == Path("build/tiwm-int8"):
        args.model = Path("build/tiwm")
    if os.environ.get(NS_MARK):
        return _run_parts(args.model, args.duration, args.rate, can_cross=True)
    _ensure_bundle(args.model, not args.fp32)
    if args.closed_loop:
        out = Path("build/demo-closed-loop")
        print(
            f"tiwm-demo: closed loop on {args.closed_loop} held-out scenarios, {args.duration:g} s each -> {out}",
            flush=True,
        )
        cmd = [_tool("tiwm-sim"), "--model", str(args.model), "--scenarios", str(args.closed_loop), "--modes", "NR"]
        cmd += ["--planners", "runtime,expert", "--duration", str(args.duration), "--out", str(out)]
        return subprocess.run(cmd).returncode
    if args.view:
        print("tiwm-demo: with the viewer, on the host's loopback: CAN stays in-process (virtual)", flush=True)
        return _run_parts(args.model, args.duration, args.rate, can_cross=False, view_port=args.view_port)
    if namespace_unavailable() is None:
        print(
            "tiwm-demo: running inside a private network namespace (CAN on udp_multicast stays on loopback)", flush=True
        )
        script = command(
            [
                sys.executable,
                "-m",
                "tiwm.demo.run",
                "--model",
                str(args.model),
                "--duration",
                str(args.duration),
                "--rate",
                str(args.rate),
            ]
        )
        return run_in_namespace(script, timeout=None, env=dict(os.environ, **{NS_MARK: "1"}), capture=False).returncode
    print(
        "tiwm-demo: no private network namespace here (needs root and unshare): CAN stays in-process "
        "(virtual) and plans are shown from the Zenoh plan topic",
        flush=True,
    )
    return _run_parts(args.model, args.duration, args.rate, can_cross=False)


if __name__ == "__main__":
    sys.exit(main())
