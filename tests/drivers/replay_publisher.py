"""A second publisher that replays the live stream onto its own key (run by source_driver.py).

It subscribes to the scene key, keeps the live stream's valid scenes, and for `seconds` puts,
as fast as it can: re-publications of older valid scenes (from an entity that sets its
source_info, as a logging tool replaying by mistake would) and single-bit flips of the newest
live scene (from an entity that sets none, as a faulty publisher might), some of which still
decode. Prints what it sent as JSON.
"""

from __future__ import annotations

import json
import random
import sys
import threading
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import zenoh_session  # noqa: E402

from tiwm.io.scene.schema import SceneError, decode_scene  # noqa: E402
from tiwm.io.zenoh.transport import Keys  # noqa: E402

REPLAY_MIN_AGE = 3  # scenes: a replay is at least this many scenes older than the newest live one
RATE_HZ = 300


def main() -> None:
    ep, seconds = sys.argv[1], float(sys.argv[2])
    key = Keys("ego").scene
    live: list[bytes] = []
    lock = threading.Lock()
    rnd = random.Random(0)
    sent = {"replay": 0, "bitflip": 0, "bitflip_decodes": 0}

    def on_scene(sample):
        if sample.source_info is None:
            return  # our own flips
        data = sample.payload.to_bytes()
        try:
            decode_scene(data)
        except SceneError:
            return
        with lock:
            if not live or data not in live[-REPLAY_MIN_AGE:]:
                live.append(data)
                del live[:-200]

    with zenoh_session(ep) as session:
        sub = session.declare_subscriber(key, on_scene)
        replayer = session.declare_publisher(key)
        flipper = session.declare_publisher(key)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0 or len(live) <= REPLAY_MIN_AGE:  # let some live scenes arrive
            time.sleep(0.05)
        sn = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            with lock:
                newest, old = live[-1], live[rnd.randrange(0, len(live) - REPLAY_MIN_AGE)]
            if rnd.random() < 0.5:
                replayer.put(old, source_info=zenoh.SourceInfo(replayer.id, sn))
                sn += 1
                sent["replay"] += 1
            else:
                flipped = bytearray(newest)
                flipped[rnd.randrange(len(flipped))] ^= 1 << rnd.randrange(8)
                flipper.put(bytes(flipped))
                sent["bitflip"] += 1
                try:
                    decode_scene(bytes(flipped))
                    sent["bitflip_decodes"] += 1
                except SceneError:
                    pass
            time.sleep(1.0 / RATE_HZ)
        sub.undeclare()
        replayer.undeclare()
        flipper.undeclare()
    print(json.dumps(sent))


if __name__ == "__main__":
    main()
