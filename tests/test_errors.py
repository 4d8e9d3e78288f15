"""One base for foreseeable errors, one boundary per tool: a line and exit code 2, never a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tiwm.errors import EXIT_ERROR, TiwmError, boundary

BIN = __import__("pathlib").Path(sys.executable).parent

FORESEEABLE = [
    "tiwm.runtime.postprocess:InvalidPlan",
    "tiwm.runtime.cli:StartError",
    "tiwm.engine.select:EngineError",
    "tiwm.export.checkpoint:CheckpointError",
    "tiwm.safety.limits:LimitsError",
    "tiwm.calibration.data:CalibrationError",
    "tiwm.io.bundle.spec:SpecError",
    "tiwm.io.bundle.manifest:BundleError",
    "tiwm.io.scene.raster:RasterError",
    "tiwm.io.scene.schema:SceneError",
    "tiwm.io.can.protocol:ProtocolError",
    "tiwm.io.ros2.types:Ros2Error",
    "tiwm.io.recording:RecordingError",
    "tiwm.io.zenoh.transport:TransportError",
]


@pytest.mark.parametrize("where", FORESEEABLE)
def test_every_error_class_has_the_one_base(where):
    import importlib

    module, name = where.split(":")
    assert issubclass(getattr(importlib.import_module(module), name), TiwmError)


def test_the_boundary_turns_a_foreseeable_error_into_one_line(capsys, monkeypatch):
    monkeypatch.delenv("TIWM_DEBUG", raising=False)

    @boundary("tiwm-x")
    def main(argv=None):
        if argv == ["file"]:
            open("/nonexistent/tiwm")
        if argv == ["bug"]:
            raise KeyError("a bug keeps its traceback")
        raise TiwmError("the bundle is wrong")

    assert main([]) == EXIT_ERROR
    assert capsys.readouterr().err == "tiwm-x: error: the bundle is wrong\n"
    assert main(["file"]) == EXIT_ERROR
    assert capsys.readouterr().err.startswith("tiwm-x: error: FileNotFoundError: ")
    with pytest.raises(KeyError):
        main(["bug"])
    monkeypatch.setenv("TIWM_DEBUG", "1")
    with pytest.raises(TiwmError):
        main([])


MISTAKES = {
    "tiwm-export": (["--checkpoint", "/nonexistent.pt"], "does not exist"),
    "tiwm-sim": (["--planners", "nobody"], "unknown planner"),
    "tiwm-canmon": (["-i", "nosuch", "-c", "x"], "nosuch"),
    "tiwm-router": (["--zenoh-config", "/nonexistent.json5"], "does not exist"),
    "tiwm-runtime": (["--model", "/nonexistent", "--zenoh", "tcp/127.0.0.1:1"], "refusing bundle"),
    "tiwm-eval": (["--bundle", "/nonexistent"], "/nonexistent"),
    "tiwm-sign": (["verify", "--pubkey", "/nonexistent.pub", "/nonexistent"], "/nonexistent"),
    "tiwm-scenes": (["--replay", "/nonexistent.mcap", "--zenoh", "tcp/127.0.0.1:1"], "nonexistent"),
    "tiwm-bench": (["--soak-only"], "--soak"),
}


@pytest.mark.parametrize("tool", sorted(MISTAKES))
def test_a_foreseeable_mistake_is_one_line_and_exit_2(tool):
    args, words = MISTAKES[tool]
    res = subprocess.run([str(BIN / tool), *args], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr
    errors = [line for line in res.stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1 and errors[0].startswith(f"{tool}: error: ") and words in errors[0], res.stderr


def test_the_demo_says_why_its_export_failed_without_a_traceback(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the bundle's folder would go")
    res = subprocess.run(
        [str(BIN / "tiwm-demo"), "--model", str(blocker / "bundle")], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert "tiwm-export: error: " in res.stderr  # the export's own reason
    assert f"tiwm-demo: error: the export of {blocker / 'bundle'} failed" in res.stderr
