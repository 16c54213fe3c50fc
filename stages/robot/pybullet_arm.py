"""The simulated UR5: the robot interface on top of a :class:`~stages.sim.world.SimWorld`.

Cartesian moves follow a straight line with a trapezoidal speed profile; at every physics
step the line's next pose goes through inverse kinematics into position-controlled joint
motors (UR5 effort limits), so the pusher pushes objects through real contacts. A tracking
error beyond ``tracking_stop_m`` (the arm is blocked, e.g. by an immovable object) stops
the arm like a real UR5's protective stop.
"""

from __future__ import annotations

import numpy as np

from stages.geometry.transforms import pose_to_transform, rotation_angle, transform_to_pose
from stages.robot.interface import MotionLimits, RobotArm, RobotError, Workspace

_EFFORT = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]


class ProtectiveStop(RobotError):
    """The arm could not follow its path (blocked by contact) and stopped."""


class PybulletArm(RobotArm):
    def __init__(self, world, limits: MotionLimits, workspace: Workspace, tracking_stop_m: float = 0.015,
                 T_world_base: np.ndarray | None = None):
        self.world = world
        self.p = world.p
        self.limits = limits
        self.workspace = workspace
        self.tracking_stop_m = tracking_stop_m
        self.T_world_base = np.eye(4) if T_world_base is None else T_world_base
        self.T_base_world = np.linalg.inv(self.T_world_base)
        robot = world.desc["robot"]
        self.joint_names = list(robot["joint_names"])
        self.body = world.robot_id
        by_name, self.tip = {}, None
        for j in range(self.p.getNumJoints(self.body, physicsClientId=world.cid)):
            info = self.p.getJointInfo(self.body, j, physicsClientId=world.cid)
            by_name[info[1].decode()] = j
            if info[12].decode() == robot["tip_link"]:
                self.tip = j
        if self.tip is None:
            raise RobotError(f"the robot URDF has no link '{robot['tip_link']}'")
        self.joints = [by_name[n] for n in self.joint_names]
        infos = [self.p.getJointInfo(self.body, j, physicsClientId=world.cid) for j in self.joints]
        self.lower = np.array([i[8] for i in infos])
        self.upper = np.array([i[9] for i in infos])
        self.reset_joints(np.array(robot["home_q"]))

    # -- state ------------------------------------------------------------------------
    def reset_joints(self, q: np.ndarray) -> None:
        """Teleport the arm (simulation set-up only) and hold it there."""
        for j, v in zip(self.joints, q):
            self.p.resetJointState(self.body, j, float(v), 0.0, physicsClientId=self.world.cid)
        self._hold(np.asarray(q, dtype=float))

    def _hold(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        self.p.setJointMotorControlArray(
            self.body, self.joints, self.p.POSITION_CONTROL, targetPositions=q.tolist(),
            targetVelocities=(np.zeros(6) if qd is None else qd).tolist(), forces=_EFFORT,
            positionGains=[0.5] * 6, velocityGains=[1.0] * 6, physicsClientId=self.world.cid,
        )

    def joint_positions(self) -> np.ndarray:
        states = self.p.getJointStates(self.body, self.joints, physicsClientId=self.world.cid)
        return np.array([s[0] for s in states])

    def joint_velocities(self) -> np.ndarray:
        states = self.p.getJointStates(self.body, self.joints, physicsClientId=self.world.cid)
        return np.array([s[1] for s in states])

    def tool_pose_world(self) -> np.ndarray:
        ls = self.p.getLinkState(self.body, self.tip, computeForwardKinematics=True, physicsClientId=self.world.cid)
        return pose_to_transform(np.array(ls[4]), np.array(ls[5]))

    def tool_pose(self) -> np.ndarray:
        return self.T_base_world @ self.tool_pose_world()

    # -- kinematics -------------------------------------------------------------------
    def inverse_kinematics(self, T_base_tool: np.ndarray,
                           seed_q: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
        """Joint angles reaching ``T_base_tool``, with the position (m) and angle (rad) errors
        of the solution. The solver starts from ``seed_q`` (default: the current joints)."""
        p, cid = self.p, self.world.cid
        T_world_tool = self.T_world_base @ T_base_tool
        pos, quat = transform_to_pose(T_world_tool)
        current = self.joint_positions()
        seed = current if seed_q is None else np.asarray(seed_q)
        for j, v in zip(self.joints, seed):
            p.resetJointState(self.body, j, float(v), physicsClientId=cid)
        q = np.array(p.calculateInverseKinematics(
            self.body, self.tip, pos.tolist(), quat.tolist(), maxNumIterations=200, residualThreshold=1e-7,
            physicsClientId=cid,
        ))[:6]
        for j, v in zip(self.joints, q):
            p.resetJointState(self.body, j, float(v), physicsClientId=cid)
        reached = self.tool_pose_world()
        # put the arm back (resetJointState also zeroes the joint velocities; the motors
        # re-establish them within the step)
        for j, v in zip(self.joints, current):
            p.resetJointState(self.body, j, float(v), physicsClientId=cid)
        err_p = float(np.linalg.norm(reached[:3, 3] - T_world_tool[:3, 3]))
        err_r = rotation_angle(reached[:3, :3].T @ T_world_tool[:3, :3])
        return q, err_p, err_r

    def can_reach(self, T_base_tool: np.ndarray, seed_q: np.ndarray | None = None) -> tuple[bool, str]:
        try:
            self.workspace.check(T_base_tool, "target")
        except RobotError as exc:
            return False, str(exc)
        q, err_p, err_r = self.inverse_kinematics(T_base_tool, seed_q)
        if np.any(q < self.lower - 1e-6) or np.any(q > self.upper + 1e-6):
            return False, "inverse kinematics leaves the joint limits"
        if err_p > 0.003 or err_r > np.radians(2):
            return False, f"out of reach (IK error {err_p * 1000:.1f} mm, {np.degrees(err_r):.1f} deg)"
        return True, ""

    # -- motion -----------------------------------------------------------------------
    def move_linear(self, T_base_tool: np.ndarray, speed: float, accel: float) -> None:
        self.limits.check_linear(speed, accel)
        self.workspace.check(T_base_tool, "moveL target")
        start = self.tool_pose()
        p0, p1 = start[:3, 3], T_base_tool[:3, 3]
        length = float(np.linalg.norm(p1 - p0))
        R0, R1 = start[:3, :3], T_base_tool[:3, :3]
        durations = _trapezoid(length, speed, accel)
        dt = self.world.dt
        n = max(1, int(np.ceil(durations[-1] / dt)))
        q_prev = self.joint_positions()
        for i in range(1, n + 1):
            s = _trapezoid_progress(i * dt, length, speed, accel, durations) / max(length, 1e-12)
            T = np.eye(4)
            T[:3, 3] = p0 + (p1 - p0) * min(s, 1.0)
            T[:3, :3] = _slerp_matrix(R0, R1, min(s, 1.0))
            q, _, _ = self.inverse_kinematics(T, q_prev)
            self._hold(q, (q - q_prev) / dt)
            q_prev = q
            self.world.step()
            err = float(np.linalg.norm(self.tool_pose()[:3, 3] - T[:3, 3]))
            if err > self.tracking_stop_m:
                self.stop()
                raise ProtectiveStop(
                    f"protective stop: the tool is {err * 1000:.0f} mm off its path (blocked by contact)"
                )
        self._settle(q_prev)

    def move_joints(self, q: np.ndarray, speed: float, accel: float) -> None:
        self.limits.check_joint(speed, accel)
        q = np.asarray(q, dtype=float)
        if np.any(q < self.lower) or np.any(q > self.upper):
            raise RobotError(f"joint target {np.round(q, 3).tolist()} leaves the joint limits")
        q0 = self.joint_positions()
        delta = q - q0
        span = float(np.max(np.abs(delta)))
        durations = _trapezoid(span, speed, accel)
        dt = self.world.dt
        n = max(1, int(np.ceil(durations[-1] / dt)))
        prev = q0
        for i in range(1, n + 1):
            s = _trapezoid_progress(i * dt, span, speed, accel, durations) / max(span, 1e-12)
            target = q0 + delta * min(s, 1.0)
            self._hold(target, (target - prev) / dt)
            prev = target
            self.world.step()
        self._settle(q)

    def _settle(self, q: np.ndarray, max_s: float = 0.5) -> None:
        self._hold(q)
        for _ in range(int(max_s / self.world.dt)):
            if np.max(np.abs(self.joint_positions() - q)) < 1e-3 and np.max(np.abs(self.joint_velocities())) < 1e-2:
                break
            self.world.step()

    def stop(self) -> None:
        self._hold(self.joint_positions())


def _trapezoid(length: float, vmax: float, amax: float) -> tuple[float, float, float]:
    """(end of acceleration, start of deceleration, end) times of a trapezoidal profile."""
    t_acc = vmax / amax
    if amax * t_acc**2 >= length:  # triangular
        t_acc = float(np.sqrt(max(length, 0.0) / amax))
        return t_acc, t_acc, 2 * t_acc
    t_flat = (length - amax * t_acc**2) / vmax
    return t_acc, t_acc + t_flat, 2 * t_acc + t_flat


def _trapezoid_progress(t: float, length: float, vmax: float, amax: float, d: tuple[float, float, float]) -> float:
    t1, t2, t3 = d
    if t >= t3:
        return length
    v = amax * t1
    if t < t1:
        return 0.5 * amax * t * t
    s1 = 0.5 * amax * t1 * t1
    if t < t2:
        return s1 + v * (t - t1)
    td = t - t2
    return s1 + v * (t2 - t1) + v * td - 0.5 * amax * td * td


def _slerp_matrix(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    from stages.geometry.transforms import matrix_to_rotvec, rotvec_to_matrix

    return R0 @ rotvec_to_matrix(matrix_to_rotvec(R0.T @ R1) * s)
