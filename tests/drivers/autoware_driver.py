"""The runtime in an Autoware system, run inside a private network namespace by test_ros2.py.

Separate processes: tiwm-router and tiwm-runtime --input ros2 (CAN on udp_multicast). This process
is the Autoware side: zenoh-ros2-sdk (an independent Python implementation of rmw_zenoh) publishes
odometry, predicted objects and the route, and a second publisher sends objects of another type
version; or, with --bag, a ROS 2 MCAP bag of the same messages is written with rosbags and played
by tiwm-ros2-play. zenoh-ros2-sdk subscribes to the Trajectory; this process also reads the CAN bus,
the raw Trajectory samples and the liveliness tokens, and writes one JSON document. It checks every
Trajectory it received as Autoware's planning validator would (tiwm.safety.plan_check, with the ego's
odometry and the objects it published), on the road of tests/autoware_world.py: curved by default,
straight with --straight, the ego at --speed m/s (8 by default; 0 stands).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
import autoware_world as W  # noqa: E402
import can  # noqa: E402
import numpy as np  # noqa: E402
from helpers import BIN, spawn, spawn_router, stop, zenoh_session  # noqa: E402

from tiwm.io.can.receiver import PlanReceiver  # noqa: E402
from tiwm.io.ros2 import rmw_zenoh as R  # noqa: E402
from tiwm.io.ros2 import types as T  # noqa: E402

EP, PORT = "tcp/127.0.0.1:7447", 7447
GROUP = "239.74.163.2"
SECONDS, OBJECTS_HZ = 10.0, 10.0
BAG_EPOCH_NS = 1_767_225_600 * 10**9  # 2026-01-01: a bag recorded in the past


def quiet_for(count, quiet_s: float, limit_s: float) -> None:
    """Wait until count() has not changed for quiet_s (at most limit_s): every answer to the inputs is in."""
    deadline, last, since = time.monotonic() + limit_s, count(), time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - since < quiet_s:
        time.sleep(0.05)
        if count() != last:
            last, since = count(), time.monotonic()


def _sdk():
    import zenoh_ros2_sdk as Z

    Z.get_registry(messages_dir=str(T.msg_root()))  # our .msg files: the SDK cannot download its own here
    return Z


def _write_bag(path: Path, route_ids: list[int], road: W.Road) -> dict:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = T.typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            name: w.add_connection(topic, name, typestore=store)
            for name, topic in (
                (T.ODOMETRY, "/localization/kinematic_state"),
                (T.PREDICTED_OBJECTS, "/perception/object_recognition/objects"),
                (T.ROUTE, "/planning/mission_planning/route"),
            )
        }
        n = 0
        w.write(
            conns[T.ROUTE],
            BAG_EPOCH_NS,
            T.serialize(T.message(T.ROUTE)(**W.route_fields(BAG_EPOCH_NS, route_ids, road)), T.ROUTE),
        )
        for k in range(int(SECONDS * 20)):
            t = k / 20
            ns = BAG_EPOCH_NS + int(round(t * 1e9)) + 200_000_000
            odom = T.message(T.ODOMETRY)(**W.odometry_fields(ns, t, road))
            w.write(conns[T.ODOMETRY], ns, T.serialize(odom, T.ODOMETRY))
            if k % 2 == 0:
                objs = T.message(T.PREDICTED_OBJECTS)(**W.objects_fields(ns, t, road))
                w.write(conns[T.PREDICTED_OBJECTS], ns, T.serialize(objs, T.PREDICTED_OBJECTS))
            n += 1 + (k % 2 == 0)
    return {"messages": n + 1, "topics": sorted(conns)}


def main() -> None:
    bundle, out_dir = sys.argv[1], Path(sys.argv[2])
    bag_mode = "--bag" in sys.argv
    speed = float(sys.argv[sys.argv.index("--speed") + 1]) if "--speed" in sys.argv else W.ROAD.ego_speed_mps
    road = W.Road(curvature_per_m=0.0 if "--straight" in sys.argv else W.ROAD.curvature_per_m, ego_speed_mps=speed)
    map_path = out_dir / "map.osm"
    route_ids = W.write_map(map_path, road)["route"]
    router = spawn_router(EP)
    stats = out_dir / "runtime.json"
    args = ["--zenoh", EP, "--model", bundle, "-i", "udp_multicast", "-c", GROUP, "--stats-json", str(stats)]
    args += ["--input", "ros2", "--lanelet2-map", str(map_path), f"--lanelet2-origin={W.ORIGIN[0]},{W.ORIGIN[1]}"]
    if bag_mode:
        args += ["--max-scene-age-ms", "0"]
    runtime = spawn("tiwm-runtime", *args)
    bus = can.Bus(interface="udp_multicast", channel=GROUP)
    rx, done = PlanReceiver(False), threading.Event()
    can_plans: dict[int, np.ndarray] = {}  # capture time (us, mod 2^32) -> points

    def receive():
        while not done.is_set():
            m = bus.recv(0.1)
            if m is not None:
                for kind, v in rx.feed(m.arbitration_id, bytes(m.data)):
                    if kind == "plan":
                        can_plans[v.capture_time_us] = v.points

    threading.Thread(target=receive, daemon=True).start()
    Z = _sdk()
    traj_key = R.data_key(0, "/planning/scenario_planning/trajectory", T.TRAJECTORY)
    diag_key = R.data_key(0, "/diagnostics", T.DIAGNOSTICS)
    sdk_msgs, raw, diags = [], [], []
    result: dict = {}
    with zenoh_session(EP) as session:
        raw_sub = session.declare_subscriber(
            traj_key,
            lambda s: raw.append(
                (str(s.key_expr), s.attachment.to_bytes() if s.attachment is not None else b"", s.payload.to_bytes())
            ),
        )
        diag_sub = session.declare_subscriber(diag_key, lambda s: diags.append(1))
        sdk_sub = Z.ROS2Subscriber(
            "/planning/scenario_planning/trajectory",
            T.TRAJECTORY,
            lambda msg: sdk_msgs.append(msg),
            router_ip="127.0.0.1",
            router_port=PORT,
            type_hash=T.type_hash(T.TRAJECTORY),
        )
        deadline = time.monotonic() + 60
        while not any("-> WARMING" in line for line in _lines(runtime)) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        t0_ns = time.time_ns()
        if bag_mode:
            bag = out_dir / "bag"
            result["bag"] = _write_bag(bag, route_ids, road)
            play = subprocess.run(
                [str(BIN / "tiwm-ros2-play"), str(bag), "--zenoh", EP], capture_output=True, text=True, timeout=120
            )
            result["play"] = {"rc": play.returncode, "stdout": play.stdout[-500:], "stderr": play.stderr[-1500:]}
            t0_ns = BAG_EPOCH_NS + 200_000_000
        else:

            def publisher(topic: str, type_name: str, type_hash: str | None = None):
                h = type_hash or T.type_hash(type_name)
                return Z.ROS2Publisher(topic, type_name, router_ip="127.0.0.1", router_port=PORT, type_hash=h)

            pubs = {
                "odom": publisher("/localization/kinematic_state", T.ODOMETRY),
                "objects": publisher("/perception/object_recognition/objects", T.PREDICTED_OBJECTS),
                "route": publisher("/planning/mission_planning/route", T.ROUTE),
                # a publisher of another version of the type: its samples must be refused by name
                "other": publisher(
                    "/perception/object_recognition/objects", T.PREDICTED_OBJECTS, "RIHS01_" + "ab" * 32
                ),
            }
            time.sleep(1.0)
            start, t0_ns = time.monotonic(), time.time_ns()
            for k in range(int(SECONDS * 20)):
                t = k / 20
                wait = start + t - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                ns = t0_ns + int(round(t * 1e9))
                if k % 20 == 0:
                    pubs["route"].publish(**W.route_fields(ns, route_ids, road))
                pubs["odom"].publish(**W.odometry_fields(ns, t, road))
                if k % 2 == 0:
                    pubs["objects"].publish(**W.objects_fields(ns, t, road))
                if k in (40, 41):
                    pubs["other"].publish(**W.objects_fields(ns, t, road))
        quiet_for(lambda: len(sdk_msgs), 1.0, 15.0)  # the runtime's backlog drained (a loaded machine lags)
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
        tokens = [t for t in tokens if "/tiwm_runtime" in t]
        sdk_sub.close() if hasattr(sdk_sub, "close") else None
        raw_sub.undeclare()
        diag_sub.undeclare()
    done.set()
    rc, out, err = stop(runtime, 20)
    stop(router)
    bus.shutdown()
    runtime_stats = json.loads(stats.read_text()) if stats.is_file() else {}
    checks, vehicle = validator()
    matched, validated = [], [validate(msg, road, t0_ns, checks, vehicle) for msg in sdk_msgs]
    for msg in sdk_msgs:
        ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        pts = can_plans.get((ns // 1000) & 0xFFFFFFFF)
        if pts is None:
            continue
        x, y, yaw = road.ego_at((ns - t0_ns) / 1e9)
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]], axis=1)
        got = np.array([(p.pose.position.x, p.pose.position.y) for p in msg.points])
        matched.append(
            {
                "points": len(got),
                "frame_id": msg.header.frame_id,
                "max_error_m": float(np.abs(got - world).max()) if len(got) == len(world) else 1e9,
            }
        )
    atts = [R.read_attachment(a) for _, a, _ in raw]
    mp = [t for t in tokens if "/MP/" in t and "%planning%scenario_planning%trajectory" in t]
    decoded = 0
    for _, _, payload in raw:
        try:
            T.deserialize(payload, T.TRAJECTORY)
            decoded += 1
        except T.Ros2Error:
            pass
    result.update(
        {
            "runtime": {
                "rc": rc,
                "stderr": err[-3000:],
                "counters": runtime_stats.get("counters", {}),
                "unreconciled": runtime_stats.get("unreconciled"),
                "plan_check": runtime_stats.get("plan_check", {}),
            },
            "sdk_trajectories": len(sdk_msgs),
            "validated": validated,
            "ego_speed_mps": road.ego_speed_mps,
            "can_plans": len(can_plans),
            "matched": matched,
            "raw": {
                "key": raw[0][0] if raw else "",
                "count": len(raw),
                "attachment_lengths": sorted({len(a) for _, a, _ in raw}),
                "sequences_from_one": [a.sequence for a in atts] == list(range(1, len(atts) + 1)),
                "rosbags_decoded": decoded,
                "gid_is_the_token_hash": bool(mp) and all(a.gid == R.gid(mp[0]) for a in atts),
            },
            "tokens": tokens,
            "diagnostics": len(diags),
        }
    )
    (out_dir / "autoware.json").write_text(json.dumps(result))


def validator():
    """The validator's limits, the collision check on over nuPlan's 3 s, and the ego's bicycle and box."""
    import msgspec

    from tiwm.io.bundle.spec import EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M
    from tiwm.safety.limits import load_limits
    from tiwm.safety.plan_check import Vehicle

    limits = load_limits()
    steer = limits.steering
    vehicle = Vehicle(steer.wheelbase_m, steer.angle_max_rad, EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M)
    return msgspec.structs.replace(limits.plan_check, collision_horizon_s=3.0), vehicle


