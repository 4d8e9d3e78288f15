"""Coverage-guided fuzzing (atheris/libFuzzer) of the scene decoder and the CAN plan receiver.

    python tests/fuzz/fuzz_decoders.py scene|can RUNS OUT.json [libFuzzer flags]

Seeds are valid payloads; libFuzzer mutates them and random bytes. Any exception other than
the decoder's own typed rejection is a crash (libFuzzer stops and reports it). At RUNS cases
the rejection reasons are written to OUT.json and the process exits 0.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from collections import Counter

import atheris

with atheris.instrument_imports():
    from tiwm.io.can.protocol import Protocol
    from tiwm.io.can.receiver import PlanReceiver
    from tiwm.io.plan import Plan, Status
    from tiwm.io.scene import schema as scene
    from tiwm.world.synthetic import generate

TARGET, RUNS, OUT = sys.argv[1], int(sys.argv[2]), sys.argv[3]
counts: Counter = Counter()
receiver = PlanReceiver(fd=False)


def _finish():
    with open(OUT, "w") as f:
        json.dump(
            {
                "target": TARGET,
                "cases": sum(counts.values()),
                "outcomes": dict(counts),
                "receiver_errors": receiver.errors if TARGET == "can" else None,
                "max_rss_kb": int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]),
            },
            f,
        )
    os._exit(0)


def _outcome(data: bytes) -> str:
    if TARGET == "scene":
        try:
            scene.decode_scene(data)
            return "accepted"
        except scene.SceneError as exc:
            return exc.reason
    if len(data) < 2:
        return "short"
    return "events" if receiver.feed(0x180 + data[0] % 0x40, data[1:]) else "no_event"


def one_input(data: bytes) -> None:
    counts[_outcome(data)] += 1  # every case is counted once, whatever path it took
    if sum(counts.values()) >= RUNS:
        _finish()


def seeds() -> str:
    d = tempfile.mkdtemp(prefix=f"tiwm-fuzz-{TARGET}-")
    world, samples = generate(seed=1, count=6, rate_hz=2)
    if TARGET == "scene":
        items = [scene.encode(s.scene) for s in samples]
    else:
        import numpy as np

        proto = Protocol(False)
        plan = Plan(1, 2, 10**18, Status.OK, np.cumsum(np.ones((80, 2)), axis=0), 0.1, 5.0)
        items = [bytes([f.arbitration_id - 0x180]) + f.data for f in proto.sealed(proto.pack_plan(plan))[:20]]
    for i, item in enumerate(items):
        with open(os.path.join(d, f"seed{i}"), "wb") as f:
            f.write(item)
    return d


if __name__ == "__main__":
    corpus = seeds()
    atheris.Setup([sys.argv[0], corpus, *sys.argv[4:]], one_input)
    atheris.Fuzz()
