"""One plan on this machine's architecture, for test_vehicle.py's aarch64 smoke test: run natively, and in
an arm64 Debian root under qemu-user with the project pip-installed there (scripts/aarch64-install).

The runtime's imports; the engine `--engine auto` picks; a bundle loaded; a recorded stream's scenes
rasterized and encoded into the token ring, as the loop does; one plan; and CAN frames (classic and FD,
sealed with E2E) packed from it and from the reference plan given in (x86's). Writes one JSON document.

    python aarch64_smoke.py BUNDLE RECORDING OUT.json [--reference X86.json] [--engine cpu]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

PLAN_TIME_NS = 1_767_225_600_000_000_000  # fixed stamps: the frames depend on the points alone


def frames_of(points, scene_seq: int) -> dict[str, list[str]]:
    import numpy as np

    from tiwm.io.can.protocol import Protocol
    from tiwm.io.plan import Plan

    plan = Plan(0, scene_seq, PLAN_TIME_NS, "OK", np.asarray(points, np.float64), 0.1, 5.0)
    out = {}
    for fd in (False, True):
        proto = Protocol(fd)
        out["fd" if fd else "classic"] = [f.data.hex() for f in proto.sealed(proto.pack_plan(plan))]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("bundle")
    ap.add_argument("recording", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--reference", type=Path, help="a document of this script's whose points to pack as well")
    ap.add_argument("--engine", default="auto")
    args = ap.parse_args()
    reference = json.loads(args.reference.read_text()) if args.reference else None
    t0 = time.monotonic()
    import numpy as np

    import tiwm.runtime.cli  # noqa: F401  (the runtime's whole import graph: zenoh, python-can, cantools, autosar-e2e)
    from tiwm.engine import EngineConfig, resolve
    from tiwm.io.bundle.manifest import load_bundle
    from tiwm.io.recording import read_recording
    from tiwm.io.scene.raster import Rasterizer
    from tiwm.io.scene.schema import decode_map, decode_scene
    from tiwm.runtime.model import Model
    from tiwm.runtime.postprocess import postprocess
    from tiwm.runtime.ring import TokenRing

    imported_s = time.monotonic() - t0
    auto = resolve(EngineConfig())  # what --engine auto runs here
    model = Model(load_bundle(args.bundle), EngineConfig(engine=args.engine))
    loaded_s = time.monotonic() - t0
    spec = model.spec
    _, records = read_recording(args.recording)
    raster = Rasterizer(spec)
    raster.set_map(decode_map(next(r.payload for r in records if r.kind == "map")))
    h, t = spec.history, spec.tokens
    ring = TokenRing(h.frames, h.stride_s, h.tolerance_s, t.count, t.dim, 20)
    bev = np.zeros(spec.raster_shape, np.float32)
    history = scene = None
    for r in (r for r in records if r.kind == "scene"):
        scene = decode_scene(r.payload)
        raster.rasterize(scene, out=bev)
        ring.push(scene.header.capture_time_ns, scene.header.seq, model.encode(bev))
        history, _ = ring.history(scene.header.capture_time_ns)
        if history is not None:
            break
    assert history is not None and scene is not None, "the recording never filled the history"
    points, _, _ = postprocess(model.plan(history))
    doc = {
        "machine": platform.machine(),
        "auto_engine": auto.name,
        "auto_reason": auto.reason,
        "engine": model.engine.name,
        "imported_s": imported_s,
        "loaded_s": loaded_s,
        "total_s": time.monotonic() - t0,
        "scene_seq": scene.header.seq,
        "points": points.tolist(),
        "frames": frames_of(points, scene.header.seq),
    }
    if reference is not None:
        doc["reference_frames"] = frames_of(reference["points"], reference["scene_seq"])
    args.out.write_text(json.dumps(doc))


if __name__ == "__main__":
    main()
