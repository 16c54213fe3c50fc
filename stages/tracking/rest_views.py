"""What the camera shows of a resting object: a rest's view (its frames' depth averaged, what
it would show, its colour) and the frames picked for it. Units: metres."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class RestView:
    """What the camera shows while an object rests: ``points`` (M, 3), world points that may be
    the object (table and robot removed), and ``visible(points_w, tolerance_m)`` -> (N,) bool,
    which world points (N, 3) its depth image would show (None: every point counts as seen), and
    ``colour_of``, the colour it shows at world points."""

    points: np.ndarray
    visible: Callable[[np.ndarray, float], np.ndarray] | None = None
    # colour_of(points_w) -> (N, 3) in [0, 1], NaN where the view has no colour (None: no colour)
    colour_of: Callable[[np.ndarray], np.ndarray] | None = None


def mean_depth(depths: np.ndarray, hidden: np.ndarray | None = None, min_share: float = 0.5) -> np.ndarray:
    """Per-pixel mean (H, W) of depth images ``depths`` (F, H, W) metres (NaN or 0: no
    measurement), leaving out the pixels ``hidden`` (F, H, W) bool (the robot's); NaN where
    fewer than ``min_share`` of the F frames measured the pixel. A static scene's independent
    per-frame noise falls with the square root of the frames averaged."""
    d = np.asarray(depths, dtype=np.float64).copy()
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    if hidden is not None:
        d[np.asarray(hidden, dtype=bool)] = np.nan
    count = np.isfinite(d).sum(axis=0)
    total = np.nansum(d, axis=0)
    out = np.full(d.shape[1:], np.nan)
    enough = count >= max(1, int(np.ceil(min_share * len(d))))
    out[enough] = total[enough] / count[enough]
    return out


def evenly_spaced(frames: list[int], count: int) -> list[int]:
    """Up to ``count`` of ``frames``, evenly spaced, first and last included (1: the middle one)."""
    if count <= 1:
        return [frames[len(frames) // 2]]
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    return [frames[i] for i in dict.fromkeys(picks.tolist())]


def crop_to_model(view: RestView, model_w: np.ndarray, crop_m: float) -> RestView:
    """``view`` with only its points within ``crop_m`` of the predicted model ``model_w`` (N, 3,
    world): the registration's target."""
    from scipy.spatial import cKDTree

    points = view.points
    if len(points):
        near = cKDTree(model_w).query(points, distance_upper_bound=crop_m)[0] < crop_m
    else:
        near = np.zeros(0, bool)
    return RestView(points[near], view.visible, view.colour_of)
