"""A real UR5 through ur-rtde, behind the same ``RobotArm`` interface as the simulator.

Frames and units
    Everything is in the robot controller's base frame (the frame ``getActualTCPPose`` reports
    in; note that it is rotated 180 degrees about z from ROS' ``base_link``). Metres, radians,
    m/s, m/s^2, rad/s, rad/s^2. The interface speaks 4x4 ``T_base_tool``; ur-rtde speaks pose
    vectors ``[x, y, z, rx, ry, rz]`` (position in m, axis-angle rotation vector in rad):
    ``ur5_kinematics.transform_to_pose_vector`` / ``pose_vector_to_transform`` convert. The
    tool frame is the tip of the cylinder pusher, set on the controller as the TCP
    (``URRtdeConfig.tcp_offset``, relative to the flange).

The worker process
    The ur-rtde objects live in a child process with a deadline on every request
    (``ur_rtde_worker`` says why); when one passes, the worker is killed, the arm is marked
    dead and ``RobotError`` names the host.

Stopping
    Moves block (as the interface says) and so does the worker while one runs, so ``stop()``
    cannot reach ur-rtde's ``stopL``/``stopJ`` during a move issued from another thread; it then
    sends ``stop`` to the controller's dashboard server (port 29999) over a plain socket,
    which halts the ur-rtde control script (the arm decelerates; the blocking move then fails
    with ``RobotError``). The same happens when a move's watchdog expires. This fallback is
    untested against a real controller; the teach pendant's stop is the real safety.

Dry run (``URRtdeConfig(dry_run=True)``)
    Never imports or connects ur-rtde. Every command is validated as for real (limits,
    workspace box; reach is the box only, the controller's IK and safety limits are not
    checked), appended to ``command_log`` and logged; the simulated state follows the commanded
    targets: ``tool_pose()`` is the last moveL target (or the nominal UR5 forward kinematics of
    the last moveJ target), ``joint_positions()`` the last moveJ target (a moveL does not solve
    IK and leaves it unchanged).

POSIX only (``select`` on pipes, ``alarm``).
"""

from __future__ import annotations

import logging
import math
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.params import non_negative, positive
from stages.robot.interface import MotionLimits, RobotArm, RobotError, Workspace
from stages.robot.ur5_kinematics import (UR5_HOME_Q, UR5_JOINT_LIMIT, UR5_JOINT_NAMES, pose_vector_to_transform,
                                         rounded, transform_to_pose_vector, ur5_forward_kinematics)
from stages.robot.ur_rtde_worker import BUSY, RtdeWorker, WatchdogExpired

log = logging.getLogger(__name__)

RTDE_PORT = 30004  # the port both ur-rtde interfaces connect to first (then 30001-30003 for the script)
DASHBOARD_PORT = 29999


def _motion_time_s(distance: float, speed: float, accel: float) -> float:
    """Duration (s) of a trapezoidal-profile move over ``distance`` at ``speed``/``accel``."""
    distance = abs(distance)
    if distance >= speed * speed / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


@dataclass
class URRtdeConfig:
    """How to reach and drive the UR5 (timeouts in seconds).

    ``connect_timeout_s`` bounds connecting both RTDE interfaces and setting the TCP (the
    worker interpreter's start is bounded separately by ``worker_start_timeout_s``).
    ``call_timeout_s`` bounds every non-motion call; a move may take its estimated duration
    times ``move_timeout_factor`` plus ``move_timeout_margin_s``.
    """

    host: str = "192.168.1.10"
    connect_timeout_s: float = positive(5.0)
    #: the pusher tip relative to the flange, [x, y, z, rx, ry, rz] (m, rad)
    tcp_offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)
    dry_run: bool = False
    workspace: Workspace = field(default_factory=Workspace)
    limits: MotionLimits = field(default_factory=MotionLimits)
    #: dry run: the initial joint angles (rad)
    home_q: tuple[float, float, float, float, float, float] = UR5_HOME_Q
    #: dry run: the initial tool pose vector (m, rad); None: forward kinematics of ``home_q``
    initial_pose: tuple[float, float, float, float, float, float] | None = None
    call_timeout_s: float = positive(5.0)
    move_timeout_factor: float = positive(3.0)
    move_timeout_margin_s: float = non_negative(15.0)
    worker_start_timeout_s: float = positive(30.0)


def dashboard_stop(host: str, timeout_s: float = 2.0) -> str:
    """Send ``stop`` to the UR dashboard server (port 29999) and return its reply (or why it
    failed). Halts the running program, i.e. the ur-rtde control script; the arm decelerates."""
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
            f = s.makefile("rwb")
            f.readline()  # "Connected: Universal Robots Dashboard Server"
            f.write(b"stop\n")
            f.flush()
            return f.readline().decode(errors="replace").strip() or "(no reply)"
    except OSError as e:
        return f"dashboard server at {host}:{DASHBOARD_PORT} unreachable ({e})"


