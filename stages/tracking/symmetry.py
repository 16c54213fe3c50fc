"""Rotational symmetry of an object about the table normal, found from its own points.

Depth cannot see a surface of revolution (a can, a bowl, a ball) turn about its axis: ICP of
its points is free along that turn, and its result there is noise. So the rest registration
asks, once per object, whether the object's points (a partial view, noisy) map onto
themselves when turned about a vertical axis: the axis is searched over the points'
horizontal footprint, and the points turned by each test angle both ways must land within a
tolerance of the points they came from (a partial view's edge leaves coverage one way, not
both). Where they do, the turn about that axis is measured from the colour
(``stages.tracking.photometric``) and ICP's part of it is dropped (``drop_twist``).

Units: metres and radians inside, degrees where a name says so; transforms (4, 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.transforms import matrix_to_quat, quat_to_matrix, rotvec_to_matrix, transform_points


@dataclass(frozen=True)
class RevolutionAxis:
    """A vertical symmetry axis in the object's frame: ``point`` (3,) on it, unit ``direction``
    (3,), and the share of the points that the worst test turn kept on the surface."""

    point: np.ndarray
    direction: np.ndarray
    share: float


def _basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows: two unit vectors orthogonal to ``up`` and ``up`` itself."""
    u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1), u])


def turn_about(axis: np.ndarray, degrees: float, point: np.ndarray) -> np.ndarray:
    """World transform (4, 4) turning by ``degrees`` about the unit ``axis`` (3,) through ``point`` (3,)."""
    S = np.eye(4)
    S[:3, :3] = rotvec_to_matrix(np.asarray(axis, dtype=np.float64) * np.radians(degrees))
    S[:3, 3] = point - S[:3, :3] @ point
    return S


def turn_about_axis(points: np.ndarray, point: np.ndarray, direction: np.ndarray, angle: float) -> np.ndarray:
    """``points`` (N, 3) turned by ``angle`` (rad) about the axis through ``point`` along unit ``direction``."""
    return transform_points(turn_about(direction, np.degrees(angle), point), points)


def kept_share(tree, points: np.ndarray, point: np.ndarray, direction: np.ndarray, angles_rad, tolerance_m: float):
    """The smallest, over ``angles_rad``, share of ``points`` (N, 3) that land within
    ``tolerance_m`` of the surface (``tree``: a cKDTree of the points) turned by the angle one
    way or the other about the axis."""
    worst = 1.0
    for a in angles_rad:
        d_plus = tree.query(turn_about_axis(points, point, direction, a), distance_upper_bound=tolerance_m)[0]
        d_minus = tree.query(turn_about_axis(points, point, direction, -a), distance_upper_bound=tolerance_m)[0]
        worst = min(worst, float(np.mean((d_plus < tolerance_m) | (d_minus < tolerance_m))))
    return worst


def turned_distance(tree, points: np.ndarray, point: np.ndarray, direction: np.ndarray, angle: float,
                    cap_m: float) -> float:
    """The mean, over ``points`` (N, 3), of the distance to the surface (``tree``) of each point
    turned by ``angle`` (rad) one way or the other (the nearer), capped at ``cap_m``: a
    smooth score of an axis, where ``kept_share`` counts."""
    d_plus = tree.query(turn_about_axis(points, point, direction, angle))[0]
    d_minus = tree.query(turn_about_axis(points, point, direction, -angle))[0]
    return float(np.minimum(np.minimum(d_plus, d_minus), cap_m).mean())


