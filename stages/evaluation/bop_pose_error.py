"""The BOP toolkit's pose error functions (Hodan et al., "BOP: Benchmark for 6D Object Pose
Estimation", ECCV 2018, and "On Evaluation of 6D Object Pose Estimation", ECCVW 2016),
written out here because the toolkit cannot be installed.

A pose is R (3, 3), t (3,), model-to-camera; the points ``pts`` (N, 3) are model points in the
model frame. Translations and points share one unit (the BOP callers use mm), and distance
errors come out in that unit; projections need the camera matrix K (3, 3), in px.
"""

from __future__ import annotations

import numpy as np


def _transform(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3) @ np.asarray(R, dtype=np.float64).T \
        + np.asarray(t, dtype=np.float64).reshape(1, 3)


def project(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The pixel coordinates (N, 2) of model points ``pts`` (N, 3) in pose (R, t) seen by K."""
    p = _transform(pts, R, t) @ np.asarray(K, dtype=np.float64).T
    return p[:, :2] / p[:, 2:3]


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD (Hinterstoisser et al., ACCV 2012): the mean distance between each model point in
    the estimated pose and the same point in the true pose (the unit of ``pts`` and t)."""
    return float(np.linalg.norm(_transform(pts, R_est, t_est) - _transform(pts, R_gt, t_gt), axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S (ADI): the mean, over the model points in the true pose, of the distance to the
    nearest model point in the estimated pose; indifferent to the object's symmetries."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(_transform(pts, R_est, t_est)).query(_transform(pts, R_gt, t_gt))
    return float(dist.mean())


def re(R_est, R_gt) -> float:
    """The rotation error in degrees: the angle of the rotation R_est R_gt^T (the geodesic
    distance on SO(3)), its cosine clipped to [-1, 1] against rounding."""
    R_est, R_gt = np.asarray(R_est, dtype=np.float64), np.asarray(R_gt, dtype=np.float64)
    if R_est.shape != (3, 3) or R_gt.shape != (3, 3):
        raise ValueError(f"rotations are (3, 3), got {R_est.shape} and {R_gt.shape}")
    cos = np.clip((np.trace(R_est @ R_gt.T) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def te(t_est, t_gt) -> float:
    """The translation error: the L2 distance between t_est and t_gt (their unit)."""
    t_est, t_gt = np.asarray(t_est, dtype=np.float64).reshape(-1), np.asarray(t_gt, dtype=np.float64).reshape(-1)
    if t_est.size != 3 or t_gt.size != 3:
        raise ValueError(f"translations have 3 numbers, got {t_est.size} and {t_gt.size}")
    return float(np.linalg.norm(t_est - t_gt))


def proj(R_est, t_est, R_gt, t_gt, K, pts) -> float:
    """ARP 2D (Brachmann et al., CVPR 2016; the toolkit's ``proj``): the mean pixel distance
    between the projections of each model point in the estimated and the true pose."""
    return float(np.linalg.norm(project(pts, K, R_est, t_est) - project(pts, K, R_gt, t_gt), axis=1).mean())


def cm_deg_correct(R_est, t_est, R_gt, t_gt, cm: float = 5, deg: float = 5, unit_mm: bool = True) -> bool:
    """The n cm, n degree criterion (Shotton et al., CVPR 2013): the translation error is below
    ``cm`` centimetres and the rotation error below ``deg`` degrees; t in mm where ``unit_mm``,
    in metres otherwise."""
    limit = cm * 10.0 if unit_mm else cm / 100.0
    return te(t_est, t_gt) < limit and re(R_est, R_gt) < deg


def add_correct(err: float, diameter: float, fraction: float = 0.1) -> bool:
    """The ADD(-S) criterion: an error below ``fraction`` of the object's diameter (0.1 in the
    literature), both in one unit."""
    return float(err) < fraction * float(diameter)


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, dtype=np.float64).reshape(3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def symmetry_transforms(model_info: dict, max_continuous_step_deg: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """The symmetric poses of a model as (R (3, 3), t (3,)) pairs, the identity first, in the
    unit of the model_info's translations (mm for BOP's models_info).

    As the toolkit's ``get_symmetry_transformations``: the discrete symmetries (the identity and
    ``symmetries_discrete``, (4, 4) or 16 numbers each) each composed with the continuous ones
    sampled every ``max_continuous_step_deg`` degrees (at most) about each
    ``symmetries_continuous`` axis through its offset. Unlike the toolkit, the continuous
    sampling starts at 0 degrees, so the identity is always in the set."""
    if not max_continuous_step_deg > 0:
        raise ValueError(f"max_continuous_step_deg must be positive, got {max_continuous_step_deg}")
    discrete = [(np.eye(3), np.zeros(3))]
    for i, sym in enumerate(model_info.get("symmetries_discrete", ())):
        T = np.asarray(sym, dtype=np.float64)
        if T.size != 16:
            raise ValueError(f"discrete symmetry {i} has {T.size} numbers, expected 16")
        T = T.reshape(4, 4)
        discrete.append((T[:3, :3], T[:3, 3].copy()))
    continuous = [(np.eye(3), np.zeros(3))]
    for sym in model_info.get("symmetries_continuous", ()):
        offset = np.asarray(sym["offset"], dtype=np.float64).reshape(3)
        steps = int(np.ceil(360.0 / max_continuous_step_deg - 1e-9))
        for i in range(1, steps):
            R = _axis_rotation(sym["axis"], 2.0 * np.pi * i / steps)
            continuous.append((R, offset - R @ offset))
    return [(Rc @ Rd, Rc @ td + tc) for Rd, td in discrete for Rc, tc in continuous]


def mssd(R_est, t_est, R_gt, t_gt, pts, syms) -> float:
    """MSSD (BOP19): over the symmetric poses ``syms`` ((R, t) pairs, ``symmetry_transforms``)
    of the true pose, the smallest maximum distance between corresponding model points."""
    pts_est = _transform(pts, R_est, t_est)
    R_gt, t_gt = np.asarray(R_gt, dtype=np.float64), np.asarray(t_gt, dtype=np.float64).reshape(3)
    return float(min(np.linalg.norm(pts_est - _transform(pts, R_gt @ Rs, R_gt @ ts + t_gt), axis=1).max()
                     for Rs, ts in syms))


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms) -> float:
    """MSPD (BOP19): over the symmetric poses ``syms`` of the true pose, the smallest maximum
    pixel distance between the projections of corresponding model points."""
    proj_est = project(pts, K, R_est, t_est)
    R_gt, t_gt = np.asarray(R_gt, dtype=np.float64), np.asarray(t_gt, dtype=np.float64).reshape(3)
    return float(min(np.linalg.norm(proj_est - project(pts, K, R_gt @ Rs, R_gt @ ts + t_gt), axis=1).max()
                     for Rs, ts in syms))
