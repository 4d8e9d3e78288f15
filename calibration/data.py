"""Calibration and held-out evaluation data for int8, from real scene sequences.

Sources: `synthetic:N` (N scene seeds, rasterized by the bundle's spec) or a recording made
with tiwm-record. Never uniform noise. Both follow onnxruntime's CalibrationDataReader
protocol: the encoder is calibrated on rasters, the planner on token windows produced by
the fp32 encoder from consecutive frames. Calibration and evaluation never share a scene:
synthetic sets use disjoint seed ranges, recordings are split in time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from onnxruntime.quantization import CalibrationDataReader

from tiwm.errors import TiwmError
from tiwm.io.bundle.spec import Spec
from tiwm.io.recording import RecordingError, read_recording
from tiwm.io.scene.raster import Rasterizer
from tiwm.io.scene.schema import SceneError, decode_map, decode_scene
from tiwm.world.dataset import synthetic_sequences

CALIBRATION_SEEDS_FROM = 3_000_000
EVALUATION_SEEDS_FROM = 4_000_000
SEQUENCE_FRAMES = 8  # frames at the history stride per synthetic sequence
RECORDING_CALIBRATION_SHARE = 0.7


class CalibrationError(TiwmError, ValueError):
    pass


@dataclass
class FrameSet:
    """Rasters [K, C, H, W] and the planner's history windows as indices [W, F] into them."""

    rasters: np.ndarray
    windows: np.ndarray
    scenes: list = field(default_factory=list)  # scene ids (seed or recording seq), for the split record


def _synthetic(spec: Spec, first_seed: int, count: int, progress=None) -> FrameSet:
    seqs = synthetic_sequences(spec, list(range(first_seed, first_seed + count)), SEQUENCE_FRAMES, progress)
    f = spec.history.frames
    rasters = seqs.frames.reshape(-1, *spec.raster_shape)
    windows = np.array(
        [
            [s * SEQUENCE_FRAMES + j - f + 1 + k for k in range(f)]
            for s in range(count)
            for j in range(f - 1, SEQUENCE_FRAMES)
        ],
        np.int64,
    )
    return FrameSet(rasters, windows, list(seqs.seeds))


def _strided_windows(times_ns: np.ndarray, spec: Spec) -> np.ndarray:
    """Windows t, t-stride, ... matched within tolerance, as the runtime's ring does."""
    f, stride, tol = spec.history.frames, int(spec.history.stride_s * 1e9), int(spec.history.tolerance_s * 1e9)
    out = []
    for t in times_ns:
        idx = []
        for k in range(f - 1, -1, -1):
            j = int(np.argmin(np.abs(times_ns - (t - k * stride))))
            if abs(int(times_ns[j]) - (t - k * stride)) > tol:
                break
            idx.append(j)
        if len(idx) == f:
            out.append(idx)
    return np.array(out, np.int64).reshape(-1, f)


def _recording(spec: Spec, path: Path) -> tuple[FrameSet, FrameSet, dict]:
    try:
        _, records = read_recording(path)
        maps = {}
        scenes = []
        for r in records:
            if r.kind == "map":
                m = decode_map(r.payload)
                maps[(m.map_id, m.map_version)] = m
            else:
                scenes.append(decode_scene(r.payload))
    except (RecordingError, SceneError) as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from None
    if len(scenes) < 2 * spec.history.frames:
        raise CalibrationError(
            f"calibration file {path} holds {len(scenes)} scenes; at least {2 * spec.history.frames} are needed"
        )
    rz = Rasterizer(spec)
    rasters = np.zeros((len(scenes), *spec.raster_shape), np.float32)
    for i, s in enumerate(scenes):
        key = (s.header.map_id, s.header.map_version)
        if key not in maps:
            raise CalibrationError(
                f"calibration file {path}: scene {s.header.seq} needs map {key[0]} v{key[1]}, which the recording lacks"
            )
        rz.set_map(maps[key])
        rz.rasterize(s, out=rasters[i])
    cut = int(len(scenes) * RECORDING_CALIBRATION_SHARE)
    times = np.array([s.header.capture_time_ns for s in scenes], np.int64)
    sets = []
    for lo, hi in ((0, cut), (cut, len(scenes))):
        w = _strided_windows(times[lo:hi], spec)
        sets.append(FrameSet(rasters[lo:hi], w, [s.header.seq for s in scenes[lo:hi]]))
    if len(sets[1].windows) == 0 or len(sets[0].windows) == 0:
        raise CalibrationError(
            f"calibration file {path}: too short for {spec.history.frames}-frame histories "
            f"at {spec.history.stride_s} s on both sides of the split"
        )
    split = {
        "source": f"recording {path.name}",
        "calibration_scenes": f"seq {sets[0].scenes[0]}..{sets[0].scenes[-1]}",
        "evaluation_scenes": f"seq {sets[1].scenes[0]}..{sets[1].scenes[-1]}",
        "rule": f"first {RECORDING_CALIBRATION_SHARE:.0%} of the recording calibrates, the rest evaluates",
    }
    return sets[0], sets[1], split


def load_sets(spec: Spec, source: str, evaluation: int = 12, progress=None) -> tuple[FrameSet, FrameSet, dict]:
    """(calibration, evaluation, split record) for `synthetic:N` or a recording path."""
    if source.startswith("synthetic:"):
        try:
            n = int(source.split(":", 1)[1])
        except ValueError:
            raise CalibrationError(f"--calibration {source!r}: expected synthetic:N") from None
        if n < 1:
            raise CalibrationError("--calibration synthetic:N needs N >= 1")
        cal = _synthetic(spec, CALIBRATION_SEEDS_FROM, n, progress)
        ev = _synthetic(spec, EVALUATION_SEEDS_FROM, evaluation, progress)
        split = {
            "source": "synthetic scenes",
            "calibration_scenes": f"seeds {cal.scenes[0]}..{cal.scenes[-1]}",
            "evaluation_scenes": f"seeds {ev.scenes[0]}..{ev.scenes[-1]}",
            "frames_per_scene": SEQUENCE_FRAMES,
            "rule": "disjoint seed ranges",
        }
        return cal, ev, split
    path = Path(source)
    if not path.is_file():
        raise CalibrationError(f"--calibration {source!r}: no such file (or use synthetic:N)")
    return _recording(spec, path)


class RasterReader(CalibrationDataReader):
    """The encoder's calibration inputs: one raster per call."""

    def __init__(self, rasters: np.ndarray, progress=None):
        self.rasters, self.i, self.progress = rasters, 0, progress

    def get_next(self):
        if self.i >= len(self.rasters):
            return None
        self.i += 1
        if self.progress:
            self.progress(1)
        return {"bev": self.rasters[self.i - 1 : self.i]}

    def rewind(self):
        self.i = 0


class TokenReader(CalibrationDataReader):
    """The planner's calibration inputs: token windows from the fp32 encoder."""

    def __init__(self, tokens: np.ndarray, windows: np.ndarray, progress=None):
        self.tokens, self.windows, self.i, self.progress = tokens, windows, 0, progress

    def get_next(self):
        if self.i >= len(self.windows):
            return None
        w = self.windows[self.i]
        self.i += 1
        if self.progress:
            self.progress(1)
        return {"tokens": self.tokens[w][None]}

    def rewind(self):
        self.i = 0
