"""tiwm-runtime end to end, each part its own process, CAN read by tiwm-canmon across processes
inside a private network namespace."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from tiwm.io.bundle.manifest import load_bundle
from tiwm.io.can.protocol import Protocol
from tiwm.io.host.netns import namespace_unavailable, run_in_namespace
from tiwm.io.scene.raster import Rasterizer
from tiwm.io.scene.schema import decode_scene
from tiwm.runtime.loop import pose_motion
from tiwm.runtime.postprocess import filter_plan, forward
from tiwm.runtime.smoother import SpeedCap, retime
from tiwm.runtime.stream import CONFIRM_SCENES
from tiwm.safety.limits import load_limits
from tiwm.world.synthetic import iter_scenes

pytestmark = pytest.mark.system  # real processes, sessions and buses

HERE = Path(__file__).parent
STREAMS = [(40, 1), (30, 2)]  # (count, seed) at 10 Hz, one after the other
# the first scene planned per stream: after warm-up, and for a later stream (another publisher, so
# another source) after the CONFIRM_SCENES - 1 scenes it takes to agree that it is the new live one
FIRST_PLANNED = [15, 15 + CONFIRM_SCENES - 1]
HISTORY_OFFSETS = (15, 10, 5, 0)  # 10 Hz scenes at t-1.5, t-1.0, t-0.5, t


@pytest.fixture(scope="module")
def e2e(fp32_bundle, tmp_path_factory):
    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    out = tmp_path_factory.mktemp("e2e")
    streams = ",".join(f"{c}:{s}" for c, s in STREAMS)
    res = run_in_namespace(f"{sys.executable} {HERE}/drivers/e2e_driver.py {fp32_bundle} {out} {streams}", timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    data = json.loads((out / "e2e.json").read_text())
    data["runtime_stats"] = json.loads((out / "runtime.json").read_text())
    return data


def _offline_plans(bundle_dir, scenes, seed):
    """The same plans computed here: rasterize, encode each frame, plan over the strided history."""
    bundle = load_bundle(bundle_dir)
    enc = ort.InferenceSession(str(bundle.path("encoder")), providers=["CPUExecutionProvider"])
    plan = ort.InferenceSession(str(bundle.path("planner")), providers=["CPUExecutionProvider"])
    world, _ = iter_scenes(seed=seed, rate_hz=10)
    rz = Rasterizer(bundle.spec)
    rz.set_map(world.to_message())
    tokens = [enc.run(None, {"bev": rz.rasterize(s)[None]})[0][0] for s in scenes]
    out, limits = {}, load_limits()
    for k in range(15, len(scenes)):
        hist = np.stack([tokens[k - o] for o in HISTORY_OFFSETS])[None]
        traj, _ = filter_plan(plan.run(None, {"tokens": hist})[0][0])
        # the ego's speed from the last two poses starts the path where the plan is off it (the smoother)
        now, last = scenes[k], scenes[k - 1]
        motion = pose_motion((last.header.capture_time_ns, last.ego), (now.header.capture_time_ns, now.ego))
        if motion is not None:
            traj = retime(traj, 0.1, motion.speed, limits, SpeedCap.of_scene(now))
        out[now.header.seq] = Protocol().quantize(forward(traj)[0])
    return out


def test_every_valid_scene_after_warmup_gives_exactly_one_plan(e2e):
    assert e2e["warmed_up"] and all(p["rc"] == 0 for p in e2e["publishers"])
    marks = e2e["stream_marks"] + [len(e2e["scenes"])]
    assert [b - a for a, b in zip(marks, marks[1:])] == [c for c, _ in STREAMS]
    plans = [e for e in e2e["canmon"]["events"] if e["event"] == "plan"]
    expected = [seq for (count, _), first in zip(STREAMS, FIRST_PLANNED) for seq in range(first, count)]
    assert [p["scene_seq"] for p in plans] == expected
    assert [p["scene_seq"] for p in e2e["plans"]] == expected  # the Zenoh plan topic too
    stats = e2e["runtime_stats"]
    c = stats["counters"]
    assert c["received"] == sum(n for n, _ in STREAMS)
    assert c["received"] == c["dropped"] + c["rejected"] + c["unplanned"] + c["planned"] + c["pending"]
    assert c["planned"] == len(expected) and c["dropped"] == 0
    assert stats["rejected"] == {"foreign_source": CONFIRM_SCENES - 1}  # the second stream's first scenes
    assert stats["unplanned"] == {"warming": 15 * len(STREAMS)}
    assert c["resets"] == 1 and c["rebinds"] == 1  # the second stream is bound anew: ring reset, never mixed


def test_plan_points_equal_offline_inference(e2e, fp32_bundle):
    plans = [e for e in e2e["canmon"]["events"] if e["event"] == "plan"]
    marks = e2e["stream_marks"] + [len(e2e["scenes"])]
    i = 0
    for (count, seed), first, a, b in zip(STREAMS, FIRST_PLANNED, marks, marks[1:]):
        scenes = [decode_scene(bytes.fromhex(h)) for h in e2e["scenes"][a:b]]
        offline = _offline_plans(fp32_bundle, scenes, seed)
        for _ in range(count - first):
            p = plans[i]
            i += 1
            assert np.abs(np.array(p["points"]) - offline[p["scene_seq"]]).max() <= 0.01 + 1e-6


def test_can_counters_and_crcs_are_valid(e2e):
    summary = e2e["canmon"]["events"][-1]
    assert summary["event"] == "summary"
    assert summary["errors"] == {} and summary["lost_frames"] == 0
    assert summary["plans"] == sum(c - f for (c, _), f in zip(STREAMS, FIRST_PLANNED)) and summary["heartbeats"] > 20
    config = [e for e in e2e["canmon"]["events"] if e.get("message") == "TIWM_HEARTBEAT_CONFIG"]
    from tiwm.engine import openvino_device
    from tiwm.io.can.protocol import Protocol
    from tiwm.io.plan import EngineKind

    ran = e2e["runtime_stats"]["engine"].split()[1]  # the engine auto chose, as the runtime reported it
    assert ran == "openvino" if openvino_device()[0] is not None else ran in ("cpu", "openvino-native")
    assert config and {e["ENGINE"] for e in config} == {Protocol().codes["ENGINE"][EngineKind.of(ran)]}


def test_state_machine_and_recovery(e2e):
    states = e2e["states"]
    # INIT is over before the status topic starts; STOPPED is the last status at SIGTERM
    assert states[0] == "WARMING"
    first_active = states.index("ACTIVE")
    assert "STALE" in states[first_active:]
    stale = states.index("STALE", first_active)
    assert "ACTIVE" in states[stale:]  # a restarted stream recovers
    assert states[-1] in ("STALE", "STOPPED")
    out = e2e["runtime"]["stdout"]
    assert "state INIT -> WARMING" in out and "WARMING -> ACTIVE" in out and "ACTIVE -> STALE" in out
    assert e2e["runtime"]["rc"] == 0 and "Traceback" not in e2e["runtime"]["stderr"]
