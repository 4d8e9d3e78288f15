"""Packaging: the namespace layout, and a runtime that never imports torch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, cwd: Path, env: dict | None = None) -> str:
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_runtime_and_io_import_without_torch(tmp_path):
    code = (
        "import sys, tiwm.runtime, tiwm.io, tiwm.io.scene.schema, tiwm.io.scene.raster, tiwm.io.bundle.manifest, "
        "tiwm.world.synthetic, tiwm.io.can.protocol, tiwm.io.zenoh.transport, tiwm.engine, tiwm.safety.gate; "
        "print('torch' in sys.modules)"
    )
    assert _run(code, tmp_path) == "False"


def test_io_is_never_a_top_level_name(tmp_path):
    # From the repository root too, where a folder named io/ sits in the working directory.
    for cwd in (tmp_path, ROOT):
        code = "import io, tiwm.io; print(io.__name__, hasattr(io, 'BytesIO'), tiwm.io.__name__)"
        assert _run(code, cwd) == "io True tiwm.io"


def test_plain_install_layout(tmp_path):
    """`pip install .` (non-editable) puts the four packages under tiwm/."""
    target = tmp_path / "site"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(target),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if res.returncode != 0:
        pytest.fail(res.stderr[-2000:])
    for pkg in ("export", "runtime", "io", "calibration"):
        assert (target / "tiwm" / pkg / "__init__.py").is_file()
    assert not (target / "io").exists()
    env = dict(os.environ, PYTHONPATH=str(target))
    code = "import tiwm.io.bundle.spec as s; print(s.__file__)"
    assert _run(code, tmp_path, env).startswith(str(target))


# What each folder may import of the others, as the README's dependency sentence says.
ARROWS = {
    "errors": set(),
    "io": {"errors"},
    "safety": {"errors"},
    "engine": {"errors"},
    "world": {"errors", "io"},
    "runtime": {"errors", "io", "engine", "safety"},
    "sim": {"errors", "io", "safety", "world"},
    "view": {"errors", "io", "safety"},
    "demo": {"errors", "io"},
    "calibration": {"errors", "io", "world"},
    "export": {"errors", "io", "engine", "world", "calibration"},
    "train": {"errors", "io", "engine", "world", "safety", "export", "sim"},  # sim: the visited states (DAgger)
    "bench": {"errors", "io", "world", "export", "calibration"},
}


def _imported_rooms(folder: Path) -> set[str]:
    import ast

    rooms: set[str] = set()
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            rooms |= {n.split(".")[1] for n in names if n.startswith("tiwm.") and n.count(".") >= 1}
    return rooms - {folder.name}


def test_dependency_arrows_run_one_way():
    """Every folder imports only what ARROWS allows it; nothing imports runtime/ (it runs as a process)."""
    found = {room: _imported_rooms(ROOT / room) for room in ARROWS}
    assert {room: rooms - ARROWS[room] for room, rooms in found.items()} == dict.fromkeys(ARROWS, set())
    assert not any("runtime" in rooms for rooms in found.values())
