"""A 10 Hz scene stream whose clock steps back once (run by source_driver.py).

The first `before` scenes carry capture times `step_s` ahead of the wall clock (a publisher whose
clock ran fast); then its clock is corrected and the next `after` scenes carry true times: a
genuine step back of `step_s` on the only stream. It serves the map and sets source_info.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import wait_for, zenoh_session  # noqa: E402

from tiwm.io.scene.schema import encode  # noqa: E402
from tiwm.io.zenoh.transport import Keys, MapServer  # noqa: E402
from tiwm.world.synthetic import iter_scenes  # noqa: E402

RATE_HZ = 10.0


def main() -> None:
    ep, before, after, step_s = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    keys = Keys("ego")
    world, gen = iter_scenes(seed=6, rate_hz=RATE_HZ, base_time_ns=time.time_ns() + int(step_s * 1e9))
    with zenoh_session(ep) as session:
        server = MapServer(session, keys.map, encode(world.to_message()))
        pub = session.declare_publisher(keys.scene)
        wait_for(lambda: pub.matching_status.matching, 10)
        t0 = time.monotonic()
        for i in range(before + after):
            scene = next(gen)
            if i >= before:
                scene.header.capture_time_ns -= int(step_s * 1e9)
            time.sleep(max(0.0, t0 + i / RATE_HZ - time.monotonic()))
            pub.put(encode(scene), source_info=zenoh.SourceInfo(pub.id, i))
        time.sleep(0.5)
        pub.undeclare()
        server.close()
    print(json.dumps({"sent": before + after}))


if __name__ == "__main__":
    main()
