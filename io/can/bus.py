"""CAN buses: their configuration, and the writer that hands sealed frames to one.

Bus selection follows python-can: -i/--interface, -c/--channel, --bitrate, --fd,
--data-bitrate; only the flags given are passed to can.Bus, so python-can's configuration
file (~/.canrc, can.ini) and environment (CAN_INTERFACE, CAN_CHANNEL, ...) fill the rest.
With neither, the bus is `virtual` channel `tiwm` (in-process only).

A FrameWriter seals each frame (its E2E counter and CRC) as it hands it to the bus, with a bounded
timeout, counts every bus error, and reopens the bus with backoff. What goes out when (plans, control
targets, heartbeats) is the sender's: tiwm.runtime.sender.CanSender for the runtime.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import can

from tiwm.io.can.protocol import Frame, Protocol

DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "tiwm"
MULTICAST_GROUP = "239.74.163.2"  # for udp_multicast, only inside a private network namespace


def add_can_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("CAN (python-can)")
    g.add_argument(
        "-i",
        "--interface",
        help="python-can interface (socketcan, udp_multicast, virtual, ...); "
        "default: python-can's config/environment, else virtual",
    )
    g.add_argument("-c", "--channel", help="channel (can0, vcan0, 239.74.163.2, ...)")
    g.add_argument("--bitrate", type=int, help="nominal bitrate in bit/s (e.g. 500000)")
    g.add_argument("--fd", action="store_true", help="CAN FD: use the 64-byte message set")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bitrate in bit/s (e.g. 2000000)")


def bus_kwargs(args) -> dict:
    kw: dict = {}
    if args.interface:
        kw["interface"] = args.interface
    if args.channel:
        kw["channel"] = args.channel
    if args.bitrate:
        kw["bitrate"] = args.bitrate
    if args.fd:
        kw["fd"] = True
    if args.data_bitrate:
        kw["data_bitrate"] = args.data_bitrate
    if "interface" not in kw:
        configured: dict
        try:
            configured = dict(can.util.load_config())
        except Exception:  # a malformed python-can configuration: as if there were none
            configured = {}
        if not configured.get("interface"):
            kw["interface"] = DEFAULT_INTERFACE
            kw.setdefault("channel", DEFAULT_CHANNEL)
    if kw.get("interface") == "udp_multicast":
        kw.setdefault("channel", MULTICAST_GROUP)
    return kw


def open_bus(kwargs: dict) -> can.BusABC:
    return can.Bus(**kwargs)


def to_message(frame: Frame, fd: bool) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False, is_fd=fd, bitrate_switch=fd
    )


@dataclass
class BusStats:
    frames_sent: int = 0
    frames_failed: int = 0  # the bus refused them (each one's counter is spent: a receiver sees the gap)
    reopens: int = 0
    errors: dict = field(default_factory=dict)
    last_error: str = ""


class FrameWriter:
    """Seals frames and hands them to a bus opened by `bus_factory`, counting into `stats`. After
    `reopen_after` refusals in a row it closes the bus and reopens it with backoff; until then, and
    while it is closed, frames fail (and are counted) at once."""

    def __init__(
        self,
        protocol: Protocol,
        bus_factory,
        stats: BusStats,
        send_timeout_s: float = 0.005,
        reopen_after: int = 3,
        backoff_s: tuple[float, float] = (0.1, 2.0),
    ):
        self.proto, self._bus_factory, self.stats = protocol, bus_factory, stats
        self.send_timeout_s, self.reopen_after, self.backoff_s = send_timeout_s, reopen_after, backoff_s
        self._bus: can.BusABC | None = None
        self._failures_in_row = 0
        self._next_reopen = 0.0
        self._backoff = backoff_s[0]

    def open(self, bus: can.BusABC | None = None) -> None:
        """Use `bus` if given (opened by the caller, who checked its configuration), else open one."""
        if bus is not None:
            self._bus = bus
            return
        try:
            self._bus = self._bus_factory()
            self._failures_in_row = 0
            self._backoff = self.backoff_s[0]
        except Exception as exc:  # python-can raises many types when an interface is missing
            self._bus = None
            self.count_error(exc)
            self._next_reopen = time.monotonic() + self._backoff
            self._backoff = min(self._backoff * 2, self.backoff_s[1])

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    def close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:
                pass
            self._bus = None

    def count_error(self, exc: Exception) -> None:
        kind = type(exc).__name__
        self.stats.errors[kind] = self.stats.errors.get(kind, 0) + 1
        self.stats.last_error = f"{kind}: {exc}"

    def send(self, frame: Frame) -> bool:
        """Seal the frame and hand it to the bus driver; a frame it refuses has spent its counter."""
        if self._bus is None:
            if time.monotonic() >= self._next_reopen:
                self.stats.reopens += 1
                self.open()
            if self._bus is None:
                self.stats.frames_failed += 1
                return False
        sealed = self.proto.seal(frame)
        try:
            self._bus.send(to_message(sealed, self.proto.fd), timeout=self.send_timeout_s)
        except Exception as exc:  # CanError, OSError, ValueError from a closed or full bus
            self.stats.frames_failed += 1
            self.count_error(exc)
            self._failures_in_row += 1
            if self._failures_in_row >= self.reopen_after:
                self.close()
                self._next_reopen = time.monotonic() + self._backoff
                self._backoff = min(self._backoff * 2, self.backoff_s[1])
            return False
        self._failures_in_row = 0
        self.stats.frames_sent += 1
        return True
