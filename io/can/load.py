"""Bus time of the protocol: on-wire time per frame and per plan (stuffing bounds), and the share of a bus it takes."""

from __future__ import annotations

import math

from tiwm.io.can.protocol import Protocol


def frame_time_s(dlc: int, fd: bool, bitrate: int, data_bitrate: int, stuffed: bool = True) -> float:
    """On-wire time of one standard-ID data frame, interframe space included: with worst-case stuffing
    (stuffed=True, the default: what a bus must be sized for) or with none (the lower bound).

    Classic: 8n + 47 bits, plus at most floor((34 + 8n - 1) / 4) stuff bits (Davis et al. 2007).
    FD (ISO 11898-1): 30 bits at the nominal rate (SOF to BRS, then CRC delimiter, ACK, EOF, IFS),
    with at most 4 stuff bits in the arbitration field; ESI, DLC and data at the data rate, with at
    most a quarter of them again in dynamic stuff bits; the stuff count (4 bits) and the CRC (17 or 21
    bits) with their fixed stuff bits, which every frame carries.
    """
    if not fd:
        bits = 8 * dlc + 47 + ((34 + 8 * dlc - 1) // 4 if stuffed else 0)
        return bits / bitrate
    crc_bits = 17 if dlc <= 16 else 21
    data_bits = 1 + 4 + 8 * dlc
    fixed = 4 + crc_bits + math.ceil((4 + crc_bits) / 4)  # stuff count, CRC, and a fixed stuff bit every 4
    nominal = 30 + (4 if stuffed else 0)
    data_phase = data_bits + (data_bits // 4 if stuffed else 0) + fixed
    return nominal / bitrate + data_phase / data_bitrate


def plan_frames(proto: Protocol, points: int = 80) -> list[str]:
    """The messages one plan goes out as, in order."""
    r = proto.roles
    names = [r["header"]] + ([r["source"]] if r["source"] else [])
    return names + [r["points"]] * math.ceil(points / proto.points_per_frame) + [r["commit"]]


def plan_bus_time_ms(
    fd: bool, bitrate: int = 500_000, data_bitrate: int = 2_000_000, points: int = 80, db=None
) -> dict[str, float]:
    """The time one plan occupies the bus, back to back: the bounds without and with worst-case stuffing."""
    proto = Protocol(fd, db)
    names = plan_frames(proto, points)

    def total(stuffed: bool) -> float:
        return 1e3 * sum(frame_time_s(proto.msgs[n].length, fd, bitrate, data_bitrate, stuffed) for n in names)

    return {"frames": len(names), "min_ms": total(False), "max_ms": total(True)}


def bus_load(
    fd: bool, replan_hz: float, bitrate: int = 500_000, data_bitrate: int = 2_000_000, points: int = 80, db=None
) -> dict:
    """Bus utilisation of the protocol at a replanning rate (heartbeat and control at their DBC cycles)."""
    proto = Protocol(fd, db)
    r = proto.roles
    busy = 0.0
    for name in (*r["heartbeat"], r["control"]):
        cycle = proto.msgs[name].cycle_time
        busy += (1000.0 / cycle) * frame_time_s(proto.msgs[name].length, fd, bitrate, data_bitrate)
    frames = plan_frames(proto, points)
    plan_s = sum(frame_time_s(proto.msgs[n].length, fd, bitrate, data_bitrate) for n in frames)
    busy += replan_hz * plan_s
    return {
        "fd": fd,
        "replan_hz": replan_hz,
        "bitrate": bitrate,
        "data_bitrate": data_bitrate if fd else None,
        "frames_per_plan": len(frames),
        "plan_ms": plan_s * 1e3,
        "load": busy,
    }
