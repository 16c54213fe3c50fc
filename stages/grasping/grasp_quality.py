"""The epsilon quality of a grasp (Ferrari and Canny's L1 measure, as GraspIt! computes it):
the radius of the largest ball about the origin of wrench space inside the convex hull of
the contacts' unit wrenches. 0 when the grasp is not force closure.

Each contact is a soft finger: its friction cone (coefficient ``friction``) approximated by
``cone_edges`` unit-normal-force edges, plus a torsional moment about the normal of up to
``torsion_m`` per newton of normal force (a pad's contact patch resists spinning; two point
contacts alone can never hold a turn about the line through them). Torques are divided by
``scale_m``, the object's largest distance from its centre of mass, so forces and torques
weigh alike (GraspIt!'s choice).

Units: metres; contacts and the centre in the object frame.
"""

from __future__ import annotations

import numpy as np


def tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) each, orthogonal to each other and to ``normals`` (N, 3) unit."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(normals, t1)


def contact_wrenches(points: np.ndarray, forces: np.ndarray, centre: np.ndarray, friction: float,
                     cone_edges: int, torsion_m: float, scale_m: float) -> np.ndarray:
    """(C * (cone_edges + 2), 6) the unit wrenches (force, torque / ``scale_m``) of contacts at
    ``points`` (C, 3) whose friction cones are about the unit ``forces`` (C, 3) (the inward
    surface normals), about ``centre`` (3,)."""
    t1, t2 = tangent_basis(forces)
    angles = 2 * np.pi * np.arange(cone_edges) / cone_edges
    edges = forces[:, None] + friction * (np.cos(angles)[None, :, None] * t1[:, None] + np.sin(angles)[None, :, None]
                                          * t2[:, None])  # (C, E, 3)
    arms = (points - centre)[:, None]
    out = [np.concatenate([edges, np.cross(np.broadcast_to(arms, edges.shape), edges) / scale_m], axis=2)]
    for sign in (1.0, -1.0):
        torque = np.cross(arms[:, 0], forces) + sign * torsion_m * forces
        out.append(np.concatenate([forces, torque / scale_m], axis=1)[:, None])
    return np.concatenate(out, axis=1).reshape(-1, 6)


def epsilon_quality(wrenches: np.ndarray) -> float:
    """The distance from the origin to the nearest facet of the convex hull of ``wrenches``
    (M, 6); 0 if the origin is not strictly inside (no force closure) or the hull is flat."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(wrenches)
    except (QhullError, ValueError):
        return 0.0
    offsets = -hull.equations[:, -1]  # unit facet normals n, n.x + d <= 0 inside: distance = -d
    return float(max(offsets.min(), 0.0))


def pair_qualities(p: np.ndarray, q: np.ndarray, normal_p: np.ndarray, normal_q: np.ndarray, centre: np.ndarray,
                   friction: float, cone_edges: int, torsion_m: float, scale_m: float) -> np.ndarray:
    """(N,) the epsilon quality of each two-finger grasp with contacts ``p``, ``q`` (N, 3) of
    outward surface normals ``normal_p``, ``normal_q`` (N, 3) unit (the friction cones are
    about the inward normals), about ``centre`` (3,)."""
    out = np.zeros(len(p))
    for i in range(len(p)):
        w = contact_wrenches(np.stack([p[i], q[i]]), -np.stack([normal_p[i], normal_q[i]]), centre, friction,
                             cone_edges, torsion_m, scale_m)
        out[i] = epsilon_quality(w)
    return out


def mass_centre(mesh) -> np.ndarray:
    """(3,) the centre of mass of ``mesh`` (uniform density) if it encloses a volume, else
    its surface's area-weighted centroid."""
    if mesh.is_volume:
        return np.asarray(mesh.center_mass, dtype=np.float64)
    return np.asarray(mesh.triangles_center.T @ mesh.area_faces / mesh.area, dtype=np.float64)
