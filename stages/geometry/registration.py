"""Rigid registration: Kabsch least squares, RANSAC over correspondences, ICP (open3d),
and 3D correspondences from optical flow and depth (scene flow)."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from stages.geometry.camera import PinholeCamera
from stages.geometry.transforms import make_transform


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid ``T`` (4, 4) with ``dst ~ R src + t`` for points (N, 3), N >= 3."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, cd - R @ cs)


def ransac_rigid(src: np.ndarray, dst: np.ndarray, threshold: float, iterations: int = 200,
                 rng: np.random.Generator | None = None, min_inliers: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Robust rigid fit: minimal 3-point Kabsch hypotheses, the one with most inliers (residual
    < ``threshold`` metres) refit on its inliers. Returns (T (4, 4), inlier mask (N,))."""
    n = len(src)
    if n < 3:
        raise ValueError(f"need at least 3 correspondences for a rigid fit, got {n}")
    rng = rng or np.random.default_rng(0)
    best = np.zeros(n, dtype=bool)
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        if np.linalg.matrix_rank(src[idx] - src[idx].mean(0), tol=1e-6) < 2:
            continue
        T = kabsch(src[idx], dst[idx])
        res = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)
        inl = res < threshold
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < max(min_inliers, 3):
        return kabsch(src, dst), np.ones(n, dtype=bool)
    T = kabsch(src[best], dst[best])
    res = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)
    inl = res < threshold
    return (kabsch(src[inl], dst[inl]) if inl.sum() >= 3 else T), inl


@contextmanager
def one_openmp_thread():
    """Within the block, OpenMP libraries (open3d's) run one thread. open3d's ICP sums its
    correspondences over threads in whatever order they finish, so two runs on the same
    input can give poses that differ in their last bits, and every stage downstream would see
    a changed input. With one thread they are byte-identical."""
    import open3d  # noqa: F401  (loaded first: the limit reaches only libraries already loaded)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        yield


def icp(source: np.ndarray, target: np.ndarray, init: np.ndarray, max_distance: float,
        point_to_plane: bool = True, iterations: int = 50,
        normal_radius: float | None = None) -> tuple[np.ndarray, float, float]:
    """ICP (open3d) aligning ``source`` (N, 3) to ``target`` (M, 3) from ``init`` (4, 4).
    Point-to-plane uses the target's normals, fitted within ``normal_radius`` (metres;
    default 3 x max_distance). Returns (T, fitness, inlier RMSE in metres)."""
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source, float)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, float)))
    if point_to_plane and len(target) >= 10:
        radius = max_distance * 3 if normal_radius is None else normal_radius
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
        method = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    else:
        method = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    result = o3d.pipelines.registration.registration_icp(
        src, tgt, max_distance, np.asarray(init, float), method,
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    return np.asarray(result.transformation), float(result.fitness), float(result.inlier_rmse)


def translation_constraint(source: np.ndarray, target: np.ndarray, max_distance: float,
                           normal_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """How well point-to-plane ICP's fit of ``source`` (N, 3) onto ``target`` (M, 3) (both
    metres, already aligned) pins the translation: the eigenvalues (3,), ascending, and
    eigenvectors (3, 3), columns, of the mean n n^T over the source points with a target point
    within ``max_distance``, n that point's normal (fitted within ``normal_radius``). A
    direction no normal has a component along (a slide along a flat face) has eigenvalue 0;
    the three sum to 1. No correspondence: zeros and the identity."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, float)))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    normals = np.asarray(tgt.normals)
    dist, idx = cKDTree(np.asarray(target, float)).query(np.asarray(source, float), distance_upper_bound=max_distance)
    n = normals[idx[dist < max_distance]]
    if len(n) == 0:
        return np.zeros(3), np.eye(3)
    return np.linalg.eigh(n.T @ n / len(n))


def scene_flow_correspondences(
    camera: PinholeCamera, depth_a: np.ndarray, depth_b: np.ndarray, flow: np.ndarray, mask_a: np.ndarray,
    max_depth_jump: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """3D correspondences (camera frame, metres) of the pixels of ``mask_a`` (H, W): each
    pixel back-projected with ``depth_a`` and its flow target with ``depth_b`` (nearest
    pixel). Pairs without valid depth at both ends are dropped. Returns (P_a, P_b), (N, 3) each."""
    h, w = depth_a.shape
    v, u = np.nonzero(mask_a & np.isfinite(depth_a) & (depth_a > 0))
    ub = np.rint(u + flow[v, u, 0]).astype(int)
    vb = np.rint(v + flow[v, u, 1]).astype(int)
    inside = (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    u, v, ub, vb = u[inside], v[inside], ub[inside], vb[inside]
    za, zb = depth_a[v, u], depth_b[vb, ub]
    ok = np.isfinite(zb) & (zb > 0) & (np.abs(zb - za) < max_depth_jump)
    pa = camera.backproject_pixels(np.stack([u[ok], v[ok]], 1), za[ok])
    pb = camera.backproject_pixels(np.stack([ub[ok], vb[ok]], 1), zb[ok])
    return pa, pb


def voxel_merge(model: np.ndarray, points: np.ndarray, voxel: float) -> np.ndarray:
    """``model`` (N, 3) plus ``points`` (M, 3), one point per ``voxel`` cube (the newest kept)."""
    allp = np.vstack([points, model]) if len(model) else np.asarray(points)
    keys = np.floor(allp / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return allp[np.sort(first)]


def visible_in_depth(camera: PinholeCamera, points_cam: np.ndarray, depth: np.ndarray, tolerance: float) -> np.ndarray:
    """Which camera-frame points (N, 3) metres the depth image (H, W) metres would show: in
    front of the camera, inside the image, at a pixel with valid depth, and no more than
    ``tolerance`` metres behind that pixel's depth (farther ones are hidden, by the object's
    own front or by something in front of it). Returns a mask (N,)."""
    p = np.asarray(points_cam, dtype=np.float64)
    h, w = depth.shape
    seen = p[:, 2] > 1e-6
    uv = np.rint(camera.project(np.where(seen[:, None], p, 1.0))).astype(np.int64)
    seen &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    z_obs = np.full(len(p), np.nan)
    z_obs[seen] = depth[uv[seen, 1], uv[seen, 0]]
    with np.errstate(invalid="ignore"):
        return seen & np.isfinite(z_obs) & (z_obs > 0) & (p[:, 2] <= z_obs + tolerance)
