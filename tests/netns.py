"""Private network namespaces for tests that must not touch the host's interfaces."""
from __future__ import annotations

import shutil
import subprocess

SETUP = "set -e; ip link set lo up; ip route add 224.0.0.0/4 dev lo; "


def run_in_namespace(script: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(["unshare", "-n", "bash", "-c", SETUP + script], capture_output=True, text=True,
                          timeout=timeout)


def namespace_unavailable() -> str | None:
    """None when a namespace can be made, else why not (the caller skips with it)."""
    if not (shutil.which("unshare") and shutil.which("ip")):
        return "unshare/ip are not installed"
    res = run_in_namespace("true", 20)
    return None if res.returncode == 0 else f"cannot create a network namespace: {res.stderr.strip()[:200]}"
