"""BOP's models_info entries (diameter, 3D bounding box, symmetries) of the reconstructed
object models, and the symmetries themselves, found on the coloured mesh.

A symmetry here is a rotation about the mesh's surface centroid that maps the surface, and its
colours, onto itself: the pose of such an object is ambiguous in an image, so the pose metrics
(MSSD, MSPD, ADD-S) take the best of the symmetric poses. Candidates are rotations about the
mesh's principal axes and about its frame's own axes (the latter catch a cube or a square prism,
whose principal axes are degenerate, when it is aligned with its frame).
"""

from __future__ import annotations

import numpy as np

# Angles (degrees) a continuous symmetry must pass, chosen to share no common divisor with the
# k-fold rotations tried, so a k-fold prism does not pass for a surface of revolution.
CONTINUOUS_TEST_ANGLES_DEG = (30.0, 72.0, 137.0)
# k of the k-fold discrete rotations tried about each candidate axis.
DISCRETE_FOLDS = (2, 3, 4, 6)
# Two rotations closer than this (degrees) are the same symmetry; two axes closer than this are one.
SAME_ROTATION_DEG = 2.0
# At most this many discrete symmetries (the icosahedral group has 60 elements).
MAX_DISCRETE = 60


def diameter(vertices: np.ndarray) -> float:
    """The largest distance between any two of ``vertices`` (N, 3), exact: the farthest pair
    lies on the convex hull, so only the hull's vertices are compared (in chunks)."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import cdist

    v = np.unique(np.asarray(vertices, dtype=np.float64).reshape(-1, 3), axis=0)
    if len(v) < 2:
        return 0.0
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or degenerate point sets: compare them all
        pass
    best = 0.0
    for start in range(0, len(v), 2048):
        best = max(best, float(cdist(v[start:start + 2048], v).max()))
    return best


def model_info(vertices_mm: np.ndarray, symmetries_discrete: list[np.ndarray] = (),
               symmetries_continuous: list[dict] = ()) -> dict:
    """A models_info.json entry of a model whose vertices are ``vertices_mm`` (N, 3) in mm:
    ``diameter``, ``min_x/y/z`` and ``size_x/y/z`` (mm), and where given
    ``symmetries_discrete`` (each a (4, 4) transform, translation in mm; written flattened
    row-major to 16 numbers) and ``symmetries_continuous`` (each ``{"axis": (3,), "offset":
    (3,) mm}``). ``symmetries_in_mm`` converts what ``detect_symmetries`` gives."""
    v = np.asarray(vertices_mm, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"model_info needs finite vertices, got {len(v)} vertices")
    lo, size = v.min(axis=0), v.max(axis=0) - v.min(axis=0)
    info = {"diameter": diameter(v)}
    info.update({f"min_{a}": float(x) for a, x in zip("xyz", lo)})
    info.update({f"size_{a}": float(x) for a, x in zip("xyz", size)})
    if len(symmetries_discrete):
        flat = []
        for i, T in enumerate(symmetries_discrete):
            T = np.asarray(T, dtype=np.float64)
            if T.size != 16 or not np.allclose(T.reshape(4, 4)[3], [0, 0, 0, 1]):
                raise ValueError(f"discrete symmetry {i} must be a (4, 4) rigid transform")
            flat.append([float(x) for x in T.reshape(16)])
        info["symmetries_discrete"] = flat
    if len(symmetries_continuous):
        info["symmetries_continuous"] = [
            {"axis": [float(x) for x in _unit(np.asarray(s["axis"], dtype=np.float64).reshape(3))],
             "offset": [float(x) for x in np.asarray(s["offset"], dtype=np.float64).reshape(3)]}
            for s in symmetries_continuous]
    return info


def symmetries_in_mm(discrete_m: list[np.ndarray], continuous_m: list[dict]) -> tuple[list[np.ndarray], list[dict]]:
    """``detect_symmetries``' output (metres) with translations and offsets in mm, for model_info."""
    discrete = []
    for T in discrete_m:
        T = np.array(T, dtype=np.float64).reshape(4, 4)
        T[:3, 3] *= 1000.0
        discrete.append(T)
    continuous = [{"axis": np.asarray(s["axis"], dtype=np.float64).reshape(3),
                   "offset": np.asarray(s["offset"], dtype=np.float64).reshape(3) * 1000.0} for s in continuous_m]
    return discrete, continuous


