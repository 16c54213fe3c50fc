"""URRtdeArm: pose conversions, connection failures against real ur-rtde (loopback only), dry run.

No robot exists here and nothing is mocked: the refused and hanging connections are real
ur-rtde connects to loopback addresses; the hanging host is a TCP server in this test that
accepts on the RTDE port and never answers.
"""

from __future__ import annotations

import ipaddress
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from stages.geometry.transforms import make_transform, rotvec_to_matrix
from stages.robot.interface import MotionLimits, RobotError, Workspace, WorkspaceViolation
from stages.robot.ur5_kinematics import (UR5_HOME_Q, pose_vector_to_transform, transform_to_pose_vector,
                                         ur5_forward_kinematics)
from stages.robot.ur_rtde_arm import RTDE_PORT, URRtdeArm, URRtdeConfig, dashboard_stop

REPO = Path(__file__).resolve().parents[1]


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _assert_loopback(host: str) -> None:
    assert ipaddress.ip_address(host).is_loopback, f"tests must only ever connect to loopback, not {host}"


def _worker_children() -> list[int]:
    """Live ur-rtde worker processes that are children of this process (Linux /proc)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == os.getpid() and fields[0] != "Z":
                cmd = (stat.parent / "cmdline").read_bytes()
                if b"_worker_main" in cmd:
                    pids.append(int(stat.parent.name))
        except (OSError, IndexError, ValueError):
            continue
    return pids


# --------------------------------------------------------------------------- conversions


def test_pose_vector_round_trips_random_rotations():
    rng = np.random.default_rng(0)
    for _ in range(300):
        T = make_transform(_random_rotation(rng), rng.uniform(-1, 1, 3))
        p = transform_to_pose_vector(T)
        assert p.shape == (6,)
        assert np.linalg.norm(p[3:]) <= math.pi + 1e-12
        np.testing.assert_allclose(pose_vector_to_transform(p), T, atol=1e-9)
        # and the other way round (rotation vectors of norm < pi are unique)
        np.testing.assert_allclose(transform_to_pose_vector(pose_vector_to_transform(p)), p, atol=1e-9)


def test_pose_vector_known_values_and_180_degrees():
    np.testing.assert_allclose(transform_to_pose_vector(np.eye(4)), np.zeros(6), atol=1e-12)
    Rz90 = rotvec_to_matrix([0, 0, math.pi / 2])
    np.testing.assert_allclose(Rz90, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(transform_to_pose_vector(make_transform(Rz90, [1, 2, 3])), [1, 2, 3, 0, 0, math.pi / 2],
                               atol=1e-12)
    # tool pointing down (180 degrees about x), the usual poking orientation, and other 180s
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, -2, 3], [-1, 1, 0.5]):
        k = np.asarray(axis, float) / np.linalg.norm(axis)
        T = make_transform(rotvec_to_matrix(k * math.pi), [0.4, -0.1, 0.2])
        p = transform_to_pose_vector(T)
        assert np.linalg.norm(p[3:]) == pytest.approx(math.pi, abs=1e-9)
        assert abs(abs(float(np.dot(p[3:] / math.pi, k))) - 1) < 1e-9  # +k or -k: the same rotation
        np.testing.assert_allclose(pose_vector_to_transform(p), T, atol=1e-9)
    # just short of 180 degrees
    k = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for eps in (1e-4, 1e-7, 1e-10):
        p = np.concatenate([[0.1, 0.2, 0.3], k * (math.pi - eps)])
        np.testing.assert_allclose(transform_to_pose_vector(pose_vector_to_transform(p)), p, atol=1e-9)
    # and tiny rotations are not rounded to zero
    for angle in (1e-6, 1e-10):  # (rotvec_to_matrix treats < 1e-12 rad as identity)
        p = np.concatenate([[0.1, 0.2, 0.3], k * angle])
        np.testing.assert_allclose(transform_to_pose_vector(pose_vector_to_transform(p)), p, atol=1e-15)


def test_pose_vector_rejects_non_rigid_input():
    with pytest.raises(ValueError):
        transform_to_pose_vector(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError):
        transform_to_pose_vector(np.diag([-1.0, 1.0, 1.0, 1.0]))  # a reflection
    with pytest.raises(ValueError):
        transform_to_pose_vector(np.eye(3))
    with pytest.raises(ValueError):
        pose_vector_to_transform([0, 0, 0, 0, 0])
    with pytest.raises(ValueError):
        pose_vector_to_transform([0, 0, float("nan"), 0, 0, 0])


def test_nominal_forward_kinematics():
    # the well-known UR5 zero configuration: arm stretched out along -x of the base
    T0 = ur5_forward_kinematics(np.zeros(6))
    np.testing.assert_allclose(T0[:3, 3], [-0.81725, -0.19145, 0.089159 - 0.09465], atol=1e-9)
    # the TCP offset is applied in the flange frame
    offset = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)
    T = ur5_forward_kinematics(UR5_HOME_Q, offset)
    flange = ur5_forward_kinematics(UR5_HOME_Q)
    np.testing.assert_allclose(T[:3, 3], flange[:3, 3] + 0.15 * flange[:3, 2], atol=1e-12)
    assert flange[2, 2] < -0.99  # home: tool z points down


# --------------------------------------------------------------------------- import hygiene


def test_importing_and_dry_run_never_load_ur_rtde():
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from stages.robot.ur_rtde_arm import URRtdeArm, URRtdeConfig\n"
        "from stages.robot.ur5_kinematics import pose_vector_to_transform\n"
        "assert 'rtde_control' not in sys.modules and 'rtde_receive' not in sys.modules\n"
        "arm = URRtdeArm(URRtdeConfig(dry_run=True))\n"
        "arm.move_linear(pose_vector_to_transform([0.4, 0.1, 0.2, 3.14159, 0, 0]), 0.1, 0.2)\n"
        "arm.close()\n"
        "assert 'rtde_control' not in sys.modules and 'rtde_receive' not in sys.modules, sorted(sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 0, proc.stderr


# --------------------------------------------------------------------------- connection failures


@pytest.mark.timeout(30)
def test_refused_connection_raises_quickly():
    host = "127.0.0.1"
    _assert_loopback(host)
    for port in (RTDE_PORT, 30001, 30002, 30003, 29999):
        try:
            socket.create_connection((host, port), timeout=0.5).close()
        except OSError:
            continue
        pytest.skip(f"something listens on {host}:{port}; this test needs a refused RTDE connection")
    t0 = time.monotonic()
    with pytest.raises(RobotError) as err:
        URRtdeArm(URRtdeConfig(host=host, connect_timeout_s=3))
    elapsed = time.monotonic() - t0
    msg = str(err.value)
    assert host in msg
    assert "refused" in msg and "Could not connect" in msg  # ur-rtde's own text is kept
    assert elapsed < 5.0, f"refused connection took {elapsed:.2f} s"
    assert not _worker_children()
    print(f"refused connection failed after {elapsed:.3f} s: {msg}")


class _SilentServer:
    """Accepts TCP connections on ``host:port`` and never sends a byte."""

    def __init__(self, host: str, port: int):
        _assert_loopback(host)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.sock.listen(16)
        self.sock.settimeout(0.1)
        self.accepted: list[socket.socket] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            self.accepted.append(conn)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for c in self.accepted:
            c.close()
        self.sock.close()


@pytest.mark.timeout(30)
def test_hanging_host_times_out():
    host = "127.0.0.2"  # a loopback address (127.0.0.0/8) that nothing else uses
    try:
        # both ur-rtde interfaces connect to the RTDE port first and wait there for the
        # protocol-version reply; the dashboard (29999) and script ports come later
        server = _SilentServer(host, RTDE_PORT)
    except OSError as e:
        pytest.skip(
            f"cannot listen on {host}:{RTDE_PORT} ({e}); ur-rtde 1.6.5 takes no RTDE port argument "
            "(RTDEControlInterface(hostname, frequency, flags, ur_cap_port, rt_priority)), so there is no "
            "127.0.0.1 + free-port fallback"
        )
    try:
        t0 = time.monotonic()
        with pytest.raises(RobotError) as err:
            URRtdeArm(URRtdeConfig(host=host, connect_timeout_s=2))
        elapsed = time.monotonic() - t0
    finally:
        server.close()
    msg = str(err.value)
    assert host in msg
    assert "timeout" in msg and "2 s" in msg
    assert server.accepted, "ur-rtde never connected to the silent server"
    assert 2.0 <= elapsed < 4.0, f"hanging host took {elapsed:.2f} s"
    assert not _worker_children(), "the hung ur-rtde worker was not killed"
    print(f"hanging host failed after {elapsed:.3f} s: {msg}")


@pytest.mark.timeout(30)
def test_dashboard_stop_protocol():
    host = "127.0.0.2"
    _assert_loopback(host)
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        srv.bind((host, 29999))
    except OSError as e:
        srv.close()
        pytest.skip(f"cannot listen on {host}:29999 ({e})")
    srv.listen(1)
    srv.settimeout(5)
    got: list[bytes] = []

    def serve() -> None:
        try:
            conn, _ = srv.accept()
        except OSError:
            return
        with conn:
            f = conn.makefile("rwb")
            f.write(b"Connected: Universal Robots Dashboard Server\n")
            f.flush()
            got.append(f.readline())
            f.write(b"Stopped\n")
            f.flush()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        assert dashboard_stop(host, timeout_s=2) == "Stopped"
    finally:
        th.join(timeout=2)
        srv.close()
    assert got == [b"stop\n"]
    # nothing listening: a reason, not an exception
    assert "unreachable" in dashboard_stop(host, timeout_s=1)


# --------------------------------------------------------------------------- dry run

DOWN = rotvec_to_matrix([math.pi, 0, 0])  # tool z pointing down


@pytest.fixture
def dry() -> URRtdeArm:
    arm = URRtdeArm(URRtdeConfig(dry_run=True, workspace=Workspace(), limits=MotionLimits()))
    yield arm
    arm.close()


def test_dry_run_logs_valid_moves(dry: URRtdeArm):
    T1 = make_transform(DOWN, [0.4, 0.1, 0.2])
    dry.move_linear(T1, 0.1, 0.3)
    R2 = rotvec_to_matrix([0.2, -2.9, 0.1])
    T2 = make_transform(R2, [0.55, -0.2, 0.05])
    dry.move_linear(T2, 0.25, 0.5)  # exactly at the limits is allowed
    assert [e["cmd"] for e in dry.command_log] == ["moveL", "moveL"]
    e1, e2 = dry.command_log
    np.testing.assert_allclose(e1["pose"][:3], [0.4, 0.1, 0.2], atol=1e-12)
    assert np.linalg.norm(e1["pose"][3:]) == pytest.approx(math.pi)
    np.testing.assert_allclose(pose_vector_to_transform(e1["pose"]), T1, atol=1e-9)
    np.testing.assert_allclose(e2["pose"], [0.55, -0.2, 0.05, 0.2, -2.9, 0.1], atol=1e-9)
    assert (e1["speed"], e1["accel"], e2["speed"], e2["accel"]) == (0.1, 0.3, 0.25, 0.5)
    assert all(isinstance(x, float) for x in e1["pose"])
    np.testing.assert_allclose(dry.tool_pose(), T2, atol=1e-9)
    assert dry.can_reach(T1) == (True, "dry run: IK not checked")


def test_dry_run_rejects_and_does_not_log(dry: URRtdeArm):
    inside = make_transform(DOWN, [0.4, 0.0, 0.2])
    dry.move_linear(inside, 0.1, 0.3)
    outside = make_transform(DOWN, [1.5, 0.0, 0.2])
    with pytest.raises(WorkspaceViolation, match="moveL target"):
        dry.move_linear(outside, 0.1, 0.3)
    ok, why = dry.can_reach(outside)
    assert not ok and "workspace" in why
    with pytest.raises(RobotError, match="exceeds the limits"):
        dry.move_linear(inside, 1.0, 0.3)  # too fast
    with pytest.raises(RobotError, match="exceeds the limits"):
        dry.move_linear(inside, 0.1, 5.0)  # too hard
    with pytest.raises(RobotError, match="exceeds the limits"):
        dry.move_joints(np.array([math.pi, -1.57, 1.57, -1.57, -1.57, 0]), 3.0, 1.0)
    with pytest.raises(RobotError, match="6 finite"):
        dry.move_joints(np.zeros(5), 0.5, 0.5)
    with pytest.raises(RobotError, match="joint range"):
        dry.move_joints(np.array([7.0, -1.57, 1.57, -1.57, -1.57, 0]), 0.5, 0.5)
    assert len(dry.command_log) == 1
    np.testing.assert_allclose(dry.tool_pose(), inside, atol=1e-12)


def test_dry_run_joint_moves_follow_forward_kinematics(dry: URRtdeArm):
    np.testing.assert_allclose(dry.joint_positions(), UR5_HOME_Q)
    np.testing.assert_allclose(dry.tool_pose(), ur5_forward_kinematics(UR5_HOME_Q, (0, 0, 0.15, 0, 0, 0)), atol=1e-12)
    q = np.array([math.pi, -1.57, 1.57, -1.57, -1.57, 0.0])  # home turned to face +x: in the box
    dry.move_joints(q, 0.5, 1.0)
    np.testing.assert_allclose(dry.joint_positions(), q)
    T = dry.tool_pose()
    np.testing.assert_allclose(T, ur5_forward_kinematics(q, (0, 0, 0.15, 0, 0, 0)), atol=1e-12)
    assert dry.command_log[-1] == {"cmd": "moveJ", "q": q.tolist(), "speed": 0.5, "accel": 1.0}
    # home itself puts the tool at x = -0.49 m, outside the default box: refused
    with pytest.raises(WorkspaceViolation, match="moveJ target"):
        dry.move_joints(np.array(UR5_HOME_Q), 0.5, 1.0)
    # a moveL leaves q as it was (no IK in the dry run)
    dry.move_linear(make_transform(DOWN, [0.3, 0.0, 0.3]), 0.2, 0.4)
    np.testing.assert_allclose(dry.joint_positions(), q)


def test_dry_run_initial_pose_stop_and_close():
    start = (0.3, 0.0, 0.4, math.pi, 0.0, 0.0)
    arm = URRtdeArm(URRtdeConfig(dry_run=True, initial_pose=start))
    np.testing.assert_allclose(transform_to_pose_vector(arm.tool_pose()), start, atol=1e-12)
    arm.stop()
    assert arm.command_log == [{"cmd": "stop"}]
    with arm:
        pass
    arm.close()  # idempotent
    with pytest.raises(RobotError, match="closed"):
        arm.move_linear(make_transform(DOWN, [0.3, 0.0, 0.3]), 0.1, 0.1)
    with pytest.raises(RobotError, match="closed"):
        arm.tool_pose()
    arm.stop()  # no-op, never raises