def revolution_axis(points: np.ndarray, up: np.ndarray, angles_deg=(15.0, 30.0, 45.0), tolerance_m: float = 0.0025,
                    min_share: float = 0.85, step_m: float = 0.004, max_points: int = 1500) -> RevolutionAxis | None:
    """The vertical axis (along ``up``, object frame) about which ``points`` (N, 3, object frame)
    are a surface of revolution, or None. Candidate axes on a grid of ``step_m`` over the
    points' horizontal footprint, scored by ``kept_share`` at the largest test angle; the best
    refined on a grid of a quarter step; kept where every test angle keeps at least
    ``min_share`` of the points within ``tolerance_m`` plus the points' median spacing (one
    way or the other): a turned point lands between samples of the surface."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 50:
        return None
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    B = _basis(up)
    tree = cKDTree(pts)
    tolerance_m = tolerance_m + float(np.median(tree.query(pts, k=2)[0][:, 1]))
    flat = pts @ B[:2].T
    lo, hi = flat.min(0), flat.max(0)
    level = float(np.median(pts @ B[2]))
    test = [np.radians(max(angles_deg))]

    def best_on(grid_x, grid_y):
        scored = [(kept_share(tree, pts, x * B[0] + y * B[1] + level * B[2], B[2], test, tolerance_m), x, y)
                  for x in grid_x for y in grid_y]
        return max(scored)

    share, x, y = best_on(np.arange(lo[0], hi[0] + step_m, step_m), np.arange(lo[1], hi[1] + step_m, step_m))
    fine = np.arange(-step_m, step_m + 1e-9, step_m / 4)
    share, x, y = best_on(x + fine, y + fine)
    # the last quarter step by the mean distance, which a sub-millimetre offset still moves
    finest = np.arange(-step_m / 4, step_m / 4 + 1e-9, step_m / 16)
    _, x, y = min((turned_distance(tree, pts, (x + dx) * B[0] + (y + dy) * B[1] + level * B[2], B[2], test[0],
                                   tolerance_m), x + dx, y + dy) for dx in finest for dy in finest)
    point = x * B[0] + y * B[1] + level * B[2]
    share = kept_share(tree, pts, point, B[2], np.radians(angles_deg), tolerance_m)
    return RevolutionAxis(point, B[2].copy(), share) if share >= min_share else None


def twist_angle(R: np.ndarray, direction: np.ndarray) -> float:
    """The angle (rad) of the twist of rotation ``R`` (3, 3) about unit ``direction`` (3,)
    (swing-twist decomposition)."""
    q = matrix_to_quat(R)
    proj = float(q[:3] @ direction)
    return float(2.0 * np.arctan2(proj, q[3]))


def drop_twist(C: np.ndarray, point_w: np.ndarray, direction_w: np.ndarray) -> np.ndarray:
    """The world-frame correction ``C`` (4, 4) without its twist about the axis through
    ``point_w`` along unit ``direction_w`` (world): its swing kept, and the axis point still
    moved where ``C`` moves it."""
    q = matrix_to_quat(C[:3, :3])
    twist = np.append(direction_w * float(q[:3] @ direction_w), q[3])
    out = np.eye(4)
    if np.linalg.norm(twist) > 1e-9:
        out[:3, :3] = C[:3, :3] @ quat_to_matrix(twist / np.linalg.norm(twist)).T
    else:
        out[:3, :3] = C[:3, :3]
    out[:3, 3] = C[:3, :3] @ point_w + C[:3, 3] - out[:3, :3] @ point_w
    return out


def sphere_fit(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere through ``points`` (N, 3): (centre (3,), radius, RMS of the
    points' distances from it, m); |p|^2 = 2 c.p + k is linear in c and k."""
    p = np.asarray(points, dtype=np.float64)
    A = np.c_[2 * p, np.ones(len(p))]
    sol = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)[0]
    c = sol[:3]
    r = float(np.sqrt(max(sol[3] + c @ c, 0.0)))
    return c, r, float(np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - r) ** 2)))


def sphere_axes(points: np.ndarray, axis: RevolutionAxis, tolerance_m: float) -> list[RevolutionAxis] | None:
    """Where ``points`` (N, 3), already a surface of revolution about ``axis``, are a sphere
    (fitted within ``tolerance_m`` RMS, its centre within that of the axis): three orthogonal
    axes through its centre, the vertical one first, about each of which depth sees no turn;
    else None."""
    c, r, rms = sphere_fit(points)
    off = (c - axis.point) - axis.direction * float((c - axis.point) @ axis.direction)
    if not (rms <= tolerance_m and np.linalg.norm(off) <= max(tolerance_m, 0.1 * r)):
        return None
    B = _basis(axis.direction)
    return [RevolutionAxis(c, B[2].copy(), axis.share), RevolutionAxis(c, B[0].copy(), axis.share),
            RevolutionAxis(c, B[1].copy(), axis.share)]


def drop_rotation(C: np.ndarray, point_w: np.ndarray) -> np.ndarray:
    """The world-frame correction ``C`` (4, 4) without its rotation: a shift moving ``point_w``
    (3,) where ``C`` moves it (a sphere's centre)."""
    out = np.eye(4)
    out[:3, 3] = C[:3, :3] @ point_w + C[:3, 3] - point_w
    return out
