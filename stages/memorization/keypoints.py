"""PVNet's keypoints: farthest-point samples of the model's surface, started from the object's
centre, plus the centre itself (the paper's 8 + 1)."""

from __future__ import annotations

import numpy as np


def surface_keypoints(vertices: np.ndarray, count: int = 8) -> np.ndarray:
    """(count + 1, 3) keypoints in the model's frame and unit: ``count`` farthest-point samples
    of ``vertices`` (N, 3), the first one farthest from the bounding-box centre, then the
    centre as the last keypoint. Deterministic (``fpsample`` from a fixed start)."""
    import fpsample

    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < count:
        raise ValueError(f"need at least {count} model vertices (N, 3), got {vertices.shape}")
    centre = (vertices.min(0) + vertices.max(0)) / 2
    points = np.vstack([centre[None], vertices]).astype(np.float32)
    idx = np.asarray(fpsample.fps_sampling(points, count + 1, start_idx=0), dtype=np.int64)
    picked = vertices[idx[idx > 0] - 1][:count]
    return np.vstack([picked, centre[None]])


def project_points(K: np.ndarray, T_cam_obj: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of ``points`` (N, 3) (object frame) under the pose ``T_cam_obj``
    (4, 4) and intrinsics ``K`` (3, 3) (OpenCV convention, pixel centres at +0.5)."""
    cam = points @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    uvw = cam @ np.asarray(K).T
    return uvw[:, :2] / uvw[:, 2:3]


def box_corners(vertices: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned bounding box of ``vertices`` (N, 3), in the order that
    :data:`BOX_EDGES` connects."""
    lo, hi = vertices.min(0), vertices.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


#: the 12 edges of :func:`box_corners`' box, as index pairs
BOX_EDGES = ((0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7))
