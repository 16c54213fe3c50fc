"""ur-rtde's pose vectors and the nominal UR5 kinematics.

ur-rtde speaks pose vectors ``[x, y, z, rx, ry, rz]`` (position in m, axis-angle rotation
vector in rad) in the controller's base frame; the robot interface speaks 4x4 ``T_base_tool``.
The nominal forward kinematics serve only the UR5 dry run (the real controller uses its own
calibrated kinematics).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from stages.geometry.transforms import matrix_to_rotvec, rotvec_to_matrix

#: joint order of every joint vector (the controller's order, base to wrist 3)
UR5_JOINT_NAMES = [
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
]
#: a common UR5 home: arm up and bent, tool pointing down (rad)
UR5_HOME_Q = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
#: UR joint range, every joint (rad)
UR5_JOINT_LIMIT = 2 * math.pi

# Nominal UR5 (CB3) Denavit-Hartenberg parameters (m, rad), base -> flange, as in
# example-robot-data's ur5_robot.urdf (``base`` -> ``tool0``). The real controller uses its
# own calibrated kinematics; these serve only the dry run.
_UR5_DH_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
_UR5_DH_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
_UR5_DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


def transform_to_pose_vector(T: np.ndarray) -> np.ndarray:
    """4x4 rigid transform -> ur-rtde pose vector ``[x, y, z, rx, ry, rz]`` (m, rad; the rotation
    vector has norm <= pi). Raises ValueError if ``T`` is not a finite rigid transform."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"expected a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if (
        not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9)
        or not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        or np.linalg.det(R) <= 0
    ):
        raise ValueError(f"not a rigid transform (rotation not orthonormal or bottom row not 0 0 0 1):\n{T}")
    return np.concatenate([T[:3, 3], _rotation_vector(R)])


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    """``geometry.matrix_to_rotvec`` with its angle made exact near 0 and 180 degrees.

    ``matrix_to_rotvec`` takes the angle from ``arccos((tr R - 1) / 2)``, which is ill-conditioned
    there (an exact 180-degree rotation comes back short by about the square root of the float64
    epsilon, angles below 1e-9 rad as 0), and near 180 degrees it may return the opposite axis.
    Its axis is kept; the angle comes from ``atan2(sin, cos)`` and the axis sign from
    ``sin(angle) * axis``, the skew part of R.
    """
    rv = matrix_to_rotvec(R)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # sin(angle) * axis
    n = float(np.linalg.norm(rv))
    if n == 0.0:
        return w  # angle < 1e-9 rad: w equals the rotation vector to O(angle^3)
    axis = rv / n
    if float(axis @ w) < 0:
        axis = -axis
    return axis * math.atan2(float(np.linalg.norm(w)), (float(np.trace(R)) - 1.0) / 2.0)


def pose_vector_to_transform(p: Sequence[float] | np.ndarray) -> np.ndarray:
    """ur-rtde pose vector ``[x, y, z, rx, ry, rz]`` (m, rad) -> 4x4 transform."""
    p = np.asarray(p, dtype=float).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"expected 6 finite numbers [x, y, z, rx, ry, rz], got {p.tolist()}")
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(p[3:])
    T[:3, 3] = p[:3]
    return T


def ur5_forward_kinematics(q: Sequence[float] | np.ndarray, tcp_offset: Sequence[float] = (0,) * 6) -> np.ndarray:
    """Nominal UR5 forward kinematics: joint angles (6,) (rad) -> ``T_base_tool`` (4, 4) of the
    TCP ``tcp_offset`` (pose vector relative to the flange, m/rad)."""
    q = np.asarray(q, dtype=float).reshape(6)
    T = np.eye(4)
    for theta, d, a, alpha in zip(q, _UR5_DH_D, _UR5_DH_A, _UR5_DH_ALPHA):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d],
                          [0, 0, 0, 1.0]])
    return T @ pose_vector_to_transform(tcp_offset)


def rounded(v: Sequence[float]) -> list[float]:
    """``v`` as a list rounded to 5 decimals, for messages and logs."""
    return [round(float(x), 5) for x in v]
