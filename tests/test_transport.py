"""Real Zenoh sessions over tcp loopback: router, clients, map by query, streams, record/replay."""

from __future__ import annotations

import json
import time

import pytest
from helpers import endpoint, finish, spawn, spawn_router, stop, wait_for, zenoh_session

from tiwm.io.recording import RecordingError, read_recording
from tiwm.io.scene.schema import decode_map, decode_scene, encode
from tiwm.io.zenoh.transport import (
    BoundedSubscriber,
    Keys,
    MapServer,
    TransportError,
    fetch_maps,
    make_config,
    open_session,
)
from tiwm.world.synthetic import iter_scenes

KEYS = Keys("ego")


@pytest.fixture()
def router():
    ep = endpoint()
    r = open_session(make_config(mode="router", listen=[ep]))
    yield ep
    r.close()


def test_router_two_clients_map_query_and_lossless_20hz(router):
    world, gen = iter_scenes(seed=4, rate_hz=20, base_time_ns=10**18)
    payloads = [encode(next(gen)) for _ in range(40)]
    map_payload = encode(world.to_message())
    with zenoh_session(router) as producer, zenoh_session(router) as consumer:
        server = MapServer(producer, KEYS.map, map_payload)
        sub = BoundedSubscriber(consumer, KEYS.scene, capacity=64)
        pub = producer.declare_publisher(KEYS.scene)
        assert wait_for(lambda: pub.matching_status.matching, 5)
        got_maps = fetch_maps(consumer, KEYS.map)
        assert got_maps == [map_payload] and decode_map(got_maps[0]).map_id == world.map_id
        t0 = time.monotonic()
        for i, p in enumerate(payloads):
            time.sleep(max(0.0, t0 + i / 20 - time.monotonic()))
            pub.put(p)
        received = []
        while len(received) < len(payloads):
            item = sub.get(timeout=3.0)
            assert item is not None, f"lost scenes: got {len(received)} of {len(payloads)}"
            received.append(item[0])
        assert received == payloads and sub.dropped == 0 and sub.received == 40
        assert [decode_scene(p).header.seq for p in received] == list(range(40))
        sub.close()
        server.close()


def test_the_preferred_source_is_served_first_and_never_evicted(router):
    """A flood from a second publisher cannot evict or delay the stream the runtime is bound to."""
    import zenoh

    with zenoh_session(router) as a, zenoh_session(router) as b, zenoh_session(router) as c:
        sub = BoundedSubscriber(c, KEYS.scene, capacity=4)
        live, flood = a.declare_publisher(KEYS.scene), b.declare_publisher(KEYS.scene)
        assert wait_for(lambda: live.matching_status.matching and flood.matching_status.matching, 5)
        live_id = f"{live.id.zid}:{live.id.eid}"
        sub.prefer(live_id)
        for i in range(3):
            live.put(b"live%d" % i, source_info=zenoh.SourceInfo(live.id, i))
            for _ in range(20):
                flood.put(b"flood")
        assert wait_for(lambda: sub.received == 63, 5)
        got = [sub.get(0.1) for _ in range(sub.pending())]
        assert [g[0] for g in got[:3]] == [b"live0", b"live1", b"live2"] and {g[3] for g in got[:3]} == {live_id}
        assert [g[0] for g in got[3:]] == [b"flood"] * 4 and got[3][3] is None  # no source_info: anonymous
        assert sub.dropped == 56 and sub.received == len(got) + sub.dropped
        sub.close()


def test_bounded_subscriber_counts_drops(router):
    with zenoh_session(router) as a, zenoh_session(router) as b:
        sub = BoundedSubscriber(b, "tiwm/ego/scene", capacity=3)
        pub = a.declare_publisher("tiwm/ego/scene")
        assert wait_for(lambda: pub.matching_status.matching, 5)
        for i in range(10):
            pub.put(bytes([i]))
        assert wait_for(lambda: sub.received == 10, 5)
        kept = [sub.get(0.1)[0] for _ in range(sub.pending())]
        assert kept == [bytes([7]), bytes([8]), bytes([9])]
        assert sub.dropped == 7 and sub.received == len(kept) + sub.dropped
        sub.close()


