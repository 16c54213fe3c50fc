"""The simulated WSG 50 (``stages.robot.wsg50_model``) on the simulated UR5: the UR5 + pusher
of a simulator world swapped for the UR5 + gripper, and the fingers' position-controlled
prismatic joints behind :class:`~stages.robot.interface.ParallelGripper`."""

from __future__ import annotations

from pathlib import Path

from stages.robot.gripper import ParallelGripper
from stages.robot.interface import RobotError
from stages.robot.wsg50_model import FINGER_JOINTS, REF_GAP_M, TCP_LINK, finger_travel, write_gripper_robot_urdf

_MOVE_S = 0.6  # simulated seconds a finger move is given to finish (the WSG 50 moves at up to 0.42 m/s)


def mount_gripper(world, urdf_path: Path, pad_friction: float, max_force_n: float) -> None:
    """Replace ``world``'s robot (a :class:`~stages.sim.world.SimWorld`) by the UR5 + WSG 50 at
    the same base; its tool link becomes the grasp frame. Call before building the arm."""
    p = world.p
    urdf = write_gripper_robot_urdf(urdf_path, pad_friction, max_force_n)
    p.removeBody(world.robot_id, physicsClientId=world.cid)
    world.robot_id = p.loadURDF(str(urdf), world.desc["robot"]["base_xyz"], useFixedBase=True,
                                physicsClientId=world.cid)
    world.desc["robot"]["tip_link"] = TCP_LINK


class PybulletGripper(ParallelGripper):
    def __init__(self, world, max_force_n: float):
        self.world, self.p, self.max_force_n = world, world.p, float(max_force_n)
        names = {}
        for j in range(self.p.getNumJoints(world.robot_id, physicsClientId=world.cid)):
            names[self.p.getJointInfo(world.robot_id, j, physicsClientId=world.cid)[1].decode()] = j
        missing = [n for n in FINGER_JOINTS if n not in names]
        if missing:
            raise RobotError(f"the robot has no gripper joints {missing}: mount the WSG 50 first")
        self.joints = [names[n] for n in FINGER_JOINTS]

    def _command(self, gap_m: float, force_n: float) -> None:
        s = finger_travel(gap_m)
        self.p.setJointMotorControlArray(self.world.robot_id, self.joints, self.p.POSITION_CONTROL,
                                         targetPositions=[s, s], forces=[force_n, force_n], positionGains=[0.3, 0.3],
                                         physicsClientId=self.world.cid)

    def open_to(self, gap_m: float) -> None:
        self._command(gap_m, self.max_force_n)
        self.world.settle(_MOVE_S)

    def close(self, force_n: float) -> None:
        if not 0 < force_n <= self.max_force_n:
            raise RobotError(f"a grip force of {force_n} N is outside (0, {self.max_force_n}]")
        self._command(0.0, force_n)
        self.world.settle(_MOVE_S)

    def gap(self) -> float:
        states = self.p.getJointStates(self.world.robot_id, self.joints, physicsClientId=self.world.cid)
        return float(REF_GAP_M - sum(s[0] for s in states))
