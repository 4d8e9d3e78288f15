"""A private network namespace where only loopback exists, for udp_multicast CAN across
processes (it must never leave the machine), and a probe for a TCP listener on loopback.
Used by the demo, the benchmark's end-to-end harness and the tests."""

from __future__ import annotations

import shlex
import shutil
import socket
import subprocess
import time

# loopback up, and multicast routed to it: udp_multicast then never reaches a real interface
SETUP = "set -e; ip link set lo up; ip route add 224.0.0.0/4 dev lo; "


def namespace_unavailable() -> str | None:
    """None when a namespace can be made here, else why not."""
    if not (shutil.which("unshare") and shutil.which("ip")):
        return "unshare/ip are not installed"
    res = run_in_namespace("true", timeout=20)
    return None if res.returncode == 0 else f"cannot create a network namespace: {res.stderr.strip()[:200]}"


def run_in_namespace(
    script: str, timeout: float | None = 120, env: dict | None = None, capture: bool = True
) -> subprocess.CompletedProcess:
    """Run a bash script in a fresh namespace set up as above."""
    return subprocess.run(
        ["unshare", "-n", "bash", "-c", SETUP + script], capture_output=capture, text=True, timeout=timeout, env=env
    )


def command(args: list[str]) -> str:
    """`exec` of an argument list, quoted for run_in_namespace."""
    return "exec " + " ".join(shlex.quote(a) for a in args)


def listening(endpoint: str) -> bool:
    """Whether something accepts TCP connections at a zenoh endpoint like tcp/127.0.0.1:7447."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, int(port))) == 0


def wait_listening(endpoint: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not listening(endpoint):
        if time.monotonic() > deadline:
            raise RuntimeError(f"nothing listens on {endpoint} after {timeout:g} s")
        time.sleep(0.05)