def mesh_model_info(mesh_m, **detect_kwargs) -> dict:
    """The models_info entry (mm) of ``mesh_m`` (a trimesh.Trimesh in metres), its symmetries
    found by ``detect_symmetries(mesh_m, **detect_kwargs)``."""
    discrete, continuous = symmetries_in_mm(*detect_symmetries(mesh_m, **detect_kwargs))
    return model_info(np.asarray(mesh_m.vertices) * 1000.0, discrete, continuous)


def _unit(v: np.ndarray) -> np.ndarray:
    """``v`` (3,) scaled to unit length, its largest component made positive (one sign per axis)."""
    v = v / np.linalg.norm(v)
    return -v if v[np.argmax(np.abs(v))] < 0 else v


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(_unit(axis) * angle).as_matrix()


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _surface_moments(mesh) -> tuple[np.ndarray, np.ndarray]:
    """The area-weighted centroid (3,) of the surface and its principal axes (3, 3), columns,
    largest spread first, from the exact second moments of the triangles."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    centroid = (area[:, None] * tri.mean(axis=1)).sum(axis=0) / area.sum()
    d = tri - centroid
    s = d.sum(axis=1)
    # the integral of x x^T over a triangle is area / 12 * (sum_i v_i v_i^T + s s^T), s = sum_i v_i
    second = np.einsum("f,fij,fik->jk", area, d, d) + np.einsum("f,fj,fk->jk", area, s, s)
    _, vecs = np.linalg.eigh(second / (12.0 * area.sum()))
    return centroid, np.stack([_unit(vecs[:, i]) for i in (2, 1, 0)], axis=1)


def _samples(mesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``count`` area-uniform surface points (N, 3) and their colours (N, 3) in [0, 1], None
    when the mesh has no colours."""
    import trimesh

    visual = mesh.visual
    if visual is not None and visual.kind == "texture":
        visual = visual.to_color()
    points, face_index, bary = trimesh.sample.sample_surface(mesh, count, seed=seed, return_barycentric=True)
    kind = visual.kind if visual is not None else None
    if kind == "vertex":
        colours = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        colours = np.einsum("ni,nic->nc", bary, colours[np.asarray(mesh.faces)[face_index]])
    elif kind == "face":
        colours = np.asarray(visual.face_colors, dtype=np.float64)[face_index, :3] / 255.0
    else:
        colours = None
    return np.asarray(points, dtype=np.float64), colours


def _symmetry_test(points, colours, centroid, scale, distance_tolerance, colour_tolerance):
    """A function of a rotation R (3, 3) about ``centroid``: whether it maps the samples onto
    themselves (mean nearest-neighbour distance below ``distance_tolerance * scale``) with the
    same colours (mean, over the samples, of the largest channel difference below
    ``colour_tolerance``)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)

    def passes(R: np.ndarray) -> bool:
        dist, idx = tree.query((points - centroid) @ R.T + centroid)
        if dist.mean() >= distance_tolerance * scale:
            return False
        return colours is None or float(np.abs(colours[idx] - colours).max(axis=1).mean()) < colour_tolerance

    return passes


def _is_about(R: np.ndarray, axis: np.ndarray) -> bool:
    """Whether R (3, 3) is a rotation about ``axis`` (the axis stays where it is)."""
    return float(np.dot(R @ axis, axis)) > np.cos(np.radians(SAME_ROTATION_DEG))


def _add_new(group: list[np.ndarray], R: np.ndarray) -> bool:
    """Append R unless it is the identity or already in ``group`` -> whether it was appended."""
    if _angle_deg(R) < SAME_ROTATION_DEG or any(_angle_deg(Q.T @ R) < SAME_ROTATION_DEG for Q in group):
        return False
    group.append(R)
    return True


def _closure(rotations: list[np.ndarray]) -> list[np.ndarray]:
    """The group the rotations generate, without the identity (at most MAX_DISCRETE elements):
    BOP's symmetry sets list every symmetric pose, as the metrics take the minimum over them."""
    group: list[np.ndarray] = []
    for R in rotations:
        _add_new(group, R)
    grown = True
    while grown and len(group) < MAX_DISCRETE:
        grown = False
        for A in list(group):
            for B in list(group):
                if len(group) < MAX_DISCRETE and _add_new(group, A @ B):
                    grown = True
    return group


