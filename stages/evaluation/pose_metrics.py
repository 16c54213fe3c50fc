"""Pose and mask metrics, defined as in the paper's official code (see ``docs/metrics.md``)."""

from __future__ import annotations

import numpy as np

from stages.geometry.transforms import invert, rotation_angle


def relative_pose_errors(T_est: list[np.ndarray], T_gt: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rotation (degrees) and translation (cm) errors of an estimated object track
    against the ground truth, both taken relative to their first frame.

    The estimated object frame is attached to the true object at the first frame, so both
    tracks describe the motion of the same physical frame and the error does not depend on
    where either side put its origin: E_t = T_est(t)^-1 T_gt(t) T_gt(0)^-1 T_est(0).
    """
    anchor = invert(T_gt[0]) @ T_est[0]
    rot, trans = [], []
    for est, gt in zip(T_est, T_gt):
        E = invert(est) @ gt @ anchor
        rot.append(np.degrees(rotation_angle(E[:3, :3])))
        trans.append(np.linalg.norm(E[:3, 3]) * 100.0)
    return np.array(rot), np.array(trans)


def accumulated_iou(pairs) -> float:
    """Intersection over union accumulated over (estimated mask, true mask) pairs (bool arrays)."""
    inter = union = 0
    for est, gt in pairs:
        inter += int((est & gt).sum())
        union += int((est | gt).sum())
    return inter / union if union else 0.0
