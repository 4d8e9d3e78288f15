"""Shared fixtures. Bundles are exported once per session (exporting costs seconds)."""

from __future__ import annotations

import pytest
from helpers import INT8_CALIBRATION, INT8_EVAL_SCENES


@pytest.fixture(scope="session")
def random_fp32_bundle(tmp_path_factory):
    """A random-init fp32 bundle exported through the real CLI."""
    pytest.importorskip("torch")
    from tiwm.export.cli import main

    out = tmp_path_factory.mktemp("bundle") / "tiwm"
    assert main(["--random-init", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def fp32_bundle(tmp_path_factory):
    """The embedded demo model as an fp32 bundle: plausible plans for the system tests.

    (Random weights at the trajectory head's 10 m scale imply impossible speeds, which the
    runtime rightly rejects as invalid plans.)"""
    pytest.importorskip("torch")
    from tiwm.export.cli import main

    out = tmp_path_factory.mktemp("demo") / "tiwm"
    assert main(["--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def int8_bundle(tmp_path_factory):
    """The embedded demo model as an int8 bundle (fp32 reference in ./fp32); (path, stdout)."""
    pytest.importorskip("torch")
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("int8") / "b"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "tiwm.export.cli",
            "--int8",
            "--out",
            str(out),
            "--calibration",
            INT8_CALIBRATION,
            "--eval-scenes",
            str(INT8_EVAL_SCENES),
            "--max-drift-m",
            "1.0",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return out, res.stdout
