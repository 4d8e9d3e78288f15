"""Bus load of the protocol: worst-case on-wire time per frame, and the share of a bus it takes."""

from __future__ import annotations

import math

from tiwm.io.can.protocol import Protocol


def frame_time_s(dlc: int, fd: bool, bitrate: int, data_bitrate: int) -> float:
    """Worst-case on-wire time of one standard-ID frame, stuff bits included.

    Classic: 8n + 47 bits plus worst-case stuffing floor((34 + 8n - 1) / 4) (Davis et al. 2007).
    FD (ISO): ~29 bits at the nominal rate (arbitration, ACK, EOF, IFS; stuffing counted);
    ESI, DLC, data, stuff count and CRC (17 or 21 bits plus fixed stuff bits) at the data rate,
    with worst-case dynamic stuffing of a quarter over DLC and data.
    """
    if not fd:
        bits = 8 * dlc + 47 + (34 + 8 * dlc - 1) // 4
        return bits / bitrate
    crc_bits = 17 if dlc <= 16 else 21
    data_bits = 1 + 4 + 8 * dlc
    data_phase = data_bits + data_bits // 4 + 4 + crc_bits + math.ceil(crc_bits / 4) + 1
    return 29 / bitrate + data_phase / data_bitrate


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
    plan_frames = [r["header"]] + ([r["source"]] if r["source"] else [])
    plan_frames += [r["points"]] * math.ceil(points / proto.points_per_frame) + [r["commit"]]
    plan_s = sum(frame_time_s(proto.msgs[n].length, fd, bitrate, data_bitrate) for n in plan_frames)
    busy += replan_hz * plan_s
    return {
        "fd": fd,
        "replan_hz": replan_hz,
        "bitrate": bitrate,
        "data_bitrate": data_bitrate if fd else None,
        "frames_per_plan": len(plan_frames),
        "plan_ms": plan_s * 1e3,
        "load": busy,
    }