def _candidate_axes(principal: np.ndarray) -> list[np.ndarray]:
    axes = [principal[:, i] for i in range(3)]
    for e in np.eye(3):
        if all(abs(float(np.dot(e, a))) < np.cos(np.radians(SAME_ROTATION_DEG)) for a in axes):
            axes.append(e)
    return axes


def detect_symmetries(mesh_m, colour_tolerance: float = 0.08, distance_tolerance: float = 0.02,
                      samples: int = 4000, seed: int = 0) -> tuple[list[np.ndarray], list[dict]]:
    """The rotational symmetries of ``mesh_m`` (a trimesh.Trimesh in metres, vertex colours
    0-255 or none) about its surface centroid c.

    Tried about each principal axis (and each frame axis): a continuous symmetry (rotations by
    30, 72 and 137 degrees must all pass) and k-fold rotations (k = 2, 3, 4, 6). A rotation
    passes when, for ``samples`` surface points (seeded by ``seed``) mapped by it, the mean
    distance to the nearest unmoved point is below ``distance_tolerance`` times the samples'
    diameter and, for a coloured mesh, the mean largest channel difference of their colours
    (in [0, 1]) is below ``colour_tolerance``: a box with differently coloured faces has no
    symmetry, a plain one has three half-turns.

    -> (discrete, continuous): discrete is a list of (4, 4) transforms in metres in the mesh's
    frame (rotation R about c: translation c - R c), closed under composition, without the
    identity and without rotations about a continuous axis (with a continuous symmetry, one
    discrete representative per class, as BOP composes the two); continuous is a list of
    ``{"axis": unit (3,), "offset": c (3,) metres}``."""
    centroid, principal = _surface_moments(mesh_m)
    points, colours = _samples(mesh_m, samples, seed)
    passes = _symmetry_test(points, colours, centroid, diameter(points), distance_tolerance, colour_tolerance)
    continuous: list[np.ndarray] = []
    found: list[np.ndarray] = []
    for axis in _candidate_axes(principal):
        if all(passes(_rotation(axis, np.radians(a))) for a in CONTINUOUS_TEST_ANGLES_DEG):
            if all(abs(float(np.dot(axis, a))) < np.cos(np.radians(SAME_ROTATION_DEG)) for a in continuous):
                continuous.append(axis)
            continue
        for k in DISCRETE_FOLDS:
            if passes(_rotation(axis, 2.0 * np.pi / k)):
                found += [_rotation(axis, 2.0 * np.pi * j / k) for j in range(1, k)]
    kept: list[np.ndarray] = []
    for R in _closure(found):
        if any(_is_about(R, a) for a in continuous):
            continue
        if any(any(_is_about(Q.T @ R, a) for a in continuous) for Q in kept):
            continue  # the same class as a kept one, up to a rotation about the continuous axis
        if passes(R):
            kept.append(R)
    discrete = []
    for R in kept:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, centroid - R @ centroid
        discrete.append(T)
    return discrete, [{"axis": a.copy(), "offset": centroid.copy()} for a in continuous]
