"""Pinhole camera model in the OpenCV convention (x right, y down, z forward), metres.

Also converts to the OpenGL matrices that pybullet's renderer expects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.transforms import invert

# OpenCV camera axes expressed in the OpenGL camera frame (y up, z backward) and back.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class PinholeCamera:
    """Intrinsics ``K`` (3, 3) of an image ``width`` x ``height`` pixels."""

    K: np.ndarray
    width: int
    height: int

    @classmethod
    def from_fov(cls, width: int, height: int, fx: float, fy: float | None = None) -> "PinholeCamera":
        fy = fx if fy is None else fy
        K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fy, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K, width, height)

    def backproject(self, depth: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) of the valid pixels of ``depth`` (H, W) metres (NaN or 0 =
        invalid), and their pixel coordinates (N, 2) as (u, v) integers."""
        valid = np.isfinite(depth) & (depth > 0)
        if mask is not None:
            valid &= mask
        v, u = np.nonzero(valid)
        z = depth[v, u].astype(np.float64)
        x = (u - self.K[0, 2]) * z / self.K[0, 0]
        y = (v - self.K[1, 2]) * z / self.K[1, 1]
        return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1)

    def backproject_pixels(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Points (N, 3) at pixel coordinates ``uv`` (N, 2) (float allowed) and depths ``z`` (N,)."""
        uv = np.asarray(uv, dtype=np.float64)
        x = (uv[:, 0] - self.K[0, 2]) * z / self.K[0, 0]
        y = (uv[:, 1] - self.K[1, 2]) * z / self.K[1, 1]
        return np.stack([x, y, np.asarray(z, dtype=np.float64)], axis=1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) (z > 0 assumed)."""
        p = np.asarray(points_cam, dtype=np.float64)
        uvw = p @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]

    # -- OpenGL / pybullet ----------------------------------------------------------
    def gl_projection(self, near: float, far: float) -> list[float]:
        """Column-major OpenGL projection matrix with which pybullet's TinyRenderer
        (``ER_TINY_RENDERER``) shows each point at the pixel where ``K`` projects it.

        TinyRenderer samples pixel ``i`` at window coordinate ``i``, not at ``i + 0.5`` as
        OpenGL does, and counts rows from the top as ``h - 1 - j``. So the optical axis must hit
        window x = cx and y = h - 1 - cy. (Placing it at OpenGL's pixel centres instead shifted
        every rendered image by half a pixel, +0.5 in u and -0.5 in v, against ``K``.)
        """
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        w, h = self.width, self.height
        P = np.zeros((4, 4))
        P[0, 0] = 2 * fx / w
        P[1, 1] = 2 * fy / h
        P[0, 2] = 1 - 2 * cx / w
        P[1, 2] = 2 * (cy + 1) / h - 1
        P[2, 2] = -(far + near) / (far - near)
        P[2, 3] = -2 * far * near / (far - near)
        P[3, 2] = -1
        return P.T.reshape(-1).tolist()


def gl_view_matrix(T_world_cam: np.ndarray) -> list[float]:
    """Column-major OpenGL view matrix for an OpenCV-convention camera pose ``T_world_cam``."""
    T_world_gl = T_world_cam @ _CV_TO_GL
    return invert(T_world_gl).T.reshape(-1).tolist()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """``T_world_cam`` (OpenCV convention) of a camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def linearize_gl_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z-depth (H, W) from a non-linear OpenGL depth buffer in [0, 1]; inf at the far plane."""
    buffer = np.asarray(buffer, dtype=np.float64)
    depth = far * near / (far - (far - near) * buffer)
    depth[buffer >= 1.0] = np.inf
    return depth
