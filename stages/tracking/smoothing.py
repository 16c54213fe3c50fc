"""Temporal smoothing of a pose track's motion frames.

The chained steps of ``pose_init`` are noisy where an object moves: the pusher covers much of
a small object, and one frame's flow and ICP see few of its points. The true motion of a pushed
object is smooth over a few frames at the camera's rate, so each moving frame's pose is
replaced by the Savitzky-Golay average of the poses of the kept frames around it (the
weights of a local polynomial fit, degree 2 by default, which follows a push's acceleration):
positions by their weighted mean, rotations by the normalised weighted mean of their unit
quaternions (signs aligned to the frame's own), a close approximation of the rotation
average for the few degrees a window spans.
Rest frames (runs of at least ``min_rest_frames`` kept frames at one pose, registered by
``stages.tracking.rest_registration``) are left as they are; they take part in the averages of the
moving frames next to them.

Units: metres; transforms (4, 4) T_world_object.
"""

from __future__ import annotations

import numpy as np

from stages.geometry.transforms import matrix_to_quat, quat_to_matrix
from stages.tracking.rest_registration import rest_segments


def average_pose(T: np.ndarray, reference: int = 0, weights: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) weighted average of poses T (N, 4, 4): the weighted mean position, rotation = the
    normalised weighted mean of the unit quaternions, each sign-aligned with that of
    ``T[reference]``. ``weights`` (N,) summing to 1 (None: equal); they may be negative
    (Savitzky-Golay's), which is sound for rotations a few degrees apart."""
    w = np.full(len(T), 1.0 / len(T)) if weights is None else np.asarray(weights, dtype=np.float64)
    q = np.array([matrix_to_quat(R) for R in T[:, :3, :3]])
    q = np.where((q @ q[reference] < 0)[:, None], -q, q)
    m = w @ q
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(m / np.linalg.norm(m))
    out[:3, 3] = w @ T[:, :3, 3]
    return out


def smooth_motion_frames(track: np.ndarray, kept: list[int], half_window: int, min_rest_frames: int,
                         order: int = 2) -> np.ndarray:
    """``track`` (n, 4, 4) with each moving kept frame's pose replaced by the Savitzky-Golay
    average (``average_pose`` with the weights of a polynomial fit of degree ``order``,
    ``scipy.signal.savgol_coeffs``) of the 2 ``half_window`` + 1 kept frames centred on it.
    Degree 2 follows a push's acceleration and deceleration, where a plain mean (degree 0 or
    1) lags; it needs ``half_window`` >= 2 to smooth at all. Rest frames, frames outside
    ``kept`` and moving frames within ``half_window`` of either end of ``kept`` are
    unchanged. The averages use the input poses, so the result does not depend on the order
    frames are visited. ``half_window`` 0 returns the track as it is."""
    from scipy.signal import savgol_coeffs

    out = np.array(track, dtype=np.float64, copy=True)
    if half_window <= 0 or len(kept) < 2 * half_window + 1:
        return out
    weights = savgol_coeffs(2 * half_window + 1, min(order, 2 * half_window), use="dot")
    resting = {t for seg in rest_segments(out, kept, min_rest_frames) for t in seg}
    source = np.asarray(track, dtype=np.float64)
    for i in range(half_window, len(kept) - half_window):
        t = kept[i]
        if t in resting:
            continue
        window = kept[i - half_window:i + half_window + 1]
        out[t] = average_pose(source[window], reference=half_window, weights=weights)
    return out
