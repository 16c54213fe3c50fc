"""Render an arm's silhouette from its URDF: pybullet's headless renderer, segmentation only."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.camera import PinholeCamera, gl_view_matrix
from stages.geometry import transform_to_pose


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

    def mask(self, joint_positions: dict[str, float], dilation_px: int = 0) -> np.ndarray:
        """(H, W) bool: pixels showing the arm at ``joint_positions`` (name -> radians)."""
        import cv2

        pb = self.pb
        for name, q in joint_positions.items():
            if name in self.joints:
                pb.resetJointState(self.body, self.joints[name], float(q), physicsClientId=self.cid)
        w, h = self.camera.width, self.camera.height
        _, _, _, _, seg = pb.getCameraImage(w, h, viewMatrix=self.view, projectionMatrix=self.proj,
                                            renderer=pb.ER_TINY_RENDERER, physicsClientId=self.cid)
        mask = (np.asarray(seg).reshape(h, w) & ((1 << 24) - 1)) == self.body
        mask &= np.asarray(seg).reshape(h, w) >= 0
        if dilation_px > 0:
            k = 2 * dilation_px + 1
            mask = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))).astype(bool)
        return mask

    def close(self) -> None:
        if self.cid is not None:
            self.pb.disconnect(physicsClientId=self.cid)
            self.cid = None

    def __enter__(self) -> "RobotRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
