"""ICP of a resting object's model onto a rest's view: guarded point-to-plane ICP, started
from the predicted pose and from turns about the table normal, only on the model points the
view would show, with the shift along the directions the normals pin. The params are the
``rest_registration.RestRegistrationParams`` (their ICP fields). Units: metres, degrees in
the params; transforms (4, 4)."""

from __future__ import annotations

import numpy as np

from stages.geometry.registration import icp, translation_constraint
from stages.geometry.transforms import rotation_angle, transform_points
from stages.tracking.rest_views import RestView
from stages.tracking.symmetry import turn_about


def guarded_icp(source: np.ndarray, target: np.ndarray, init: np.ndarray, radius_m: float, normal_radius_m: float,
                max_turn_deg: float) -> tuple[np.ndarray, float]:
    """Point-to-plane ICP of ``source`` (N, 3) onto ``target`` (M, 3) from ``init`` (4, 4),
    redone point-to-point where it diverged: ended with no inliers, or turned more than
    ``max_turn_deg`` from ``init``. Point-to-plane's linearised step can overshoot on a
    partial view whose normals constrain a turn poorly (an object seen from its far side;
    ``tests/data/cat_far_side.npz``). Returns (T, fitness at ``radius_m``)."""
    T, fitness, _ = icp(source, target, init, radius_m, point_to_plane=True, normal_radius=normal_radius_m)
    turn = np.degrees(rotation_angle(T[:3, :3] @ np.asarray(init)[:3, :3].T))
    if fitness <= 0.0 or turn > max_turn_deg:
        T, fitness, _ = icp(source, target, init, radius_m, point_to_plane=False)
    return T, fitness


def keep_pinned_shift(C: np.ndarray, centroid: np.ndarray, registered: np.ndarray, target: np.ndarray,
                      p) -> tuple[np.ndarray, int]:
    """The world-frame correction ``C`` (4, 4) with the shift it gives ``centroid`` (3,) kept
    only along the directions the fit of ``registered`` (N, 3, the model after C) onto
    ``target`` (M, 3) pins (``registration.translation_constraint``: eigenvalue at least
    ``p.slide_ratio`` of the largest). Returns (C, how many of the 3 directions were kept);
    the rotation, about the centroid, is C's."""
    lam, vec = translation_constraint(registered, target, p.crop_m / 4, p.normal_radius_m)
    pinned = lam >= p.slide_ratio * lam.max() if lam.max() > 0 else np.zeros(3, bool)
    shift = C[:3, :3] @ centroid + C[:3, 3] - centroid
    kept = vec[:, pinned] @ (vec[:, pinned].T @ shift)
    out = C.copy()
    out[:3, 3] = centroid + kept - C[:3, :3] @ centroid
    return out, int(pinned.sum())


def fit_rest_view(model_w: np.ndarray, view: RestView, start: np.ndarray,
                  p) -> tuple[np.ndarray, float, int]:
    """ICP of the model ``model_w`` (N, 3, world, at the predicted pose) onto ``view.points``
    (the target, M, 3) from the world-frame correction ``start`` (4, 4), through
    ``p.icp_radii_m``; each round uses only the model points the view would show at the
    current estimate (when there are enough of them and ``p.visible_tolerance_m`` > 0).
    Returns (correction C (4, 4), inlier share of the points used at the last radius, how
    many were used)."""
    C, fitness, used = np.asarray(start, dtype=np.float64), 0.0, len(model_w)
    for radius in p.icp_radii_m:
        source = model_w
        if view.visible is not None and p.visible_tolerance_m > 0:
            seen = view.visible(transform_points(C, model_w), p.visible_tolerance_m)
            if seen.sum() >= 3:
                source = model_w[seen]
        used = len(source)
        C, fitness = guarded_icp(source, view.points, C, radius, p.normal_radius_m, p.max_rotation_deg)
    return C, fitness, used


def register_rest_view(model_w: np.ndarray, view: RestView, up: np.ndarray | None,
                       p) -> tuple[np.ndarray, float, float]:
    """``fit_rest_view`` from the predicted pose and from it turned by each of
    ``p.yaw_starts_deg`` about the table normal ``up`` (3,) through the model's centroid (no
    ``up``: the predicted pose only); the fit with the highest inlier share, the first of
    equals. A roundish object's partial view has more than one basin in yaw, and the predicted
    pose alone can end in the wrong one (``tests/data/cat_turned_basin.npz``). Returns
    (correction C (4, 4), its inlier share, the start's turn in degrees)."""
    c_w = np.asarray(model_w, dtype=np.float64).mean(axis=0)
    best = None
    for yaw in (p.yaw_starts_deg if up is not None else (0.0,)):
        C, fitness, _ = fit_rest_view(model_w, view, turn_about(up, yaw, c_w) if yaw else np.eye(4), p)
        if best is None or fitness > best[1]:
            best = (C, fitness, float(yaw))
    return best
