"""Shared fixtures. Bundles are exported once per session (exporting costs seconds)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def fp32_bundle(tmp_path_factory):
    """A random-init fp32 bundle exported through the real CLI."""
    pytest.importorskip("torch")
    from tiwm.export.cli import main

    out = tmp_path_factory.mktemp("bundle") / "tiwm"
    assert main(["--random-init", "--out", str(out)]) == 0
    return out
