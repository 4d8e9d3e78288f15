"""A second publisher on the runtime's scene key, in its own process (run by bad_traffic_driver.py).

Bad payloads of every kind interleaved with the valid stream, then a flood of garbage as fast as
Zenoh takes it, then interleaved again. Publishes with congestion control BLOCK so that nothing it
sends is dropped before the runtime's subscriber; prints what it sent as JSON.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import bad_payloads, expected_rejection, zenoh_session  # noqa: E402

from tiwm.io.zenoh.transport import Keys  # noqa: E402
from tiwm.world.synthetic import iter_scenes  # noqa: E402

INTERLEAVED_PERIOD_S = 0.045  # with the 10 Hz valid stream, well within what the loop drains
FLOOD = 2000
GARBAGE = b"\x00\xffnot msgpack"


def main() -> None:
    ep, seconds = sys.argv[1], float(sys.argv[2])
    _, gen = iter_scenes(seed=99, rate_hz=10)
    kinds = [bad_payloads(next(gen)) for _ in range(4)]
    sent: dict[str, int] = {}
    with zenoh_session(ep) as session:
        pub = session.declare_publisher(Keys("ego").scene, congestion_control=zenoh.CongestionControl.BLOCK)

        def interleave(duration_s: float, i0: int) -> int:
            i, t0 = i0, time.monotonic()
            while time.monotonic() - t0 < duration_s:
                payloads = kinds[i % len(kinds)]
                name = list(payloads)[i % len(payloads)]
                pub.put(payloads[name])
                reason = expected_rejection(payloads[name])
                sent[reason] = sent.get(reason, 0) + 1
                i += 1
                time.sleep(INTERLEAVED_PERIOD_S)
            return i

        i = interleave(seconds / 2, 0)
        time.sleep(0.5)  # the queue holds no interleaved payload when the flood starts
        for _ in range(FLOOD):
            pub.put(GARBAGE)
        time.sleep(0.5)
        interleave(seconds / 2, i)
        pub.undeclare()
    print(json.dumps({"sent": sent, "flood": FLOOD, "flood_reason": expected_rejection(GARBAGE)}))


if __name__ == "__main__":
    main()
