"""A real UR5 through ur-rtde, behind the same ``RobotArm`` interface as the simulator.

Frames and units
    Everything is in the robot controller's base frame (the frame ``getActualTCPPose`` reports
    in; note that it is rotated 180 degrees about z from ROS' ``base_link``). Metres, radians,
    m/s, m/s^2, rad/s, rad/s^2. The interface speaks 4x4 ``T_base_tool``; ur-rtde speaks pose
    vectors ``[x, y, z, rx, ry, rz]`` (position in m, axis-angle rotation vector in rad):
    ``transform_to_pose_vector`` / ``pose_vector_to_transform`` convert. The tool frame is the
    tip of the cylinder pusher, set on the controller as the TCP (``URRtdeConfig.tcp_offset``,
    relative to the flange).

Why ur-rtde runs in a worker process
    The ur-rtde 1.6.5 Python bindings keep the GIL inside their blocking C++ calls. Against a
    host that accepts TCP on the RTDE port (30004) but never answers, ``RTDEControlInterface``
    and ``RTDEReceiveInterface`` block in the RTDE protocol-version handshake for minutes, with
    no timeout option, and *no other Python thread of the process runs meanwhile*: a watchdog
    thread (daemon or not) never gets to fire, ``Thread.join(timeout)`` never returns. So the
    ur-rtde objects live in a child process (``python -c`` running ``_worker_main`` below) that
    this process talks to over pipes, one JSON line per request and per reply. Every request
    has a deadline (the connect timeout, ``call_timeout_s``, or an estimate of the move's
    duration plus a margin); when one passes, the worker is killed (SIGKILL works while it
    holds its GIL), the arm is marked dead and ``RobotError`` names the host. A backstop
    ``alarm()`` in the worker kills it too if this process died without killing it, and the
    worker exits on its own when its stdin closes. ur-rtde's own console chatter goes to
    stderr.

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

import json
import logging
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from stages.geometry.transforms import matrix_to_rotvec, rotvec_to_matrix
from stages.robot.interface import MotionLimits, RobotArm, RobotError, Workspace

log = logging.getLogger(__name__)

#: joint order of every joint vector (the controller's order, base to wrist 3)
UR5_JOINT_NAMES = [
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
]
#: a common UR5 home: arm up and bent, tool pointing down (rad)
UR5_HOME_Q = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
#: UR joint range, every joint (rad)
UR5_JOINT_LIMIT = 2 * math.pi

RTDE_PORT = 30004  # the port both ur-rtde interfaces connect to first (then 30001-30003 for the script)
DASHBOARD_PORT = 29999

# Nominal UR5 (CB3) Denavit-Hartenberg parameters (m, rad), base -> flange. They agree with
# example-robot-data's ur5_robot.urdf (``base`` -> ``tool0``) to 1e-11 m. The real controller
# uses its own calibrated kinematics; these serve only the dry run.
_UR5_DH_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
_UR5_DH_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
_UR5_DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


# --------------------------------------------------------------------------- pose conversion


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
    there (an exact 180-degree rotation comes back ~4e-8 rad short, angles below 1e-9 rad as 0),
    and near 180 degrees it may return the opposite axis. Its axis is kept; the angle comes
    from ``atan2(sin, cos)`` and the axis sign from ``sin(angle) * axis``, the skew part of R.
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
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d], [0, 0, 0, 1.0]])
    return T @ pose_vector_to_transform(tcp_offset)


def _motion_time_s(distance: float, speed: float, accel: float) -> float:
    """Duration (s) of a trapezoidal-profile move over ``distance`` at ``speed``/``accel``."""
    distance = abs(distance)
    if distance >= speed * speed / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


def _fmt(v: Sequence[float]) -> list[float]:
    return [round(float(x), 5) for x in v]


# --------------------------------------------------------------------------- config


@dataclass
class URRtdeConfig:
    """How to reach and drive the UR5.

    ``connect_timeout_s`` bounds connecting both RTDE interfaces and setting the TCP (the
    worker interpreter's start, normally ~0.1 s, is bounded separately by
    ``worker_start_timeout_s``). ``call_timeout_s`` bounds every non-motion call; a move may take
    its estimated duration times ``move_timeout_factor`` plus ``move_timeout_margin_s``.
    """

    host: str = "192.168.1.10"
    connect_timeout_s: float = 5.0
    #: the pusher tip relative to the flange, [x, y, z, rx, ry, rz] (m, rad)
    tcp_offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)
    dry_run: bool = False
    workspace: Workspace = field(default_factory=Workspace)
    limits: MotionLimits = field(default_factory=MotionLimits)
    #: dry run: the initial joint angles (rad)
    home_q: tuple[float, float, float, float, float, float] = UR5_HOME_Q
    #: dry run: the initial tool pose vector (m, rad); None: forward kinematics of ``home_q``
    initial_pose: tuple[float, float, float, float, float, float] | None = None
    call_timeout_s: float = 5.0
    move_timeout_factor: float = 3.0
    move_timeout_margin_s: float = 15.0
    worker_start_timeout_s: float = 30.0


# --------------------------------------------------------------------------- worker (parent side)


class _WatchdogExpired(RobotError):
    """A worker request passed its deadline; the worker has been killed."""


class _Worker:
    """The child process that owns the ur-rtde objects, and the pipe protocol to it."""

    def __init__(self, host: str, start_timeout_s: float):
        self.host = host
        self.dead_reason: str | None = None
        self._lock = threading.Lock()
        self._buf = b""
        self._next_id = 0
        root = str(Path(__file__).resolve().parents[2])  # the folder holding the `stages` package
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from stages.robot.ur_rtde_arm import _worker_main; _worker_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=root, close_fds=True,
        )
        self._finalizer = weakref.finalize(self, _shutdown_process, self.proc)
        try:
            hello = self._read(time.monotonic() + start_timeout_s)
        except TimeoutError:
            self.kill("the ur-rtde worker process did not start")
            raise RobotError(f"the ur-rtde worker process for {host} did not start within {start_timeout_s} s") from None
        if hello.get("event") != "started":
            self.kill("protocol error")
            raise RobotError(f"the ur-rtde worker process for {host} sent {hello!r} instead of starting")

    @property
    def alive(self) -> bool:
        return self.dead_reason is None and self.proc.poll() is None

    def _read(self, deadline: float) -> dict:
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError
            ready, _, _ = select.select([fd], [], [], remaining)
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    code = self.proc.wait(timeout=5)
                    self.kill(f"the ur-rtde worker process exited ({code})")
                    raise RobotError(
                        f"the ur-rtde worker process for the UR robot at {self.host} exited with code {code} "
                        "(its stderr is above)"
                    )
                self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return json.loads(line)

    def request(self, op: str, timeout_s: float, wait_s: float | None = None, **args: Any) -> Any:
        """Run ``op`` in the worker and return its value; RobotError with the worker's message if
        it failed, ``_WatchdogExpired`` (worker killed) if no reply came within ``timeout_s``.
        With ``wait_s``, returns ``_BUSY`` if another request (a move) is still in flight after
        waiting that long (s) for it."""
        if not self._lock.acquire(timeout=-1 if wait_s is None else wait_s):
            return _BUSY
        try:
            if not self.alive:
                raise RobotError(f"no connection to the UR robot at {self.host}: {self.dead_reason or 'worker exited'}")
            self._next_id += 1
            rid = self._next_id
            msg = {"id": rid, "op": op, "args": args, "alarm_s": math.ceil(timeout_s) + 5}
            try:
                self.proc.stdin.write(json.dumps(msg).encode() + b"\n")
                self.proc.stdin.flush()
            except OSError as e:
                self.kill(f"lost the worker pipe ({e})")
                raise RobotError(f"lost the ur-rtde worker process for the UR robot at {self.host} ({e})") from None
            try:
                reply = self._read(time.monotonic() + timeout_s)
            except TimeoutError:
                self.kill(f"{op} got no answer within {timeout_s:.1f} s")
                raise _WatchdogExpired(
                    f"the UR robot at {self.host} did not answer {op} within {timeout_s:.1f} s; "
                    "the ur-rtde worker was killed and the connection closed"
                ) from None
            except BaseException:  # KeyboardInterrupt etc.: the reply would arrive out of step
                self.kill(f"interrupted during {op}")
                raise
            if reply.get("id") != rid:
                self.kill("protocol error")
                raise RobotError(f"ur-rtde worker for {self.host}: reply {reply!r} does not answer request {rid}")
            if not reply["ok"]:
                raise RobotError(reply["error"])
            return reply["value"]
        finally:
            self._lock.release()

    def kill(self, reason: str) -> None:
        if self.dead_reason is None:
            self.dead_reason = reason
        if self.proc.poll() is None:
            self.proc.kill()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                log.error("ur-rtde worker pid %d did not die after SIGKILL", self.proc.pid)
        self._finalizer.detach()
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def close(self, timeout_s: float) -> None:
        """Ask the worker to stop the script and disconnect, then end it."""
        if not self.alive:
            self.kill(self.dead_reason or "closed")
            return
        try:
            self.request("close", timeout_s)
        except RobotError as e:
            log.warning("closing the connection to the UR robot at %s: %s", self.host, e)
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=2)
        except (OSError, subprocess.TimeoutExpired):
            pass
        self.kill("closed")


_BUSY = object()


def _shutdown_process(proc: subprocess.Popen) -> None:
    """Finalizer for a worker whose arm was never closed: let it disconnect, else kill it."""
    if proc.poll() is not None:
        return
    try:
        proc.stdin.write(b'{"id": -1, "op": "close", "args": {}, "alarm_s": 5}\n')
        proc.stdin.close()
        proc.wait(timeout=2)
    except (OSError, ValueError, subprocess.TimeoutExpired):
        pass
    if proc.poll() is None:
        proc.kill()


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
        self._worker: _Worker | None = None
        if cfg.dry_run:
            self._q = np.asarray(cfg.home_q, dtype=float)
            self._T = (
                pose_vector_to_transform(cfg.initial_pose)
                if cfg.initial_pose is not None
                else ur5_forward_kinematics(self._q, self.tcp_offset)
            )
            log.info("UR5 dry run (no robot): tool at %s, q %s", _fmt(transform_to_pose_vector(self._T)), _fmt(self._q))
            return
        t0 = time.monotonic()
        self._worker = _Worker(cfg.host, cfg.worker_start_timeout_s)
        try:
            self._worker.request("connect", cfg.connect_timeout_s, host=cfg.host, tcp_offset=list(self.tcp_offset))
        except _WatchdogExpired:
            raise RobotError(
                f"the UR robot at {cfg.host} did not answer within the connect timeout of {cfg.connect_timeout_s} s "
                f"(connect_timeout_s; ur-rtde has no timeout of its own); is it on, reachable, and is the address right?"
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
        except _WatchdogExpired:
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
            raise RobotError(f"moveJ target {_fmt(q)} rad leaves the joint range +-{UR5_JOINT_LIMIT:.4f} rad")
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
        self._run_move("move_l", expected, f"moveL to {_fmt(pose)}", pose=pose.tolist(), speed=float(speed), accel=float(accel))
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
        self._run_move("move_j", expected, f"moveJ to {_fmt(q)}", q=q.tolist(), speed=float(speed), accel=float(accel))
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
                if done is not _BUSY:
                    self.command_log.append({"cmd": "stop"})
                    return
            reply = dashboard_stop(self.config.host)
            self.command_log.append({"cmd": "stop", "via": "dashboard", "reply": reply})
            log.warning("stop(): a move is in flight or ur-rtde is gone; dashboard stop on %s: %s", self.config.host, reply)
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


# --------------------------------------------------------------------------- worker (child side)


class _RtdeServer:
    """Runs in the worker process; owns the ur-rtde interfaces. Each method is one request;
    a raised exception's text goes back verbatim as the RobotError message."""

    def __init__(self) -> None:
        self.host = "?"
        self.ctrl: Any = None
        self.recv: Any = None
        self.tcp: list[float] = []

    def connect(self, host: str, tcp_offset: list[float]) -> dict:
        import rtde_control
        import rtde_receive

        self.host, self.tcp = host, list(tcp_offset)
        for name, make in (("RTDEControlInterface", rtde_control.RTDEControlInterface),
                           ("RTDEReceiveInterface", rtde_receive.RTDEReceiveInterface)):
            try:
                obj = make(host)
            except Exception as e:
                raise RuntimeError(
                    f"the UR robot at {host} did not answer or refused the connection ({name}: {e})"
                ) from None
            if name == "RTDEControlInterface":
                self.ctrl = obj
            else:
                self.recv = obj
        if not self.ctrl.setTcp(self.tcp):
            raise RuntimeError(f"the UR robot at {host} refused setTcp({self.tcp})")
        return {"ik_check": hasattr(self.ctrl, "getInverseKinematicsHasSolution")}

    def _connected(self) -> None:
        c = bool(self.ctrl is not None and self.ctrl.isConnected())
        r = bool(self.recv is not None and self.recv.isConnected())
        if not (c and r):
            raise RuntimeError(
                f"lost the connection to the UR robot at {self.host} (RTDE control connected: {c}, receive: {r})"
            )

    def _status(self) -> str:
        try:
            return (
                f"robot mode {self.recv.getRobotMode()}, safety mode {self.recv.getSafetyMode()}, "
                f"protective stop {self.recv.isProtectiveStopped()}, emergency stop {self.recv.isEmergencyStopped()}, "
                f"control script running {self.ctrl.isProgramRunning()}"
            )
        except Exception as e:  # status is only for the message
            return f"status unavailable: {e}"

    def _reach(self, pose: list[float]) -> tuple[bool, str]:
        if hasattr(self.ctrl, "getInverseKinematicsHasSolution") and not self.ctrl.getInverseKinematicsHasSolution(pose):
            return False, f"no inverse kinematics solution for {_fmt(pose)} (controller's getInverseKinematicsHasSolution)"
        if not self.ctrl.isPoseWithinSafetyLimits(pose):
            return False, f"{_fmt(pose)} violates the controller's safety limits (isPoseWithinSafetyLimits)"
        return True, "reachable (controller IK and safety limits checked)"

    def reach(self, pose: list[float]) -> tuple[bool, str]:
        self._connected()
        return self._reach(pose)

    def actual_q(self) -> list[float]:
        self._connected()
        return list(self.recv.getActualQ())

    def actual_tcp_pose(self) -> list[float]:
        self._connected()
        return list(self.recv.getActualTCPPose())

    def fk(self, q: list[float]) -> list[float]:
        self._connected()
        return list(self.ctrl.getForwardKinematics(q, self.tcp))

    def _command(self, what: str, fn: Any, *args: Any) -> None:
        try:
            ok = fn(*args)
        except Exception as e:
            raise RuntimeError(f"the UR robot at {self.host}: {what} raised {type(e).__name__}: {e} ({self._status()})") from None
        if not ok:
            raise RuntimeError(f"the UR robot at {self.host} refused or failed {what}: returned False ({self._status()})")

    def move_l(self, pose: list[float], speed: float, accel: float) -> None:
        self._connected()
        ok, reason = self._reach(pose)
        if not ok:
            raise RuntimeError(f"the UR robot at {self.host} cannot reach the moveL target: {reason}")
        self._command(f"moveL to {_fmt(pose)} at {speed} m/s, {accel} m/s^2", self.ctrl.moveL, pose, speed, accel)

    def move_j(self, q: list[float], speed: float, accel: float) -> None:
        self._connected()
        if not self.ctrl.isJointsWithinSafetyLimits(q):
            raise RuntimeError(
                f"the UR robot at {self.host}: moveJ target {_fmt(q)} rad violates the controller's safety limits "
                "(isJointsWithinSafetyLimits)"
            )
        self._command(f"moveJ to {_fmt(q)} rad at {speed} rad/s, {accel} rad/s^2", self.ctrl.moveJ, q, speed, accel)

    def stop(self) -> None:
        errors = []
        for name in ("stopL", "stopJ"):
            try:
                getattr(self.ctrl, name)()
            except Exception as e:
                errors.append(f"{name}: {e}")
        if errors:
            raise RuntimeError(f"the UR robot at {self.host}: stop failed ({'; '.join(errors)})")

    def close(self) -> None:
        for obj, names in ((self.ctrl, ("stopScript", "disconnect")), (self.recv, ("disconnect",))):
            for name in names:
                if obj is not None:
                    try:
                        getattr(obj, name)()
                    except Exception as e:
                        print(f"ur-rtde worker: {name} on {self.host} failed: {e}", file=sys.stderr)
        self.ctrl = self.recv = None


def _worker_main() -> None:
    """Entry point of the worker process: requests on stdin, replies on the original stdout."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what Ctrl-C means
    out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)  # ur-rtde prints to stdout; keep the reply channel clean

    def send(obj: dict) -> None:
        out.write(json.dumps(obj).encode() + b"\n")

    server = _RtdeServer()
    send({"event": "started"})
    try:
        while True:
            line = sys.stdin.buffer.readline()
            if not line:
                break  # the parent is gone
            msg = json.loads(line)
            op = msg["op"]
            # SIGALRM's default action ends the process even while ur-rtde holds the GIL: a
            # backstop in case the parent died without killing a hung worker
            signal.alarm(int(msg.get("alarm_s", 0)))
            try:
                fn = getattr(server, op) if not op.startswith("_") else None
                if fn is None:
                    raise RuntimeError(f"unknown worker op {op!r}")
                reply = {"id": msg["id"], "ok": True, "value": fn(**msg.get("args", {}))}
            except Exception as e:
                reply = {"id": msg["id"], "ok": False, "error": str(e) or type(e).__name__}
            signal.alarm(0)
            send(reply)
            if op == "close":
                return
    finally:
        server.close()
