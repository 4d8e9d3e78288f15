"""On a vehicle computer: systemd's notifications (a fake NOTIFY_SOCKET in-process, and a real systemd
in systemd-nspawn restarting a runtime whose loop hangs), --realtime as a non-root user, SocketCAN in
a software-emulated VM (vcan0, candump, tiwm-canmon), and aarch64 under emulation."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tiwm.io.host.supervisor import Supervisor

HERE = Path(__file__).parent
ROOT = HERE.parent


# --- systemd's notifications, a fake NOTIFY_SOCKET ---------------------------------------------------------
class NotifySocket:
    """What systemd listens on: a datagram socket; every message it got, with its arrival time."""

    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.path = path
        self.messages: list[tuple[float, str]] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._done.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, what: str) -> list[float]:
        return [t for t, m in self.messages if what in m.split("\n")]

    def close(self) -> None:
        self._done.set()
        self._thread.join(1.0)
        self.sock.close()


def _environ(monkeypatch, **values) -> None:
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(k, raising=False)
    for k, v in values.items():
        monkeypatch.setenv(k, v)


ARCH_DRIFT_M = 0.25  # the most an aarch64 plan may differ from x86's for the same int8 bundle and scene


def test_the_supervisor_speaks_sd_notify_and_is_silent_without_systemd(tmp_path, monkeypatch):
    listener = NotifySocket(tmp_path / "notify")
    _environ(monkeypatch, NOTIFY_SOCKET=str(listener.path), WATCHDOG_USEC="400000", WATCHDOG_PID=str(os.getpid()))
    sup = Supervisor()
    assert sup.interval_s == 0.2  # half of WatchdogSec
    sup.ready("warm")
    for k in range(5):
        sup.beat(100.0 + k * 0.1)  # due every 0.2 s: at 100.0, 100.2, 100.4
    sup.stopping()
    time.sleep(0.2)
    listener.close()
    assert [m for _, m in listener.messages] == ["READY=1\nSTATUS=warm", *["WATCHDOG=1"] * 3, "STOPPING=1"]
    _environ(monkeypatch, WATCHDOG_USEC="400000")
    assert Supervisor().interval_s is None  # no NOTIFY_SOCKET: not supervised
    _environ(monkeypatch, NOTIFY_SOCKET=str(tmp_path / "x"), WATCHDOG_USEC="400000", WATCHDOG_PID="1")
    assert Supervisor().interval_s is None  # the watchdog is another process's


def test_the_loop_feeds_the_watchdog_and_stops_when_a_tick_hangs(tmp_path, monkeypatch):
    """The real loop with a model whose encoder hangs on the 8th frame: READY after warm-up, beats at
    half the interval while it serves, none while the tick hangs, and the beats come back (and STOPPING)
    when it returns."""
    from test_loop import FakeMaps, FakePublish, FakeSender, _straight

    from tiwm.io.can.protocol import Heartbeat, Protocol
    from tiwm.io.scene.schema import encode
    from tiwm.io.zenoh.transport import SourceQueues
    from tiwm.runtime.loop import Runtime, RuntimeConfig
    from tiwm.world.synthetic import iter_scenes

    release, hung = threading.Event(), threading.Event()
    hung_at = []

    class HangingModel:
        from tiwm.io.bundle.spec import preset

        spec, name, precision = preset("tiwm"), "cpu", "FP32"
        bundle = type("B", (), {"short_hash": "0badcafe"})()

        def __init__(self):
            self.frames = 0

        def encode(self, bev):
            self.frames += 1
            if self.frames == 8:
                hung_at.append(time.monotonic())
                hung.set()
                release.wait(30)  # an inference that does not come back until released
            return np.zeros((16, 256), np.float32)

        def plan(self, tokens):
            return _straight(5.0)

        export_tick_ms = None

        def warm_up(self, runs, stop=None, idle_s=0.0):
            return []  # no tick timed: the budget is the one given

        def describe(self):
            return "hanging model"

    listener = NotifySocket(tmp_path / "notify")
    _environ(monkeypatch, NOTIFY_SOCKET=str(listener.path), WATCHDOG_USEC="200000")
    world, gen = iter_scenes(seed=2, rate_hz=10, base_time_ns=time.time_ns())
    scenes = SourceQueues(64)
    rt = Runtime(
        HangingModel(),
        FakeSender(),
        Protocol(False),
        RuntimeConfig(vehicle="ego", budget_ms=1e6, freeze_gc=False, max_scene_age_s=None),
        scenes=scenes,
        publish=FakePublish(),
        maps=FakeMaps(world),
        heartbeat=Heartbeat(),
        supervisor=Supervisor(),
        log=lambda m: None,
    )
    stop = threading.Event()
    loop = threading.Thread(target=rt.run, args=(stop,), daemon=True)
    loop.start()
    for _ in range(7):
        scenes.put(encode(next(gen)), "A")
        time.sleep(0.1)
    time.sleep(0.5)
    scenes.put(encode(next(gen)), "A")  # the 8th frame: the tick hangs
    assert hung.wait(10), "the 8th frame never reached the encoder"
    time.sleep(1.5)
    released_at = time.monotonic()
    release.set()
    time.sleep(0.6)
    stop.set()
    loop.join(5)
    rt.close()
    time.sleep(0.2)
    listener.close()
    ready, beats, stopping = listener.times("READY=1"), listener.times("WATCHDOG=1"), listener.times("STOPPING=1")
    wedged_at = hung_at[0]
    assert len(ready) == 1 and ready[0] < wedged_at and len(stopping) == 1
    serving = [t for t in beats if ready[0] <= t < wedged_at]
    assert len(serving) >= 8 and max(np.diff(serving)) < 0.35  # every 0.1 s nominally, a loaded machine allowed
    assert not [t for t in beats if wedged_at < t < released_at]  # none while the tick hangs
    assert [t for t in beats if t >= released_at]  # back when it returns


# --- --realtime as a non-root user -------------------------------------------------------------------------
@pytest.mark.system
@pytest.mark.parametrize("caps", [False, True])
def test_realtime_as_a_non_root_user_with_and_without_cap_sys_nice(caps):
    """tiwm.io.host.process.realtime, the runtime's --realtime, run as `nobody` by setpriv (with the
    system's Python: the project's lives under /root), with and without CAP_SYS_NICE ambient."""
    if os.geteuid() != 0 or not shutil.which("setpriv") or not Path("/usr/bin/python3").exists():
        pytest.skip("needs root, setpriv and /usr/bin/python3")
    code = (
        "import importlib.util as u, os; s = u.spec_from_file_location('p', os.environ['PROCESS_PY']); "
        "m = u.module_from_spec(s); s.loader.exec_module(m); print(m.realtime(10, [0])); "
        "print(os.sched_getscheduler(0) == os.SCHED_FIFO)"
    )
    priv = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups"]
    if caps:
        priv += ["--inh-caps=+sys_nice", "--ambient-caps=+sys_nice"]
    res = subprocess.run(
        [*priv, "/usr/bin/python3", "-c", code],
        capture_output=True,
        text=True,
        timeout=30,
        env={"PROCESS_PY": str(ROOT / "io" / "host" / "process.py"), "PATH": "/usr/bin:/bin"},
    )
    assert res.returncode == 0, res.stderr
    said, fifo = res.stdout.strip().splitlines()
    if caps:
        assert said == "pinned to CPUs [0], SCHED_FIFO priority 10" and fifo == "True"
    else:
        assert said.startswith("real-time scheduling not applied (Operation not permitted)") and fifo == "False"


# --- a real systemd restarts a runtime whose loop hangs ----------------------------------------------------
CHECK_TARGET = """[Unit]
Description=tiwm test: the runtime under the shipped unit, and the probe
Requires=basic.target tiwm-router.service tiwm-runtime.service tiwm-probe.service
After=basic.target
"""
ROUTER_UNIT = """[Unit]
Before=tiwm-runtime.service
[Service]
ExecStart={venv}/bin/tiwm-router --listen tcp/127.0.0.1:7447
"""
PROBE_UNIT = """[Unit]
After=tiwm-runtime.service
[Service]
Type=oneshot
ExecStart=/bin/bash /usr/local/bin/tiwm-probe
"""
# The probe: the runtime served idle for 3x WatchdogSec, a clean stop and start, then scenes, which make
# the wedged encoder hang the loop; systemd's own view (systemctl show) at each step, then the journal.
PROBE = """set -u
OUT=/run/tiwm-out
finish() { journalctl -b --no-pager -o short-monotonic > "$OUT/journal.txt"; touch "$OUT/done"
           systemctl poweroff -ff; }
