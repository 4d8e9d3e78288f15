"""SIGINT/SIGTERM set an event, so every CLI shuts down the same clean way."""
from __future__ import annotations

import signal
import threading


def stop_event() -> threading.Event:
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop
