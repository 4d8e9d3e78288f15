"""The service manager's protocol (systemd's sd_notify, over NOTIFY_SOCKET, sent with `sdnotify`):
READY=1 once the bundle is loaded and warm, WATCHDOG=1 at half of WatchdogSec, STOPPING=1 at the end,
STATUS= a line for `systemctl status`. Without NOTIFY_SOCKET (not under systemd) it does nothing.

The watchdog is fed by whoever calls beat(): the runtime's loop, between ticks, never a thread of its
own. A loop that hangs (an inference that never returns, a deadlock) stops the beats, and systemd
restarts the service (Restart= in deploy/systemd/tiwm-runtime.service).
"""

from __future__ import annotations

import os


class Supervisor:
    """systemd's environment (NOTIFY_SOCKET, WATCHDOG_USEC, WATCHDOG_PID), read as sdnotify reads it;
    supervised=False (the tests' in-process loops) turns it off whatever the environment says."""

    def __init__(self, supervised: bool = True):
        env = os.environ
        self.enabled = supervised and bool(env.get("NOTIFY_SOCKET"))
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        watched = usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid()))
        self.interval_s: float | None = (
            int(usec) / 2e6 if self.enabled and watched else None
        )  # half, as sd_notify advises
        self._next = 0.0
        self._notifier = None
        if self.enabled:
            import sdnotify

            self._notifier = sdnotify.SystemdNotifier()

    def _send(self, message: str) -> None:
        if self._notifier is not None:
            self._notifier.notify(message)

    def ready(self, status: str = "") -> None:
        self._send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def beat(self, now: float) -> None:
        """Feed the watchdog if it is due (call it from the loop, often)."""
        if self.interval_s is not None and now >= self._next:
            self._send("WATCHDOG=1")
            self._next = now + self.interval_s

    def next_beat(self) -> float:
        """When the loop must call beat() next (infinity when there is no watchdog)."""
        return self._next if self.interval_s is not None else float("inf")

    def stopping(self) -> None:
        self._send("STOPPING=1")