trap finish EXIT
show() { systemctl show tiwm-runtime -p ActiveState -p SubState -p Result -p NRestarts -p StatusText \\
         -p ExecMainStatus -p WatchdogUSec -p MainPID > "$OUT/$1.txt"; }
active() { [ "$(systemctl show -P ActiveState tiwm-runtime)" = active ]; }
restarted() { [ "$(systemctl show -P NRestarts tiwm-runtime)" -ge 1 ] && active; }
wait_until() { local end=$((SECONDS + $2)); until "$1"; do [ $SECONDS -lt $end ] || return 1; sleep 0.1; done; }
wait_until active 90 || exit 1; show ready
sleep 6; show idle
systemctl stop tiwm-runtime; show stopped
systemctl start tiwm-runtime; show started
{venv}/bin/tiwm-scenes --zenoh tcp/127.0.0.1:7447 --rate 10 --count 100 --quiet &
wait_until restarted 90; show restarted
"""
RUNTIME_ENV = """TIWM_MODEL=/opt/tiwm/bundle
TIWM_ZENOH=tcp/127.0.0.1:7447
TIWM_CAN=-i virtual -c vcan0
TIWM_ARGS=--engine cpu --realtime 10 --cpus 0
"""
# What only this test changes: the test's Python lives under /root (ProtectHome would hide it), its
# checkout and venv may live under /tmp (PrivateTmp would hide them: a CI clone), and a hung process's
# core is not wanted.
RUNTIME_DROPIN = """[Service]
ProtectHome=no
PrivateTmp=no
LimitCORE=0
"""


def _shown(path: Path) -> dict[str, str]:
    return dict(line.split("=", 1) for line in path.read_text().splitlines() if "=" in line)


@pytest.mark.system
def test_systemd_restarts_a_runtime_whose_loop_hangs_and_not_one_that_idles(fp32_bundle, tmp_path):
    """deploy/systemd/tiwm-runtime.service, unchanged but for the drop-in above, under systemd 252 as PID 1
    in systemd-nspawn: READY after warm-up, alive through 3x WatchdogSec with no scenes (the idle loop
    beats), a clean stop, and then a restart by the watchdog once a scene makes the loop hang."""
    from containers import BootedHost, nspawn_unavailable, wedging_bundle

    if reason := nspawn_unavailable():
        pytest.skip(reason)

    bundle = wedging_bundle(fp32_bundle, tmp_path / "wedging")
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o777)
    venv = Path(sys.prefix)
    binds = [
        (ROOT, str(ROOT)),
        (venv, str(venv)),  # its scripts' #! lines name it
        (venv, "/opt/tiwm/venv"),  # where the shipped unit's ExecStart looks
        (Path(sys.base_prefix), sys.base_prefix),  # the venv's Python
        (bundle, "/opt/tiwm/bundle"),
    ]
    with BootedHost(tmp_path / "overlay", binds, out) as host:
        units = "/etc/systemd/system"
        host.write(f"{units}/tiwm-runtime.service", (ROOT / "deploy" / "systemd" / "tiwm-runtime.service").read_text())
        host.write(f"{units}/tiwm-runtime.service.d/test.conf", RUNTIME_DROPIN)
        host.write("/etc/sysusers.d/tiwm.conf", (ROOT / "deploy" / "systemd" / "tiwm.sysusers.conf").read_text())
        host.write("/etc/tiwm/runtime.env", RUNTIME_ENV)
        host.write(f"{units}/tiwm-router.service", ROUTER_UNIT.replace("{venv}", str(venv)))
        host.write(f"{units}/tiwm-probe.service", PROBE_UNIT)
        host.write(f"{units}/tiwm-check.target", CHECK_TARGET)
        host.write("/usr/local/bin/tiwm-probe", PROBE.replace("{venv}", str(venv)), 0o755)
        console = host.boot("tiwm-check.target")
    assert (out / "done").exists(), console.stdout[-3000:] + console.stderr[-3000:]
    journal = (out / "journal.txt").read_text()
    ready, idle, stopped = (_shown(out / f"{s}.txt") for s in ("ready", "idle", "stopped"))
    started, restarted = _shown(out / "started.txt"), _shown(out / "restarted.txt")
    assert ready["ActiveState"] == "active" and ready["WatchdogUSec"] == "2s", (ready, journal[-4000:])
    assert ready["StatusText"].startswith("warm: "), ready  # READY=1 came with its STATUS= line
    assert idle["ActiveState"] == "active" and idle["NRestarts"] == "0" and idle["MainPID"] == ready["MainPID"]
    assert stopped["ActiveState"] == "inactive" and stopped["Result"] == "success" and stopped["ExecMainStatus"] == "0"
    assert started["ActiveState"] == "active" and started["NRestarts"] == "0"
    assert int(restarted["NRestarts"]) >= 1 and restarted["MainPID"] != started["MainPID"], restarted
    assert "tiwm-runtime.service: Watchdog timeout (limit 2s)!" in journal, journal[-4000:]
    assert "tiwm-runtime.service: Failed with result 'watchdog'." in journal
    assert "pinned to CPUs [0], SCHED_FIFO priority 10" in journal  # User=tiwm, CAP_SYS_NICE ambient


# --- SocketCAN in a software-emulated VM ------------------------------------------------------------------
VM_TIMEOUT_S = 1200


def _vm_unavailable() -> str | None:
    """Why the SocketCAN VM cannot boot here, or None (scripts/setup-vehicle installs what it needs)."""
    kernels = sorted(Path("/boot").glob("vmlinuz-*"))
    if not (Path(sys.prefix) / "bin" / "vng").exists():
        return "virtme-ng is not installed (scripts/setup-vehicle)"
    if not shutil.which("qemu-system-x86_64") or not shutil.which("candump"):
        return "qemu-system-x86 or can-utils is not installed (scripts/setup-vehicle)"
    if not kernels:
        return "no kernel image in /boot (apt-get install linux-image-amd64)"
    release = kernels[-1].name.removeprefix("vmlinuz-")
    if not list(Path(f"/lib/modules/{release}").rglob("vcan.ko*")):
        return f"kernel {release} has no vcan module"
    return None


def _capture(path: Path, fd: bool) -> list:
    """A candump -L capture, frame by frame: each decodes with cantools against the DBC (strict), FD frames
    only in the FD set, every E2E check and counter passes (MaxDeltaCounter 1), plans arrive whole."""
    import can
    import cantools

    from tiwm.io.can.protocol import dbc_path
    from tiwm.io.can.receiver import PlanReceiver

    db = cantools.database.load_file(str(dbc_path()), strict=True)
    rx = PlanReceiver(fd, max_delta_counter=1)
    plans, frames = [], 0
    for msg in can.CanutilsLogReader(str(path)):
        frames += 1
        assert msg.is_fd == fd, msg
        db.decode_message(msg.arbitration_id, bytes(msg.data))  # raises on an unknown id or a wrong length
        plans += [v for kind, v in rx.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp) if kind == "plan"]
    assert frames > 100 and rx.errors == {} and rx.lost_frames == 0, (frames, rx.errors, rx.lost_frames)
    return plans


@pytest.mark.vm
@pytest.mark.system
def test_socketcan_in_a_vm_carries_whole_plans_classic_and_fd(int8_bundle, tmp_path):
    """A VM (virtme-ng, QEMU without KVM) boots this machine's kernel with the host's files: vcan0 at
    MTU 72, then tiwm-runtime -i socketcan -c vcan0, classic and --fd, with a recorded scene stream;
    candump -L's capture checked frame by frame here, and tiwm-canmon -i socketcan saw the same plans."""
    if reason := _vm_unavailable():
        pytest.skip(reason)
    bundle, _ = int8_bundle
    out = tmp_path / "vm"
    # the guest's /tmp is its own; the shared directory is not (the fp32 reference stays behind)
    shutil.copytree(bundle, out / "bundle", ignore=shutil.ignore_patterns("fp32"))
    kernel = sorted(Path("/boot").glob("vmlinuz-*"))[-1]
    driver = f"cd {ROOT} && {sys.executable} tests/drivers/socketcan_driver.py {out / 'bundle'} {out}"
    res = subprocess.run(
        [str(Path(sys.prefix) / "bin" / "vng"), "--run", str(kernel), "--disable-kvm", "--cpus", "2", "--memory", "2G"]
        + ["--rwdir", str(out), "--exec", driver],
        capture_output=True,
        text=True,
        timeout=VM_TIMEOUT_S,
        env=dict(os.environ, PATH=f"{Path(sys.prefix) / 'bin'}:{os.environ['PATH']}"),
    )
    assert (out / "socketcan.json").exists(), res.stdout[-3000:] + res.stderr[-3000:]
    result = json.loads((out / "socketcan.json").read_text())
    assert "mtu 72" in result["link"] and "link/can" in result["link"]
    for name, fd in (("classic", False), ("fd", True)):
        run = result[name]
        assert run["rc"] == 0, run["stderr"]
        assert f"CAN socketcan {'FD' if fd else 'classic'}" in run["stdout"]
        plans = _capture(out / f"{name}.candump", fd)
        assert len(plans) >= 3, (name, run["stdout"])  # the emulated CPU makes a plan in seconds
        assert all(p.status == "OK" and np.isfinite(p.points).all() for p in plans)
        events = [json.loads(line) for line in (out / f"{name}.canmon.jsonl").read_text().splitlines()]
        monitored = [e for e in events if e.get("event") == "plan"]
        assert [e["plan_seq"] for e in monitored] == [p.plan_seq for p in plans], name
        for e, p in zip(monitored, plans):
            assert np.allclose(e["points"], p.points, atol=0.01)


