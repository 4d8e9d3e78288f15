"""Print plans from the Zenoh plan topic (the demo's view when CAN cannot cross processes)."""

from __future__ import annotations

import sys

import numpy as np

from tiwm.io.host.process import stop_event
from tiwm.io.zenoh import messages as plan_msg
from tiwm.io.zenoh.transport import Keys, make_config, open_session


def main() -> None:
    stop = stop_event()

    def show(sample):
        p = plan_msg.decode_plan(sample.payload.to_bytes())
        pts = np.frombuffer(p.points, "<f4").reshape(-1, 2)
        print(
            f"plan {p.plan_seq:5d} scene {p.scene_seq} {p.status:<8} latency {p.latency_ms:6.1f} ms "
            f"p[79]=({pts[-1, 0]:6.2f},{pts[-1, 1]:6.2f}) m",
            flush=True,
        )

    with open_session(make_config([sys.argv[1]], "peer")) as s:
        s.declare_subscriber(Keys("ego").plan, show)
        stop.wait()


if __name__ == "__main__":
    main()
