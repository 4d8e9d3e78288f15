"""Test helpers: free ports, CLI processes, small scenes."""

from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgspec

from tiwm.io.host.netns import listening
from tiwm.io.scene.schema import SceneError, decode_scene, encode

BIN = Path(sys.executable).parent
INT8_CALIBRATION = "synthetic:3"  # small sets keep CI fast; the defaults are larger
INT8_EVAL_SCENES = 4


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def spawn(tool: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / tool), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        **kw,
    )


def finish(proc: subprocess.Popen, timeout: float = 15.0) -> tuple[int, str, str]:
    """Wait for a process that ends by itself (--count); SIGTERM would race its own shutdown."""
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        pass
    return stop(proc)


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def zenoh_session(ep: str, mode: str = "client"):
    from tiwm.io.zenoh.transport import make_config, open_session

    return open_session(make_config([ep], mode))


def spawn_router(ep: str, timeout: float = 20.0) -> subprocess.Popen:
    """tiwm-router on `ep`, returned once it accepts connections."""
    proc = spawn("tiwm-router", "--listen", ep)
    if not wait_for(lambda: listening(ep) or proc.poll() is not None, timeout):
        raise RuntimeError("tiwm-router did not start listening")
    if proc.poll() is not None:
        raise RuntimeError(f"tiwm-router exited: {proc.communicate()[1]}")
    return proc


def bad_payloads(scene) -> dict[str, bytes]:
    """One payload per kind of bad traffic, made from a valid scene."""
    raw = msgspec.to_builtins(scene, builtin_types=(bytes,))
    out = {"garbage": b"\x00\xffnot msgpack", "truncated": encode(scene)[:100], "giant": b"\x00" * (2 << 20)}

    def variant(path: tuple, value) -> bytes:
        d = copy.deepcopy(raw)
        node = d
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        return msgspec.msgpack.encode(d)

    out["nan"] = variant(("agents", 0, "vx"), float("nan"))
    out["out_of_range"] = variant(("ego", "x"), 1e12)
    out["old_version"] = variant(("header", "schema_version"), 0)
    out["wrong_map"] = variant(("header", "map_id"), "elsewhere")
    return out


def expected_rejection(payload: bytes) -> str:
    """The reason the runtime must give: the decoder's, or a map nobody serves for a well-formed one."""
    try:
        decode_scene(payload)
    except SceneError as exc:
        return exc.reason
    return "map_unavailable"
