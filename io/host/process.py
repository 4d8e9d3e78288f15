"""Process plumbing shared by every CLI: SIGINT/SIGTERM as an event, and native thread names.

(Named for the process, not for DBC signals.) Thread names show in `top -H`, `ps -L` and
/proc/<pid>/task/*/comm, so the benchmark can say which thread spends the CPU.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import signal
import sys
import threading

_PR_SET_NAME = 15
_libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True) if sys.platform.startswith("linux") else None


def stop_event() -> threading.Event:
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    # a mask is inherited across exec: a launcher that blocks them (a Ray worker blocks SIGINT) must not
    # leave this process unstoppable but by SIGKILL
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    return stop


def name_thread(name: str) -> None:
    """Give the calling thread a native name (15 characters at most) where the OS has them."""
    if _libc is not None:
        _libc.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this process (SIGKILL) when its parent dies, where the OS can; exit at once
    if the parent `parent_pid` is gone already. For helper processes that must not outlive the runtime."""
    import os

    if _libc is not None:
        _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the request took hold
        os._exit(1)


def named(target, name: str):
    """`target` wrapped to name its thread first: threading.Thread(target=named(fn, "tiwm-x"))."""

    def run(*args, **kwargs):
        name_thread(name)
        return target(*args, **kwargs)

    return run


def realtime(priority: int | None, cpus: list[int] | None = None) -> str:
    """As openpilot's config_realtime_process: pin the calling thread to `cpus` and give it SCHED_FIFO
    at `priority` (1..99). Threads it starts afterwards inherit both. Returns what was done, or why not."""
    import os

    done = []
    try:
        if cpus:
            os.sched_setaffinity(0, cpus)
            done.append(f"pinned to CPUs {cpus}")
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            done.append(f"SCHED_FIFO priority {priority}")
    except (PermissionError, OSError) as exc:  # needs CAP_SYS_NICE (root, or a systemd unit's AmbientCapabilities)
        return f"real-time scheduling not applied ({exc.strerror or exc}); running with the default scheduler"
    return ", ".join(done) or "default scheduler"


def normal_scheduling() -> None:
    """Back to SCHED_OTHER for the calling thread (before starting threads that must not be real-time)."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError):
        pass
