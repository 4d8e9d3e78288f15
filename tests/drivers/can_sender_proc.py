"""A sender process for the cross-process CAN test: N plans through CanSender, then exit."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from tiwm.io.can.bus import open_bus
from tiwm.io.can.protocol import Heartbeat, Protocol
from tiwm.io.plan import Plan, State
from tiwm.runtime.sender import CanSender
from tiwm.safety.gate import command_gate
from tiwm.safety.limits import load_limits


def main() -> None:
    iface, channel, fd, n = sys.argv[1], sys.argv[2], sys.argv[3] == "fd", int(sys.argv[4])
    proto = Protocol(fd)
    kw = {"interface": iface, "channel": channel, "fd": fd}
    status = Heartbeat(state=State.ACTIVE, bundle_hash="00c0ffee")
    sender = CanSender(proto, lambda: open_bus(kw), status, command_gate(proto, load_limits()))
    sender.start()
    time.sleep(1.0)  # let the monitor join the group
    rng = np.random.default_rng(0)
    sent = []
    for i in range(n):
        pts = np.cumsum(rng.normal(0, 0.2, (80, 2)) + [0.8, 0.0], axis=0)
        plan = Plan(i, 100 + i, 1_767_225_600_000_000_000 + i * 10**8, "OK", pts, 0.1, 5.0 + i)
        status.received = i + 1
        sender.submit(plan, proto.pack_plan(plan), time.monotonic())
        sent.append(proto.quantize(pts).round(2).tolist())
        time.sleep(0.1)
    time.sleep(0.3)
    sender.stop()
    print(json.dumps({"plans": sent, "stats": sender.stats.to_dict()}))


if __name__ == "__main__":
    main()
