"""Scene sequences rasterized by a spec: the one data path for verification, calibration,
evaluation and training. Each frame is drawn in its own ego frame at its capture time
(the token-caching contract), exactly as the runtime draws it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiwm.io.bundle.spec import Spec
from tiwm.io.scene.raster import Rasterizer
from tiwm.world.synthetic import generate


@dataclass
class RasterSequences:
    frames: np.ndarray  # [S, T, C, H, W] float32 in [0, 1], consecutive frames at the history stride
    #                     (tiwm-train's copies hold them as uint8, x255, and convert a batch at a time)
    futures: np.ndarray  # [S, T, P, 2] ego futures of each frame
    valid: np.ndarray  # [S, T] bool: the future is a real continuation
    seeds: list[int]  # one scene seed per sequence
    poses: np.ndarray | None = None  # [S, T, 4] capture time (s) and the ego's world pose (x, y, yaw) per frame

    def windows(self, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every history window of `frames` frames: (bev [W, F, C, H, W], future [W, P, 2], valid [W])."""
        s, t = self.frames.shape[:2]
        idx = [(i, j) for i in range(s) for j in range(frames - 1, t)]
        bev = (
            np.stack([self.frames[i, j - frames + 1 : j + 1] for i, j in idx])
            if idx
            else np.zeros((0, frames, *self.frames.shape[2:]), np.float32)
        )
        fut = (
            np.stack([self.futures[i, j] for i, j in idx])
            if idx
            else np.zeros((0,) + self.futures.shape[2:], np.float32)
        )
        val = np.array([self.valid[i, j] for i, j in idx], bool)
        return bev, fut, val


def synthetic_sequences(spec: Spec, seeds: list[int], length: int, progress=None, **world) -> RasterSequences:
    """Rasterize `length` frames at the spec's history stride for each scene seed."""
    rate = 1.0 / spec.history.stride_s
    frames = np.zeros((len(seeds), length, *spec.raster_shape), np.float32)
    futures = np.zeros((len(seeds), length, spec.trajectory.points, 2), np.float32)
    valid = np.zeros((len(seeds), length), bool)
    poses = np.zeros((len(seeds), length, 4), np.float64)
    rz = Rasterizer(spec)
    for i, seed in enumerate(seeds):
        world_map, samples = generate(seed=seed, count=length, rate_hz=rate, **world)
        rz.set_map(world_map.to_message())
        for j, sample in enumerate(samples):
            rz.rasterize(sample.scene, out=frames[i, j])
            futures[i, j] = sample.future[: spec.trajectory.points]
            valid[i, j] = sample.future_valid
            e = sample.scene.ego
            poses[i, j] = (sample.scene.header.capture_time_ns / 1e9, e.x, e.y, e.yaw)
        if progress is not None:
            progress(1)
    return RasterSequences(frames, futures, valid, list(seeds), poses)