# --- aarch64 under emulation -----------------------------------------------------------------------------
AARCH64_TIMEOUT_S = 1200


@pytest.mark.emulation
@pytest.mark.system
def test_aarch64_installs_picks_the_cpu_ep_and_packs_the_same_frames_as_x86(int8_bundle, tmp_path):
    """In the arm64 root scripts/aarch64-install made (pip install of this clone's wheel, autosar-e2e built
    from its sdist): the runtime imports, --engine auto picks the CPU EP (OpenVINO's EP is x86-64 only),
    the int8 bundle loads and plans from a recorded scene; x86's plan packs to the same CAN frames there,
    E2E CRCs and all, and the ARM plan is x86's CPU-EP plan within int8 kernels' differences."""
    root = os.environ.get("TIWM_ARM64_ROOT", "")
    if not root or not (Path(root) / "opt" / "tiwm" / "venv" / "bin" / "python").exists():
        pytest.skip("no arm64 root with the project installed (scripts/setup-vehicle makes one; TIWM_ARM64_ROOT)")
    sys.path.insert(0, str(HERE / "drivers"))
    from socketcan_driver import make_recording

    bundle, _ = int8_bundle
    work = Path(root) / "tmp" / f"smoke-{os.getpid()}"  # inside the root, so the chroot sees it
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        shutil.copytree(bundle, work / "bundle", ignore=shutil.ignore_patterns("fp32"))
        shutil.copy(HERE / "drivers" / "aarch64_smoke.py", work)
        make_recording(work / "rec.mcap")
        smoke = [sys.executable, str(HERE / "drivers" / "aarch64_smoke.py"), str(work / "bundle")]
        subprocess.run(
            [*smoke, str(work / "rec.mcap"), str(work / "x86.json"), "--engine", "cpu"], check=True, timeout=300
        )
        inside = f"/tmp/{work.name}"
        res = subprocess.run(
            [str(ROOT / "scripts" / "aarch64-run"), root, "/opt/tiwm/venv/bin/python", f"{inside}/aarch64_smoke.py"]
            + [f"{inside}/bundle", f"{inside}/rec.mcap", f"{inside}/arm.json", "--reference", f"{inside}/x86.json"],
            capture_output=True,
            text=True,
            timeout=AARCH64_TIMEOUT_S,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        x86, arm = (json.loads((work / f"{n}.json").read_text()) for n in ("x86", "arm"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    assert x86["machine"] == "x86_64" and arm["machine"] == "aarch64"
    assert arm["auto_engine"] == "cpu" and arm["engine"] == "cpu", arm["auto_reason"]
    assert arm["reference_frames"] == x86["frames"]  # the packer and autosar-e2e's CRCs agree bit for bit
    assert arm["scene_seq"] == x86["scene_seq"]
    drift = np.abs(np.array(arm["points"]) - np.array(x86["points"])).max()
    # ONNX Runtime's int8 kernels differ per ISA: 0.024 m measured against an x86 with VNNI, 0.104 m against
    # one with AVX2 only (16-bit intermediates); a wrong graph or wrong weights are metres off
    assert drift < ARCH_DRIFT_M, drift
    print(
        f"aarch64: imports {arm['imported_s']:.0f} s, loaded {arm['loaded_s']:.0f} s, total {arm['total_s']:.0f} s; "
        f"x86 total {x86['total_s']:.1f} s; plan drift {drift:.3f} m"
    )
