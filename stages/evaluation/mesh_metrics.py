"""Mesh quality metrics, defined as in the paper's official code (``docs/metrics.md``): Chamfer
distance, F-score and normal consistency between an estimated and a ground-truth mesh.

Units: metres. Both meshes must already be in a common frame; nothing here fits an alignment.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

CHAMFER_SAMPLES = 30_000
FSCORE_SAMPLES = 100_000
FSCORE_VOXEL_M = 0.002
FSCORE_THRESHOLD_M = 0.01


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points drawn uniformly by area on the outer surface of `mesh`, with the normal of the
    face each one lies on.

    A model made of several closed parts (a convex decomposition such as pybullet's VHACD
    teddy) has faces inside other parts, and faces in the cracks between parts that nearly
    touch; nothing can see or reconstruct them. Samples that fall strictly inside another
    closed part (`inside_other_closed_part`), or from which no ray escapes the mesh
    (`visible_from_outside`), are drawn again. A mesh of one part, or of open parts, is
    sampled as it is.

    Returns points (count, 3) in the mesh's units and unit normals (count, 3). The same seed
    gives the same samples.
    """
    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise ValueError(f"cannot sample the surface of a mesh with {len(mesh.faces)} faces and area {mesh.area}")
    parts, part_of_face = closed_parts(mesh)
    if len(parts) < 2:
        points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
        return np.asarray(points, dtype=np.float64), np.asarray(mesh.face_normals[face_index], dtype=np.float64)
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces)  # the face order closed_parts refers to
    rng = np.random.default_rng(seed)
    points_kept, normals_kept, total = [], [], 0
    while total < count:
        points, face_index = trimesh.sample.sample_surface(merged, 2 * count, seed=int(rng.integers(2**31)))
        outer = ~inside_other_closed_part(points, part_of_face[face_index], parts)
        outer[outer] = visible_from_outside(points[outer], merged.face_normals[face_index[outer]], merged)
        points_kept.append(points[outer])
        normals_kept.append(merged.face_normals[face_index[outer]])
        total += int(outer.sum())
    return (np.concatenate(points_kept)[:count].astype(np.float64),
            np.concatenate(normals_kept)[:count].astype(np.float64))


def closed_parts(mesh: trimesh.Trimesh) -> tuple[list[trimesh.Trimesh], np.ndarray]:
    """The watertight connected parts of `mesh` (vertices merged first), and for each face of
    the merged mesh the index of its part in that list (-1: the face is on an open part)."""
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces)
    labels = trimesh.graph.connected_component_labels(merged.face_adjacency, node_count=len(merged.faces))
    part_of_face = np.full(len(merged.faces), -1)
    parts: list[trimesh.Trimesh] = []
    for label in np.unique(labels):
        faces = np.flatnonzero(labels == label)
        part = trimesh.Trimesh(merged.vertices, merged.faces[faces])
        if part.is_watertight:
            part_of_face[faces] = len(parts)
            parts.append(part)
    return parts, part_of_face


def inside_other_closed_part(points: np.ndarray, own_part: np.ndarray, parts: list[trimesh.Trimesh],
                             margin_m: float = 1e-4) -> np.ndarray:
    """Whether each surface point (N, 3, metres) lies more than `margin_m` inside a closed part
    other than its own.

    own_part (N,): the index in `parts` of the part each point was drawn on (-1: an open part).
    The margin keeps faces that two parts share (coplanar sides) on the surface. Signed
    distances by open3d's ray casting. Returns a bool array (N,).
    """
    inside = np.zeros(len(points), dtype=bool)
    for index, part in enumerate(parts):
        others = np.flatnonzero(own_part != index)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(part.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(part.faces, dtype=np.uint32)))
        signed = scene.compute_signed_distance(o3d.core.Tensor(points[others].astype(np.float32))).numpy()
        inside[others[signed < -margin_m]] = True
    return inside


def sphere_directions(count: int) -> np.ndarray:
    """``count`` unit vectors (count, 3) spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def visible_from_outside(points: np.ndarray, normals: np.ndarray, mesh: trimesh.Trimesh,
                         directions: int = 64, offset_m: float = 1e-4, min_cos: float = 0.25,
                         chunk: int = 20_000) -> np.ndarray:
    """Whether each surface point (N, 3, metres) can be seen from outside ``mesh``: some ray
    from it (started ``offset_m`` off the surface along its outward unit normal, ``normals``
    (N, 3)), among ``directions`` spread over the sphere and within 75 degrees of the normal
    (cosine > ``min_cos``: a depth camera sees no surface more grazing than that), leaves the
    mesh without hitting it. A face in a crack between two parts that nearly touch, or in a
    closed cavity, is not visible; a face in an open concavity is. Returns a bool array (N,)."""
    dirs = sphere_directions(directions)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    visible = np.zeros(len(points), dtype=bool)
    for start in range(0, len(points), chunk):
        p, n = points[start:start + chunk], normals[start:start + chunk]
        point, ray = np.nonzero(n @ dirs.T > min_cos)
        origins = p[point] + offset_m * n[point]
        rays = np.concatenate([origins, dirs[ray]], axis=1).astype(np.float32)
        escaped = np.isinf(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
        visible[start:start + chunk] = np.bincount(point[escaped], minlength=len(p)) > 0
    return visible


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel of edge `voxel_m` (the mean of the points in it).

    points (N, 3) metres -> (M, 3) metres, M <= N.
    """
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(cloud.voxel_down_sample(voxel_m).points)