def validate(msg, road: W.Road, t0_ns: int, checks, vehicle) -> dict:
    """One received Trajectory as Autoware's planning validator sees it: in the ego frame of its stamp,
    against the ego's odometry (speed, yaw rate) and the objects published at that stamp."""
    from tiwm.safety.plan_check import EgoMotion, Obstacle, PlanPose, check_plan

    ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    t = (ns - t0_ns) / 1e9
    x, y, yaw = road.ego_at(t)
    c, s = math.cos(yaw), math.sin(yaw)
    world = np.array([(p.pose.position.x - x, p.pose.position.y - y) for p in msg.points])
    ego_frame = np.stack([c * world[:, 0] + s * world[:, 1], -s * world[:, 0] + c * world[:, 1]], axis=1)
    ft = msg.points[0].time_from_start
    dt = ft.sec + ft.nanosec / 1e9
    obstacles = []
    for o in W.objects_fields(ns, t, road)["objects"]:
        k = o.kinematics
        pose, v = k.initial_pose_with_covariance.pose, k.initial_twist_with_covariance.twist.linear.x
        q = pose.orientation
        heading = 2 * math.atan2(q.z, q.w)
        size = o.shape.dimensions
        obstacles.append(
            Obstacle(
                pose.position.x, pose.position.y, heading, size.x, size.y, v * math.cos(heading), v * math.sin(heading)
            )
        )
    failed = check_plan(
        ego_frame,
        dt,
        checks,
        PlanPose(ns, x, y, yaw),
        None,
        vehicle,
        EgoMotion(road.ego_speed_mps, road.yaw_rate()),
        obstacles,
    )
    return {"failed": [str(v) for v in failed], "first_speed_mps": msg.points[0].longitudinal_velocity_mps}


def _lines(proc) -> list[str]:
    """The runtime's stdout so far, without blocking (a reader thread keeps it)."""
    if not hasattr(proc, "_lines"):
        proc._lines = []

        def pump():
            for line in proc.stdout:
                proc._lines.append(line)

        threading.Thread(target=pump, daemon=True).start()
    return proc._lines


if __name__ == "__main__":
    main()
