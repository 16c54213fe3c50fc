"""Render an arm from its URDF with pybullet's headless renderer: silhouette and depth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.geometry.camera import PinholeCamera, gl_view_matrix, linearize_gl_depth
from stages.geometry.transforms import transform_to_pose


class RobotRenderer:
    """The arm alone in an empty pybullet world, seen by a pinhole camera."""

    def __init__(self, urdf: Path, T_world_base: np.ndarray, K: np.ndarray, width: int, height: int,
                 T_world_cam: np.ndarray, near: float = 0.05, far: float = 5.0):
        import pybullet as pb

        self.pb = pb
        self.cid = pb.connect(pb.DIRECT)
        pos, quat = transform_to_pose(T_world_base)
        self.body = pb.loadURDF(str(urdf), pos.tolist(), quat.tolist(), useFixedBase=True, physicsClientId=self.cid)
        self.joints = {}
        for j in range(pb.getNumJoints(self.body, physicsClientId=self.cid)):
            info = pb.getJointInfo(self.body, j, physicsClientId=self.cid)
            if info[2] != pb.JOINT_FIXED:
                self.joints[info[1].decode()] = j
        self.camera = PinholeCamera(np.asarray(K, dtype=float), width, height)
        self.view = gl_view_matrix(np.asarray(T_world_cam, dtype=float))
        self.proj = self.camera.gl_projection(near, far)
        self.near, self.far = near, far

    def set_camera(self, T_world_cam: np.ndarray) -> None:
        """Render from ``T_world_cam`` (4, 4) from now on."""
        self.view = gl_view_matrix(np.asarray(T_world_cam, dtype=float))

    def render(self, joint_positions: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """The arm at ``joint_positions`` (name -> radians): its silhouette, (H, W) bool, and
        its z-depth in metres, (H, W) float64, inf where the arm is not."""
        pb = self.pb
        for name, q in joint_positions.items():
            if name in self.joints:
                pb.resetJointState(self.body, self.joints[name], float(q), physicsClientId=self.cid)
        w, h = self.camera.width, self.camera.height
        _, _, _, zbuf, seg = pb.getCameraImage(w, h, viewMatrix=self.view, projectionMatrix=self.proj,
                                               renderer=pb.ER_TINY_RENDERER, physicsClientId=self.cid)
        seg = np.asarray(seg).reshape(h, w)
        mask = ((seg & ((1 << 24) - 1)) == self.body) & (seg >= 0)
        depth = linearize_gl_depth(np.asarray(zbuf).reshape(h, w), self.near, self.far)
        depth[~mask] = np.inf
        return mask, depth

    def close(self) -> None:
        if self.cid is not None:
            self.pb.disconnect(physicsClientId=self.cid)
            self.cid = None

    def __enter__(self) -> "RobotRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