def test_client_without_router_fails_clearly_and_peer_waits():
    ep = endpoint()
    with pytest.raises(TransportError, match="cannot open"):
        open_session(make_config([ep], "client"))
    with open_session(make_config([ep], "peer")) as peer:  # opens; connects once a listener appears
        sub = BoundedSubscriber(peer, KEYS.scene)
        r = open_session(make_config(mode="router", listen=[ep]))
        try:
            with zenoh_session(ep) as pub_session:
                pub = pub_session.declare_publisher(KEYS.scene)
                assert wait_for(lambda: pub.matching_status.matching, 10)
                pub.put(b"late")
                item = sub.get(timeout=5)
                assert item is not None and item[0] == b"late"
        finally:
            sub.close()
            r.close()


def test_bad_config_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "z.json5"
    bad.write_text("{ mode: 'nonsense' }")
    with pytest.raises(TransportError, match="invalid"):
        open_session(make_config(config_file=bad))
    with pytest.raises(TransportError, match="does not exist"):
        make_config(config_file=tmp_path / "missing.json5")


def test_cli_router_and_scenes_deliver_20_scenes_and_the_map():
    ep = endpoint()
    router = spawn_router(ep)
    try:
        with zenoh_session(ep) as s:
            sub = BoundedSubscriber(s, KEYS.scene, capacity=100)
            pub = spawn("tiwm-scenes", "--zenoh", ep, "--count", "20", "--rate", "20", "--seed", "7")
            scenes = []
            while len(scenes) < 20:
                item = sub.get(timeout=10)
                assert item is not None, f"only {len(scenes)} scenes arrived"
                scenes.append(decode_scene(item[0]))
            m = decode_map(fetch_maps(s, KEYS.map)[0])
            assert {sc.header.map_id for sc in scenes} == {m.map_id}
            assert [sc.header.seq for sc in scenes] == list(range(20))
            rc, out, err = finish(pub)
            assert rc == 0 and "20 scenes published" in out, err
            sub.close()
    finally:
        rc, _, err = stop(router, 30)  # its links close on SIGTERM; under load that took over 10 s once in CI
        assert rc == 0, err


