"""Which pixels the reconstruction trains on (paper Sec. III-B, "Sampling strategy").

Pixels are flat indices into the (frames, height, width) stack of the kept frames. No ray is
ever drawn inside a robot mask. Modes:
- ``background``: outside the robot masks and outside every pixel that any object's mask
  covers in any frame (stage 1: the background alone);
- ``objects``: inside the object masks (stage 2: the objects alone);
- ``foreground``: half inside the object masks, half over the whole image (the paper's
  foreground sampling; stage 3);
- ``uniform``: over the whole image (the ``no_fg_sampling`` ablation).

With ``frames_per_batch`` > 0 a batch's rays come from that many randomly chosen frames
(each frame's pose then gets a useful share of the batch's gradient), else from any frame.
"""

from __future__ import annotations

import numpy as np

MODES = ("background", "objects", "foreground", "uniform")


class RaySampler:
    def __init__(self, labels: np.ndarray, robot: np.ndarray, object_fraction: float = 0.5, seed: int = 0,
                 frames_per_batch: int = 0):
        """labels: (F, H, W) uint8 object masks (0 = none); robot: (F, H, W) bool robot masks."""
        self.shape = labels.shape
        self.frames_per_batch = frames_per_batch
        self.pixels_per_frame = labels.shape[1] * labels.shape[2]
        free = ~robot.reshape(-1)
        self.object_pixels = np.flatnonzero((labels.reshape(-1) > 0) & free)
        ever = (labels > 0).any(0)
        self.free = free
        self.background_ok = free & ~np.broadcast_to(ever[None], labels.shape).reshape(-1)
        self.object_fraction = object_fraction
        self.rng = np.random.default_rng(seed)
        starts = np.searchsorted(self.object_pixels, np.arange(labels.shape[0] + 1) * self.pixels_per_frame)
        self.object_start, self.object_count = starts[:-1], np.diff(starts)

    def _frames(self, eligible: np.ndarray | None = None) -> np.ndarray | None:
        if self.frames_per_batch <= 0:
            return None
        pool = np.arange(self.shape[0]) if eligible is None else eligible
        return self.rng.choice(pool, size=min(self.frames_per_batch, len(pool)), replace=False)

    def _anywhere(self, ok: np.ndarray, n: int, frames: np.ndarray | None) -> np.ndarray:
        out = np.empty(0, dtype=np.int64)
        total = ok.size
        for _ in range(1000):
            if len(out) >= n:
                break
            m = 2 * (n - len(out)) + 16
            if frames is None:
                cand = self.rng.integers(0, total, size=m)
            else:
                cand = frames[self.rng.integers(0, len(frames), size=m)] * self.pixels_per_frame \
                    + self.rng.integers(0, self.pixels_per_frame, size=m)
            out = np.concatenate([out, cand[ok[cand]]])
        if len(out) < n:
            raise ValueError("the chosen frames have (almost) no pixel that this sampling mode may use")
        return out[:n]

    def draw(self, mode: str, n: int) -> np.ndarray:
        """(n,) flat pixel indices drawn by the rule ``mode``."""
        if mode == "background":
            if not self.background_ok.any():
                raise ValueError("no pixel is free of the robot and object masks: nothing to train the background on")
            return self._anywhere(self.background_ok, n, self._frames())
        if mode == "uniform":
            return self._anywhere(self.free, n, self._frames())
        if mode not in ("objects", "foreground"):
            raise ValueError(f"unknown sampling mode {mode!r}; expected one of {MODES}")
        if len(self.object_pixels) == 0:
            raise ValueError("the object masks are empty: nothing to reconstruct")
        n_obj = n if mode == "objects" else int(round(n * self.object_fraction))
        frames = self._frames(np.flatnonzero(self.object_count > 0))
        if frames is None:
            inside = self.object_pixels[self.rng.integers(0, len(self.object_pixels), size=n_obj)]
        else:
            f = frames[self.rng.integers(0, len(frames), size=n_obj)]
            offset = (self.rng.random(n_obj) * self.object_count[f]).astype(np.int64)
            inside = self.object_pixels[self.object_start[f] + offset]
        return inside if n_obj == n else np.concatenate([inside, self._anywhere(self.free, n - n_obj, frames)])

    def unravel(self, flat: np.ndarray):
        """(frame, v, u) index arrays of flat pixel indices."""
        return np.unravel_index(flat, self.shape)