# --------------------------------------------------------------------------- the arm


class URRtdeArm(RobotArm):
    """A UR5 through ur-rtde (or its dry run). See the module docstring for frames, the worker
    process and the dry run."""

    joint_names = list(UR5_JOINT_NAMES)

    def __init__(self, config: URRtdeConfig | None = None):
        """Connect (real) or set up the simulated state (dry run). Raises RobotError, naming the
        host, if the robot refuses or does not answer within ``connect_timeout_s``."""
        self.config = cfg = config or URRtdeConfig()
        self.tcp_offset = tuple(float(x) for x in cfg.tcp_offset)
        if len(self.tcp_offset) != 6 or len(cfg.home_q) != 6:
            raise ValueError("tcp_offset and home_q take 6 numbers each")
        if not cfg.connect_timeout_s > 0:
            raise ValueError(f"connect_timeout_s must be > 0, got {cfg.connect_timeout_s}")
        #: every command accepted, in order: {"cmd": "moveL", "pose": [6], "speed": .., "accel": ..},
        #: {"cmd": "moveJ", "q": [6], ...}, {"cmd": "stop"}
        self.command_log: list[dict] = []
        self._closed = False
        self._worker: RtdeWorker | None = None
        if cfg.dry_run:
            self._q = np.asarray(cfg.home_q, dtype=float)
            self._T = (
                pose_vector_to_transform(cfg.initial_pose)
                if cfg.initial_pose is not None
                else ur5_forward_kinematics(self._q, self.tcp_offset)
            )
            log.info("UR5 dry run (no robot): tool at %s, q %s", rounded(transform_to_pose_vector(self._T)),
                     rounded(self._q))
            return
        t0 = time.monotonic()
        self._worker = RtdeWorker(cfg.host, cfg.worker_start_timeout_s)
        try:
            self._worker.request("connect", cfg.connect_timeout_s, host=cfg.host, tcp_offset=list(self.tcp_offset))
        except WatchdogExpired:
            raise RobotError(
                f"the UR robot at {cfg.host} did not answer within the connect timeout of {cfg.connect_timeout_s} s "
                f"(connect_timeout_s; ur-rtde has no timeout of its own); is it on, reachable, and is the address "
                f"right?"
            ) from None
        except RobotError:
            self._worker.close(cfg.call_timeout_s)
            raise
        log.info("connected to the UR robot at %s in %.2f s, TCP %s", cfg.host, time.monotonic() - t0, self.tcp_offset)

    # ---- helpers

    @property
    def dry_run(self) -> bool:
        return self.config.dry_run

    def _call(self, op: str, timeout_s: float | None = None, **args: Any) -> Any:
        """One worker request; ``timeout_s`` defaults to ``call_timeout_s``."""
        self._check_open()
        assert self._worker is not None
        return self._worker.request(op, self.config.call_timeout_s if timeout_s is None else timeout_s, **args)

    def _check_open(self) -> None:
        if self._closed:
            raise RobotError(f"the connection to the UR robot at {self.config.host} is closed")

    def _record(self, entry: dict) -> None:
        self.command_log.append(entry)
        log.info("%s%s", "dry run: " if self.dry_run else "", entry)

    def _run_move(self, op: str, expected_s: float, what: str, **args: Any) -> None:
        """A blocking move in the worker, expected to take ``expected_s`` (s). If its watchdog
        expires or this thread is interrupted (Ctrl-C), the worker is gone and the arm may still
        be moving: ask the dashboard server to stop it."""
        timeout_s = self.config.move_timeout_factor * expected_s + self.config.move_timeout_margin_s
        try:
            self._call(op, timeout_s, **args)
        except WatchdogExpired:
            raise RobotError(
                f"the UR robot at {self.config.host}: {what} did not finish within {timeout_s:.1f} s (expected "
                f"{expected_s:.1f} s); the ur-rtde worker was killed and the connection closed; dashboard stop: "
                f"{dashboard_stop(self.config.host)}"
            ) from None
        except RobotError:
            raise
        except BaseException:
            log.error("interrupted during %s; dashboard stop: %s", what, dashboard_stop(self.config.host))
            raise

    def _validated_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise RobotError(f"moveJ target must be 6 finite joint angles (rad), got {q.tolist()}")
        if np.any(np.abs(q) > UR5_JOINT_LIMIT):
            raise RobotError(f"moveJ target {rounded(q)} rad leaves the joint range +-{UR5_JOINT_LIMIT:.4f} rad")
        return q

    # ---- queries

    def joint_positions(self) -> np.ndarray:
        """Current joint angles (6,), rad (dry run: the last commanded moveJ target)."""
        if self.dry_run:
            self._check_open()
            return self._q.copy()
        return np.asarray(self._call("actual_q"), dtype=float)

    def tool_pose(self) -> np.ndarray:
        """Current ``T_base_tool`` (4, 4) of the pusher tip (dry run: the last commanded pose)."""
        if self.dry_run:
            self._check_open()
            return self._T.copy()
        return pose_vector_to_transform(self._call("actual_tcp_pose"))

    def can_reach(self, T_base_tool: np.ndarray) -> tuple[bool, str]:
        """Workspace box, then (real robot) the controller's IK and safety-limit checks."""
        pose = transform_to_pose_vector(T_base_tool)
        try:
            self.config.workspace.check(T_base_tool, "target")
        except RobotError as e:
            return False, str(e)
        if self.dry_run:
            self._check_open()
            return True, "dry run: IK not checked"
        ok, reason = self._call("reach", pose=pose.tolist())
        return bool(ok), reason

    # ---- motion

    def move_linear(self, T_base_tool: np.ndarray, speed: float, accel: float) -> None:
        """Straight line to ``T_base_tool`` at ``speed`` (m/s) and ``accel`` (m/s^2); blocks."""
        self.config.limits.check_linear(speed, accel)
        pose = transform_to_pose_vector(T_base_tool)
        self.config.workspace.check(T_base_tool, "moveL target")
        entry = {"cmd": "moveL", "pose": pose.tolist(), "speed": float(speed), "accel": float(accel)}
        if self.dry_run:
            self._check_open()
            self._T = pose_vector_to_transform(pose)
            self._record(entry)
            return
        current = pose_vector_to_transform(self._call("actual_tcp_pose"))
        distance = float(np.linalg.norm(current[:3, 3] - pose[:3]))
        expected = _motion_time_s(distance, speed, accel)
        self._run_move("move_l", expected, f"moveL to {rounded(pose)}", pose=pose.tolist(), speed=float(speed),
                       accel=float(accel))
        self._record(entry)

    def move_joints(self, q: np.ndarray, speed: float, accel: float) -> None:
        """Joint-space move to ``q`` (6,) (rad) at ``speed`` (rad/s) and ``accel`` (rad/s^2) of the
        leading joint; blocks. The target's tool pose must lie in the workspace box (the path
        between is not checked)."""
        self.config.limits.check_joint(speed, accel)
        q = self._validated_q(q)
        entry = {"cmd": "moveJ", "q": q.tolist(), "speed": float(speed), "accel": float(accel)}
        if self.dry_run:
            self._check_open()
            T = ur5_forward_kinematics(q, self.tcp_offset)
            self.config.workspace.check(T, "moveJ target (nominal forward kinematics)")
            self._q, self._T = q, T
            self._record(entry)
            return
        T = pose_vector_to_transform(self._call("fk", q=q.tolist()))
        self.config.workspace.check(T, "moveJ target")
        current = np.asarray(self._call("actual_q"), dtype=float)
        expected = _motion_time_s(float(np.max(np.abs(q - current))), speed, accel)
        self._run_move("move_j", expected, f"moveJ to {rounded(q)}", q=q.tolist(), speed=float(speed),
                       accel=float(accel))
        self._record(entry)

    def stop(self) -> None:
        """Stop any motion now, best effort; never raises. Idle: ur-rtde ``stopL``/``stopJ``.
        While a move is in flight (another thread is blocked in it) or the worker is gone: the
        dashboard server's ``stop``."""
        if self.dry_run:
            if not self._closed:
                self._record({"cmd": "stop"})
            return
        if self._closed or self._worker is None:
            return
        try:
            if self._worker.alive:
                done = self._worker.request("stop", self.config.call_timeout_s, wait_s=0.2)
                if done is not BUSY:
                    self.command_log.append({"cmd": "stop"})
                    return
            reply = dashboard_stop(self.config.host)
            self.command_log.append({"cmd": "stop", "via": "dashboard", "reply": reply})
            log.warning("stop(): a move is in flight or ur-rtde is gone; dashboard stop on %s: %s", self.config.host,
                        reply)
        except RobotError as e:
            log.error("stop on the UR robot at %s failed: %s", self.config.host, e)

    def close(self) -> None:
        """``stopScript()`` and ``disconnect()`` both interfaces, end the worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._worker is not None:
            self._worker.close(self.config.call_timeout_s)
            log.info("disconnected from the UR robot at %s", self.config.host)