def test_record_and_replay_reproduce_the_stream(tmp_path):
    ep = endpoint()
    rec_file = tmp_path / "rec.mcap"
    router = spawn_router(ep)
    try:
        with zenoh_session(ep) as s:
            sub = BoundedSubscriber(s, KEYS.scene, capacity=100)
            recorder = spawn("tiwm-record", "--zenoh", ep, "--out", str(rec_file), "--count", "15")
            pub = spawn("tiwm-scenes", "--zenoh", ep, "--count", "15", "--rate", "10", "--seed", "3")
            live = [sub.get(timeout=10) for _ in range(15)]
            assert all(live)
            assert finish(pub)[0] == 0
            rc, out, err = finish(recorder)
            assert rc == 0 and "wrote 15 scenes and 1 map" in out, err + out
            header, records = read_recording(rec_file)
            assert header.vehicle == "ego"
            recorded = [r.payload for r in records if r.kind == "scene"]
            assert recorded == [p for p, *_ in live]
            gaps = [b.t_ns - a.t_ns for a, b in zip(records[1:], records[2:])]
            assert 0.05e9 < sorted(gaps)[len(gaps) // 2] < 0.15e9  # arrival times kept (10 Hz)
            replay = spawn("tiwm-scenes", "--zenoh", ep, "--replay", str(rec_file), "--speed", "4")
            replayed = [sub.get(timeout=10) for _ in range(15)]
            assert [p for p, *_ in replayed] == recorded
            assert finish(replay)[0] == 0
            retimed = spawn("tiwm-scenes", "--zenoh", ep, "--replay", str(rec_file), "--speed", "4", "--retime")
            got = [decode_scene(sub.get(timeout=10)[0]) for _ in range(15)]
            assert finish(retimed)[0] == 0
            original = [decode_scene(p) for p in recorded]
            shift = got[0].header.capture_time_ns - original[0].header.capture_time_ns
            assert abs(got[0].header.capture_time_ns - time.time_ns()) < 5e9 and shift > 0  # now, not then
            for a, b in zip(original, got):  # the same scenes, moved in time by one offset
                assert b.header.capture_time_ns - a.header.capture_time_ns == shift
                b.header.capture_time_ns = a.header.capture_time_ns
                assert b == a
            sub.close()
    finally:
        stop(router)


def _small_recording(path, kinds=("scene", "map")):
    from tiwm.io.recording import RecordingWriter
    from tiwm.io.scene.schema import encode
    from tiwm.world.synthetic import generate

    world, samples = generate(seed=4, count=20, rate_hz=10)
    with RecordingWriter(path, "ego", 1_700_000_000 * 10**9, kinds) as rec:
        rec.add("map", 0, encode(world.to_message()))
        for i, s in enumerate(samples):
            rec.add("scene", i * 10**8, encode(s.scene), publish_ns=s.scene.header.capture_time_ns)
    return world, samples


def test_recording_is_plain_mcap_with_a_schema_per_channel(tmp_path):
    """Any MCAP reader (here the reference indexed reader, not our stream reader) sees typed channels."""
    import msgspec
    from mcap.reader import make_reader

    path = tmp_path / "drive.mcap"
    _, samples = _small_recording(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        messages = list(reader.iter_messages())
    assert meta["tiwm"]["vehicle"] == "ego" and meta["tiwm"]["format"] == "tiwm-recording/2"
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {"/tiwm/scene", "/tiwm/map"}
    assert summary.statistics.message_count == 21
    for channel in topics.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "msgpack" and schema.encoding == "jsonschema"
        doc = json.loads(schema.data)
        assert schema.name in ("tiwm.Scene", "tiwm.MapData") and "$defs" in doc
    scenes = [(m, c) for _, c, m in messages if c.topic == "/tiwm/scene"]
    assert [m.publish_time for m, _ in scenes] == [s.scene.header.capture_time_ns for s in samples]
    scene_schema = json.loads(summary.schemas[topics["/tiwm/scene"].schema_id].data)
    root = scene_schema["$defs"][scene_schema["$ref"].rsplit("/", 1)[1]]
    fields = msgspec.msgpack.decode(scenes[0][0].data)
    assert set(fields) <= set(root["properties"]) and set(root["required"]) <= set(fields)


def test_malformed_recording(tmp_path):
    from mcap.writer import Writer

    good = tmp_path / "good.mcap"
    _small_recording(good)
    data = good.read_bytes()
    bad = tmp_path / "bad.mcap"
    for cut in (len(data) // 2, len(data) - 10, 30):
        bad.write_bytes(data[:cut])
        with pytest.raises(RecordingError, match="truncated"):
            read_recording(bad)
    damaged = bytearray(data)
    damaged[len(data) // 3 : len(data) // 3 + 16] = bytes(16)
    bad.write_bytes(bytes(damaged))
    with pytest.raises(RecordingError, match="damaged MCAP file.*crc"):
        read_recording(bad)
    bad.write_bytes(b"hello")
    with pytest.raises(RecordingError, match="not a tiwm recording .not an MCAP file"):
        read_recording(bad)
    with open(bad, "wb") as f:  # a valid MCAP from someone else's tool
        w = Writer(f)
        w.start()
        w.add_message(w.register_channel("/other", "json", 0), 1, b"{}", 1)
        w.finish()
    with pytest.raises(RecordingError, match="no 'tiwm' metadata"):
        read_recording(bad)
    with pytest.raises(RecordingError, match="cannot read recording"):
        read_recording(tmp_path / "absent.mcap")
