"""The robot interface every backend implements (simulated UR5, real UR5 via ur-rtde).

Poses are tool poses in the robot base frame, ``T_base_tool`` (4, 4), metres. The tool frame
is the tip of the cylinder pusher: z points out of the flange (down when poking).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from pipeline.params import positive


class RobotError(RuntimeError):
    """The robot refused, could not be reached, or a command would leave the safe envelope."""


class WorkspaceViolation(RobotError):
    """A commanded pose lies outside the configured workspace box."""


@dataclass
class Workspace:
    """Axis-aligned box in the robot base frame that no commanded tool position may leave (m)."""

    min_xyz: tuple[float, float, float] = (-0.2, -0.6, -0.05)
    max_xyz: tuple[float, float, float] = (0.9, 0.6, 0.7)

    def check(self, T_base_tool: np.ndarray, what: str = "pose") -> None:
        p = np.asarray(T_base_tool)[:3, 3]
        lo, hi = np.asarray(self.min_xyz), np.asarray(self.max_xyz)
        if np.any(p < lo) or np.any(p > hi):
            raise WorkspaceViolation(
                f"{what} at {np.round(p, 4).tolist()} m leaves the workspace box "
                f"{list(self.min_xyz)}..{list(self.max_xyz)} (robot base frame)"
            )


@dataclass
class MotionLimits:
    """Speed and acceleration limits for Cartesian (m/s, m/s^2) and joint (rad/s, rad/s^2) moves."""

    max_linear_speed: float = positive(0.25)
    max_linear_accel: float = positive(0.5)
    max_joint_speed: float = positive(1.0)
    max_joint_accel: float = positive(1.5)

    def check_linear(self, speed: float, accel: float) -> None:
        if not (0 < speed <= self.max_linear_speed) or not (0 < accel <= self.max_linear_accel):
            raise RobotError(
                f"linear move at {speed} m/s, {accel} m/s^2 exceeds the limits "
                f"{self.max_linear_speed} m/s, {self.max_linear_accel} m/s^2"
            )

    def check_joint(self, speed: float, accel: float) -> None:
        if not (0 < speed <= self.max_joint_speed) or not (0 < accel <= self.max_joint_accel):
            raise RobotError(
                f"joint move at {speed} rad/s, {accel} rad/s^2 exceeds the limits "
                f"{self.max_joint_speed} rad/s, {self.max_joint_accel} rad/s^2"
            )


class RobotArm(ABC):
    """A 6-DoF arm with a pusher tool. All moves block until done (or raise RobotError)."""

    #: joint names in the order of every joint vector this arm takes or returns
    joint_names: list[str]

    @abstractmethod
    def joint_positions(self) -> np.ndarray:
        """Current joint angles (6,), radians, in ``joint_names`` order."""

    @abstractmethod
    def tool_pose(self) -> np.ndarray:
        """Current ``T_base_tool`` (4, 4)."""

    @abstractmethod
    def can_reach(self, T_base_tool: np.ndarray) -> tuple[bool, str]:
        """Whether the tool can be placed at ``T_base_tool`` (inverse kinematics within joint
        limits and the workspace box); the string says why not."""

    @abstractmethod
    def move_linear(self, T_base_tool: np.ndarray, speed: float, accel: float) -> None:
        """Move the tool along a straight Cartesian line to ``T_base_tool``."""

    @abstractmethod
    def move_joints(self, q: np.ndarray, speed: float, accel: float) -> None:
        """Move to joint angles ``q`` (6,) (radians), interpolated in joint space."""

    @abstractmethod
    def stop(self) -> None:
        """Stop any motion now."""

    def close(self) -> None:
        """Release the connection (idempotent)."""

    def __enter__(self) -> "RobotArm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
