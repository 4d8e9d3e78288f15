"""The vehicle computer's stand-ins for test_vehicle.py: this machine's own OS booted by a real systemd
in systemd-nspawn (an overlay over /, so the host is never written), and a bundle whose inference hangs.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from tiwm.io.bundle.manifest import MANIFEST, sha256_file, write_manifest

NSPAWN_BOOT_TIMEOUT_S = 240.0


def nspawn_unavailable() -> str | None:
    """Why a systemd-nspawn container cannot boot here, or None."""
    import os

    if os.geteuid() != 0:
        return "needs root (overlay mounts and systemd-nspawn)"
    if not shutil.which("systemd-nspawn"):
        return "systemd-nspawn is not installed (apt-get install systemd-container)"
    if not Path("/lib/systemd/systemd").exists():
        return "no systemd to boot (/lib/systemd/systemd)"
    with open("/proc/filesystems") as f:
        if "overlay" not in f.read():
            return "the kernel has no overlayfs"
    return None


class BootedHost:
    """This machine's root file system under a tmpfs overlay, booted with systemd as PID 1 into
    `unit` (a target of the test's own), with `binds` ((host path, container path), read-only) and
    `out` bound read-write at /run/tiwm-out. Files written with `write()` land in the overlay only."""

    def __init__(self, scratch: Path, binds: list[tuple[Path, str]], out: Path):
        self.scratch, self.binds, self.out = scratch, binds, out
        self.root = scratch / "root"
        self.mounted: list[Path] = []

    def __enter__(self) -> BootedHost:
        self.scratch.mkdir(parents=True, exist_ok=True)
        self._mount(["-t", "tmpfs", "tmpfs"], self.scratch)
        for d in ("upper", "work", "root"):
            (self.scratch / d).mkdir()
        opts = f"lowerdir=/,upperdir={self.scratch}/upper,workdir={self.scratch}/work"
        self._mount(["-t", "overlay", "overlay", "-o", opts], self.root)
        for entry in (self.root / "dev").iterdir():  # nspawn wants an empty /dev to populate
            _remove(entry)
        (self.root / "etc" / "machine-id").unlink(missing_ok=True)  # a fresh one: the journal refuses the host's
        for _, target in self.binds:  # the non-root service user must reach the bound paths
            for parent in Path(target).parents:
                p = self.root / parent.relative_to("/")
                if p.is_dir():
                    p.chmod(p.stat().st_mode | 0o005)
        return self

    def _mount(self, args: list[str], where: Path) -> None:
        where.mkdir(parents=True, exist_ok=True)
        subprocess.run(["mount", *args, str(where)], check=True)
        self.mounted.append(where)

    def write(self, path: str, text: str, mode: int = 0o644) -> None:
        p = self.root / path.lstrip("/")
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        p.chmod(mode)

    def boot(self, unit: str) -> subprocess.CompletedProcess:
        """Boot until the container powers itself off (or the timeout); its console output."""
        args = [
            "systemd-nspawn",
            f"--directory={self.root}",
            "--machine=tiwm-vehicle",
            "--register=no",  # no machined on this host
            "--keep-unit",  # no systemd on the host to make a scope
            "--private-network",  # its own loopback only
            "--quiet",
            f"--bind={self.out}:/run/tiwm-out",
            *[f"--bind-ro={src}:{dst}" for src, dst in self.binds],
            "--boot",
            f"systemd.unit={unit}",
        ]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            out, err = proc.communicate(timeout=NSPAWN_BOOT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _kill_namespace(proc.pid)
            out, err = proc.communicate()
        return subprocess.CompletedProcess(args, proc.returncode, out, err)

    def __exit__(self, *exc) -> None:
        for where in reversed(self.mounted):
            subprocess.run(["umount", "--lazy", str(where)], check=False)


def _kill_namespace(nspawn_pid: int) -> None:
    """The container's init is nspawn's child; killing it kills its whole PID namespace, which killing
    nspawn alone does not (--keep-unit leaves no scope to tear down)."""
    import os
    import signal

    for task in Path(f"/proc/{nspawn_pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            os.kill(int(child), signal.SIGKILL)
    os.kill(nspawn_pid, signal.SIGKILL)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def wedging_bundle(source: Path, out: Path) -> Path:
    """`source` with an encoder that never returns on a real scene: its tokens pass through an ONNX Loop
    whose trip count is 0 for an all-zero raster (the warm-up's) and 2**62 otherwise. The loop hangs
    inside ONNX Runtime, as a deadlocked execution provider would; the manifest is rehashed, so the
    runtime loads it as any bundle."""
    import onnx
    from onnx import TensorProto, helper

    shutil.copytree(source, out)
    path = out / "encoder.onnx"
    model = onnx.load(str(path))
    graph = model.graph
    (tokens,) = [o for o in graph.output if o.name == "tokens"]
    for node in graph.node:
        node.output[:] = ["tokens_raw" if o == "tokens" else o for o in node.output]
    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]), helper.make_node("Identity", ["x_in"], ["x_out"])],
        "spin",
        [
            helper.make_tensor_value_info("i", TensorProto.INT64, []),
            helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_in", TensorProto.FLOAT, None),
        ],
        [
            helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_out", TensorProto.FLOAT, None),
        ],
    )
    graph.initializer.extend(
        [
            helper.make_tensor("wedge_zero", TensorProto.FLOAT, [], [0.0]),
            helper.make_tensor("wedge_trips", TensorProto.INT64, [], [2**62]),
            helper.make_tensor("wedge_true", TensorProto.BOOL, [], [True]),
        ]
    )
    graph.node.extend(
        [
            helper.make_node("ReduceMax", ["bev"], ["wedge_max"], keepdims=0),
            helper.make_node("Greater", ["wedge_max", "wedge_zero"], ["wedge_any"]),
            helper.make_node("Cast", ["wedge_any"], ["wedge_one"], to=TensorProto.INT64),
            helper.make_node("Mul", ["wedge_one", "wedge_trips"], ["wedge_n"]),
            helper.make_node("Loop", ["wedge_n", "wedge_true", "tokens_raw"], ["tokens"], body=body),
        ]
    )
    del graph.output[:]
    graph.output.append(tokens)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["files"]["encoder.onnx"]["sha256"] = sha256_file(path)
    write_manifest(out, manifest)
    return out


if __name__ == "__main__":  # python tests/containers.py SRC OUT: make a wedging bundle by hand
    wedging_bundle(Path(sys.argv[1]), Path(sys.argv[2]))