def _nearest_distances(query: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (Q,) from each query point to its nearest reference point, and that point's index."""
    distances, index = cKDTree(reference).query(query, k=1)
    return distances, index


def chamfer_distance(points_a: np.ndarray, points_b: np.ndarray) -> float:
    """Two-way Chamfer distance between point sets (N, 3) and (M, 3) in metres.

    The mean squared nearest-neighbour distance from a to b plus that from b to a, times 1000
    (so in 1e-3 m²: 0.05 is about 5 mm RMS in each direction).
    """
    a_to_b, _ = _nearest_distances(points_a, points_b)
    b_to_a, _ = _nearest_distances(points_b, points_a)
    return float((np.mean(a_to_b**2) + np.mean(b_to_a**2)) * 1000.0)


def fscore(points_a: np.ndarray, points_b: np.ndarray,
           threshold_m: float = FSCORE_THRESHOLD_M) -> tuple[float, float, float]:
    """F-score of estimated points a (N, 3) against true points b (M, 3), metres.

    precision: fraction of a within `threshold_m` of some point of b; recall: fraction of b
    within `threshold_m` of some point of a; F = 2PR / (P + R). Returns (fscore, precision,
    recall). Callers voxel-downsample both sets first (`voxel_downsample`), so that the
    fractions are per area rather than per sample.
    """
    a_to_b, _ = _nearest_distances(points_a, points_b)
    b_to_a, _ = _nearest_distances(points_b, points_a)
    precision = float(np.mean(a_to_b < threshold_m))
    recall = float(np.mean(b_to_a < threshold_m))
    f = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return f, precision, recall


def normal_consistency(points_a: np.ndarray, normals_a: np.ndarray,
                       points_b: np.ndarray, normals_b: np.ndarray) -> float:
    """Mean absolute cosine between the normal at each point and the normal at its nearest
    neighbour in the other set, averaged over both directions.

    points_* (N, 3) / (M, 3) metres, normals_* unit vectors of the same shapes. 1 for identical
    surfaces; the absolute value makes it blind to how each mesh orients its faces.
    """
    _, a_to_b = _nearest_distances(points_a, points_b)
    _, b_to_a = _nearest_distances(points_b, points_a)
    cos_a = np.abs(np.sum(normals_a * normals_b[a_to_b], axis=1))
    cos_b = np.abs(np.sum(normals_b * normals_a[b_to_a], axis=1))
    return float((cos_a.mean() + cos_b.mean()) / 2.0)


def sample_whole_surface(mesh: trimesh.Trimesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points drawn uniformly by area on every face of `mesh` as it is, inner faces of a
    multi-part model included (the plain definition), with their faces' normals."""
    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise ValueError(f"cannot sample the surface of a mesh with {len(mesh.faces)} faces and area {mesh.area}")
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float64), np.asarray(mesh.face_normals[face_index], dtype=np.float64)


def mesh_metrics(mesh_est: trimesh.Trimesh, mesh_gt: trimesh.Trimesh, seed: int = 0,
                 whole: bool = False) -> dict[str, float]:
    """Chamfer distance, F-score (with its precision and recall) and normal consistency of an
    estimated mesh against the ground truth, both in metres in a common frame.

    Chamfer and normal consistency use 30k surface samples per mesh; the F-score uses 100k
    samples per mesh voxel-downsampled at 2 mm, threshold 1 cm. The two meshes get independent
    sample streams derived from `seed`, so a mesh compared with a shifted copy of itself does
    not see the same sample pattern twice. The samples lie on the outer, visible surface
    (`sample_surface`); with `whole`, on every face of both meshes (`sample_whole_surface`).
    """
    seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(4)]
    sample = sample_whole_surface if whole else sample_surface
    points_est, normals_est = sample(mesh_est, CHAMFER_SAMPLES, seeds[0])
    points_gt, normals_gt = sample(mesh_gt, CHAMFER_SAMPLES, seeds[1])
    dense_est, _ = sample(mesh_est, FSCORE_SAMPLES, seeds[2])
    dense_gt, _ = sample(mesh_gt, FSCORE_SAMPLES, seeds[3])
    f, precision, recall = fscore(voxel_downsample(dense_est, FSCORE_VOXEL_M),
                                  voxel_downsample(dense_gt, FSCORE_VOXEL_M), FSCORE_THRESHOLD_M)
    return {
        "chamfer": chamfer_distance(points_est, points_gt),
        "fscore": f,
        "precision": precision,
        "recall": recall,
        "normal_consistency": normal_consistency(points_est, normals_est, points_gt, normals_gt),
    }
