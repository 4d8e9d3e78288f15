"""tiwm-view: a real Foxglove WebSocket server fed by a live runtime, read by a real client."""

from __future__ import annotations

import base64
import json
import struct
import time

import numpy as np
import pytest
from helpers import BIN, finish, free_port, spawn, spawn_router, stop, wait_for

from tiwm.io.host.netns import listening, namespace_unavailable, run_in_namespace
from tiwm.io.zenoh.messages import decode_plan

pytestmark = pytest.mark.system
pytest.importorskip("foxglove")
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # the protocol's binary opcode for a message on a subscription


def _protobuf_class(channel: dict):
    """The message class of a protobuf channel, from the FileDescriptorSet the server advertises."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def _watch(port: int, topics: set[str], want: int, timeout: float, advertised: set | None = None):
    """Connect as Foxglove does, subscribe to `topics`, collect until each has `want` messages;
    (channels by topic, messages by topic); `advertised` collects every topic the server offered."""
    from websockets.sync.client import connect

    channels: dict[str, dict] = {}
    got: dict[str, list] = {t: [] for t in topics}
    deadline = time.monotonic() + timeout
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        by_sub: dict[int, str] = {}
        while time.monotonic() < deadline and min(len(v) for v in got.values()) < want:
            try:
                frame = ws.recv(timeout=1)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    if advertised is not None:
                        advertised.update(c["topic"] for c in msg["channels"])
                    new = [c for c in msg["channels"] if c["topic"] in topics and c["topic"] not in channels]
                    for c in new:
                        channels[c["topic"]] = c
                        by_sub[len(by_sub) + 1] = c["topic"]
                    subs = [
                        {"id": i, "channelId": channels[t]["id"]}
                        for i, t in by_sub.items()
                        if t in {c["topic"] for c in new}
                    ]
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            assert frame[0] == MESSAGE_DATA
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            got[by_sub[sub_id]].append((log_time, frame[13:]))
    return channels, got


def test_view_serves_raster_scene_plan_and_control_to_a_foxglove_client(fp32_bundle, tmp_path):
    ep, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    recording = tmp_path / "view.mcap"
    router = spawn_router(ep)
    procs = []
    try:
        viewer = spawn(
            "tiwm-view",
            "--zenoh",
            ep,
            "--model",
            str(fp32_bundle),
            "--port",
            str(port),
            "--mcap",
            str(recording),
            "--snapshot",
            str(tmp_path / "snap.png"),
        )
        procs.append(viewer)
        assert (
            wait_for(lambda: viewer.poll() is not None or listening(f"tcp/127.0.0.1:{port}"), 20)
            and viewer.poll() is None
        )
        runtime = spawn("tiwm-runtime", "--zenoh", ep, "--model", str(fp32_bundle))
        procs.append(runtime)
        # 20 s of scenes: under auto the runtime times its engines in a child process before it plans
        scenes = spawn("tiwm-scenes", "--zenoh", ep, "--rate", "10", "--count", "200", "--quiet")
        procs.append(scenes)
        topics = {
            "/view/raster",
            "/view/planned",
            "/view/scene",
            "/view/plan",
            "/view/control",
            "/view/timings",
            "/view/status",
        }
        advertised: set[str] = set()
        channels, got = _watch(port, topics, want=3, timeout=60, advertised=advertised)
        assert finish(scenes, 30)[0] == 0
    finally:
        results = [stop(p, 20) for p in reversed(procs)]
        stop(router)
    assert all(rc == 0 and "Traceback" not in err for rc, _, err in results), [r[2][-2000:] for r in results]
    assert {t: len(v) >= 3 for t, v in got.items()} == dict.fromkeys(topics, True)
    assert (
        channels["/view/raster"]["encoding"] == "protobuf"
        and channels["/view/raster"]["schemaName"] == "foxglove.RawImage"
    )

    image_cls = _protobuf_class(channels["/view/raster"])
    image = image_cls.FromString(got["/view/raster"][-1][1])
    assert image.encoding == "rgb8" and image.width > 0 and image.height > 0
    rgb = np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
    assert rgb.std() > 0  # a drawn raster, not a blank one
    planned = [image_cls.FromString(m) for _, m in got["/view/planned"]]
    assert all((p.width, p.height) == (image.width, image.height) for p in planned)
    drawn = [np.frombuffer(p.data, np.uint8).reshape(p.height, p.width, 3) for p in planned]
    magenta = [int(((d[..., 0] > 200) & (d[..., 1] < 80) & (d[..., 2] > 200)).sum()) for d in drawn]
    red = [int(((d[..., 0] > 240) & (d[..., 1] < 40) & (d[..., 2] < 40)).sum()) for d in drawn]
    assert all(m + r > 20 for m, r in zip(magenta, red)), (magenta, red)  # each plan drawn on its raster
    assert (tmp_path / "snap.png").stat().st_size > 1000
    plan_cls = _protobuf_class(channels["/view/plan"])
    entity = plan_cls.FromString(got["/view/plan"][-1][1]).entities[0]
    assert entity.id == "plan" and len(entity.lines[0].points) == 81  # the ego origin, then 80 points

    scene_cls = _protobuf_class(channels["/view/scene"])
    lines = scene_cls.FromString(got["/view/scene"][-1][1]).entities[0].lines
    (trail,) = [ln for ln in lines if abs(ln.color.g - 0.55) < 1e-3]  # the ego's trail: behind it, ending at it
    assert len(trail.points) >= 3 and trail.points[0].x < -1.0 and abs(trail.points[-1].x) < 1e-6

    control = json.loads(got["/view/control"][-1][1])
    assert {"plan_seq", "speed_mps", "accel_mps2", "curvature_per_m", "clamped"} <= set(control)
    timings = json.loads(got["/view/timings"][-1][1])
    assert timings["latency_ms"] > 0 and {"encode_ms", "plan_ms"} <= set(timings)
    assert json.loads(channels["/view/timings"]["schema"])["title"] == "tiwm.Timings"
    # the runtime's own msgpack channels: not offered to an app that cannot decode them, but recorded
    assert advertised >= topics and not any(t.startswith("/tiwm/") for t in advertised), advertised

    from tiwm.io.recording import read_recording

    header, records = read_recording(recording)  # the viewer's MCAP is a tiwm recording too
    kinds = {r.kind for r in records}
    assert header.vehicle == "ego" and {"scene", "map", "plan", "status"} <= kinds
    plan = decode_plan([r.payload for r in records if r.kind == "plan"][-1])  # the runtime's message, byte for byte
    # any status the runtime stamps (LATE: over budget on a busy machine; INVALID: the demo model's own plan
    # failed a check on this stream), and the stamp agrees with the plan check's findings
    assert plan.status in ("OK", "LATE", "INVALID") and plan.scene_seq >= 15
    assert (plan.status == "INVALID") == bool(plan.failed_checks), (plan.status, plan.failed_checks)
    assert sum(r.kind == "scene" for r in records) >= 10


def test_demo_with_the_viewer(fp32_bundle):
    """tiwm-demo --view on its fixed ports, so inside a private namespace where nothing else listens."""
    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    res = run_in_namespace(f"{BIN}/tiwm-demo --view --model {fp32_bundle} --fp32 --duration 5", timeout=240)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-3000:]
    assert "ws://127.0.0.1:8765" in res.stdout
    done = json.loads(
        next(line for line in res.stdout.splitlines() if line.startswith("tiwm-view: done")).split(" ", 2)[2]
    )
    assert done["scene"] >= 40 and done["plan"] >= 30 and done["rejected"] == 0


def test_view_without_a_port_is_a_clear_error(fp32_bundle):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        rc, out, err = finish(
            spawn("tiwm-view", "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--port", str(s.getsockname()[1])), 30
        )
    assert rc == 2 and "tiwm-view: error" in err and "Traceback" not in err
