"""Per-frame pose errors of an object track against the ground truth, their summaries, and the
frames they are summarised over (in view, moving). Definitions: ``docs/metrics.md``.

Errors are relative to the first kept frame (``pose_metrics.relative_pose_errors``): rotation
in degrees, translation in centimetres, one per kept frame.
"""

from __future__ import annotations

import numpy as np


def per_frame_pose_errors(track, gt_poses, name: str, kept):
    """Rotation (degrees) and translation (cm) errors, (len(kept),) each, of ``track``
    ({frame: T_world_object (4, 4)} or (n, 4, 4)) against the true poses of the object called
    ``name`` (``gt_poses[t]["T_world_object"][name]``, as ``poses.json`` of ``poke``'s ground
    truth holds them) over the ``kept`` frames."""
    from stages.evaluation.pose_metrics import relative_pose_errors

    return relative_pose_errors([np.asarray(track[t]) for t in kept],
                                [np.array(gt_poses[t]["T_world_object"][name]) for t in kept])


def pose_error_summary(rot, trans, in_view=None, moving=None) -> dict:
    """Mean and max of per-frame rotation (deg) and translation (cm) errors (F,) each; with
    ``in_view`` (F,) bool, the same over those frames too (``*_in_view``, None where there is
    none) and their count (``in_view_frames``); with ``moving`` (F,) bool, the same over those
    frames (``*_moving``) and over the others (``*_rest``), and their count (``moving_frames``)."""
    out = {"rot_mean_deg": round(float(rot.mean()), 3), "rot_max_deg": round(float(rot.max()), 3),
           "trans_mean_cm": round(float(trans.mean()), 3), "trans_max_cm": round(float(trans.max()), 3)}
    none = dict.fromkeys(out)  # a subset without frames
    if in_view is not None:
        sel = np.asarray(in_view, dtype=bool)
        seen = pose_error_summary(rot[sel], trans[sel]) if sel.any() else none
        out.update({f"{key}_in_view": v for key, v in seen.items()})
        out["in_view_frames"] = int(sel.sum())
    if moving is not None:
        sel = np.asarray(moving, dtype=bool)
        for suffix, part in (("moving", sel), ("rest", ~sel)):
            summary = pose_error_summary(rot[part], trans[part]) if part.any() else none
            out.update({f"{key}_{suffix}": v for key, v in summary.items()})
        out["moving_frames"] = int(sel.sum())
    return out


def moving_frames(T_true, rotation_deg: float, translation_m: float):
    """Which of the frames (F,) of a true track ``T_true`` (F, 4, 4, T_world_object, kept
    frames in time order) the object moves in: its pose differs from the previous or the next
    frame's by more than ``rotation_deg`` or ``translation_m`` (the shift of the object frame's
    origin) -> (F,) bool."""
    from stages.geometry.transforms import invert, rotation_angle

    T = np.asarray(T_true, dtype=np.float64)
    step = np.zeros(max(len(T) - 1, 0), dtype=bool)
    for i in range(len(T) - 1):
        E = invert(T[i]) @ T[i + 1]
        step[i] = (np.degrees(rotation_angle(E[:3, :3])) > rotation_deg
                   or np.linalg.norm(T[i + 1][:3, 3] - T[i][:3, 3]) > translation_m)
    out = np.zeros(len(T), dtype=bool)
    out[:-1] |= step
    out[1:] |= step
    return out


def in_view_frames(pixel_counts, fraction: float):
    """Which frames show an object in view: its true pixel count (F,) at least ``fraction`` of
    its largest over those frames -> (F,) bool (all False for an object never seen)."""
    counts = np.asarray(pixel_counts, dtype=np.float64)
    if counts.size == 0 or counts.max() <= 0:
        return np.zeros(counts.shape, dtype=bool)
    return counts >= fraction * counts.max()
