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
