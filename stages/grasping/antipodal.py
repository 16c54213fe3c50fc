"""Antipodal contact pairs on a mesh, by ray casting (trimesh, on embree where embreex is there).

A parallel jaw closing along a line touches the object where that line first and last meets
the surface. So from each sampled surface point p (outward normal n) rays are cast through
the whole object along -n and along lines inside p's friction cone: p is a contact only if
nothing of the object lies before it on the line (the jaw would meet that first), and the
opposite contact q is the ray's last hit. The pair is antipodal when the closing force at
each contact lies in its friction cone: the line p -> q within atan(mu) of -n at p (so by
construction) and of the outward normal at q reversed.

Units: metres; mesh and contacts in the object frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A sampled point counts as the outermost along its normal if the ray's first hit is this
# close to it (m): the sampled point lies on the surface, so its own hit is at distance ~0.
SELF_HIT_TOL_M = 1e-4
# Rings of closing lines inside each contact's friction cone, as shares of its half-angle: a
# tapered body (a wedge, a mug's flank) holds only lines tilted from either normal
CONE_RINGS = (0.5, 0.9)


@dataclass
class ContactPairs:
    """``p``, ``q`` (N, 3) the two contacts, ``normal_p``, ``normal_q`` (N, 3) the outward
    surface normals there, ``width_m`` (N,) |q - p|; the closing axis is (q - p) / width.
    ``counts`` how many candidates each test left (sampled, outermost, antipodal, in stroke)."""

    p: np.ndarray
    q: np.ndarray
    normal_p: np.ndarray
    normal_q: np.ndarray
    width_m: np.ndarray
    counts: dict

    def __len__(self) -> int:
        return len(self.p)

    @property
    def axis(self) -> np.ndarray:
        """(N, 3) unit closing axes, from p to q."""
        return (self.q - self.p) / self.width_m[:, None]


def _ray_extremes(mesh, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per ray: the distance of its first and last hit (inf / -inf where none) and the face
    of its last hit (-1 where none)."""
    locations, index_ray, index_tri = mesh.ray.intersects_location(origins, directions, multiple_hits=True)
    n = len(origins)
    first, last, last_face = np.full(n, np.inf), np.full(n, -np.inf), np.full(n, -1)
    if len(index_ray):
        t = np.einsum("ij,ij->i", locations - origins[index_ray], directions[index_ray])
        np.minimum.at(first, index_ray, t)
        order = np.lexsort((t, index_ray))  # by ray, then by distance: each ray's last hit is its last row
        is_last = np.r_[index_ray[order][1:] != index_ray[order][:-1], True]
        rows = order[is_last]
        last[index_ray[rows]] = t[rows]
        last_face[index_ray[rows]] = index_tri[rows]
    return first, last, last_face


def closing_lines(normals: np.ndarray, friction: float, cone_rays: int) -> tuple[np.ndarray, np.ndarray]:
    """Closing directions (into the object) tried at each contact of outward ``normals``
    (N, 3): -n, and with ``cone_rays`` > 0 that many azimuths on each of two rings inside the
    friction cone (at ``CONE_RINGS`` of its half-angle atan(friction)). -> (index (M,) of the
    contact, direction (M, 3) unit)."""
    from stages.grasping.grasp_quality import tangent_basis

    n = len(normals)
    dirs, index = [-normals], [np.arange(n)]
    if cone_rays > 0:
        t1, t2 = tangent_basis(-normals)
        for share in CONE_RINGS:
            tilt = share * np.arctan(friction)
            for phi in 2 * np.pi * np.arange(cone_rays) / cone_rays:
                side = np.cos(phi) * t1 + np.sin(phi) * t2
                dirs.append(-np.cos(tilt) * normals + np.sin(tilt) * side)
                index.append(np.arange(n))
    return np.concatenate(index), np.concatenate(dirs)


def antipodal_pairs(mesh, samples: int, friction: float, min_width_m: float, max_width_m: float,
                    seed: int = 0, cone_rays: int = 0, max_pairs: int | None = None) -> ContactPairs:
    """Contact pairs of ``mesh`` (trimesh.Trimesh, metres) from ``samples`` points drawn
    uniformly over its surface (seeded), closing along the lines of :func:`closing_lines`;
    each line kept if its first contact is the outermost point along it, the other contact's
    friction cone (coefficient ``friction``) holds it, and the width is within
    [``min_width_m``, ``max_width_m``]; at most ``max_pairs`` of them (evenly thinned). See
    :class:`ContactPairs`."""
    import trimesh

    points, faces = trimesh.sample.sample_surface(mesh, int(samples), seed=int(seed))
    normals = np.asarray(mesh.face_normals)[faces]
    index, axis = closing_lines(normals, friction, cone_rays)
    reach = 2.0 * float(np.linalg.norm(mesh.extents)) + 0.01
    origins = points[index] - axis * reach
    first, last, last_face = _ray_extremes(mesh, origins, axis)
    counts = {"sampled": int(len(points)), "lines": int(len(axis))}
    outer = (np.abs(first - reach) <= SELF_HIT_TOL_M + 1e-6 * reach) & (last > first) & (last_face >= 0)
    counts["outermost"] = int(outer.sum())
    q = origins + axis * last[:, None]
    normal_q = np.asarray(mesh.face_normals)[np.maximum(last_face, 0)]
    width = np.where(outer, last - first, 0.0)
    cos_cone = 1.0 / np.sqrt(1.0 + friction ** 2)  # the closing force at q is -axis, within the cone about -n_q
    antipodal = outer & (np.einsum("ij,ij->i", axis, normal_q) >= cos_cone - 1e-9)
    counts["antipodal"] = int(antipodal.sum())
    keep = np.flatnonzero(antipodal & (width >= min_width_m) & (width <= max_width_m))
    counts["in_stroke"] = int(len(keep))
    if max_pairs is not None and len(keep) > max_pairs:
        keep = keep[np.random.default_rng(seed).choice(len(keep), int(max_pairs), replace=False)]
        keep.sort()
    return ContactPairs(p=points[index[keep]], q=q[keep], normal_p=normals[index[keep]], normal_q=normal_q[keep],
                        width_m=width[keep], counts=counts)


def narrowest_width_m(mesh) -> float:
    """The mesh's smallest width (m): no jaw narrower than this closes on it along any axis.
    The least vertex spread over its oriented bounding box's axes and 256 Fibonacci
    directions (an upper bound of the true minimum, exact for boxes)."""
    n = 256
    i = np.arange(n) + 0.5
    polar, azimuth = np.arccos(1 - i / n), np.pi * (1 + 5 ** 0.5) * i  # the upper hemisphere covers every axis
    dirs = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
    dirs = np.vstack([dirs, np.asarray(mesh.bounding_box_oriented.primitive.transform)[:3, :3].T])
    proj = np.asarray(mesh.vertices) @ dirs.T
    return float((proj.max(axis=0) - proj.min(axis=0)).min())
