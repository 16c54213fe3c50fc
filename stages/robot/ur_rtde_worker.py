"""The worker process that owns the ur-rtde objects of a :class:`~stages.robot.ur_rtde_arm.URRtdeArm`,
and the pipe protocol to it (one JSON line per request and per reply).

Why ur-rtde runs in a worker process
    The ur-rtde 1.6.5 Python bindings keep the GIL inside their blocking C++ calls. Against a
    host that accepts TCP on the RTDE port (30004) but never answers, ``RTDEControlInterface``
    and ``RTDEReceiveInterface`` block in the RTDE protocol-version handshake for minutes, with
    no timeout option, and *no other Python thread of the process runs meanwhile*: a watchdog
    thread (daemon or not) never gets to fire, ``Thread.join(timeout)`` never returns. So the
    ur-rtde objects live in a child process (``python -c`` running ``_worker_main`` below) that
    the arm's process talks to over pipes. Every request has a deadline (the connect timeout,
    ``call_timeout_s``, or an estimate of the move's duration plus a margin); when one passes,
    the worker is killed (SIGKILL works while it holds its GIL), the arm is marked dead and
    ``RobotError`` names the host. A backstop ``alarm()`` in the worker kills it too if the
    parent died without killing it, and the worker exits on its own when its stdin closes.
    ur-rtde's own console chatter goes to stderr.

POSIX only (``select`` on pipes, ``alarm``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path
from typing import Any

from stages.robot.interface import RobotError
from stages.robot.ur5_kinematics import rounded

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- parent side

#: what ``RtdeWorker.request`` returns when another request is still in flight
BUSY = object()


class WatchdogExpired(RobotError):
    """A worker request passed its deadline; the worker has been killed."""


class RtdeWorker:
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
            [sys.executable, "-c", "from stages.robot.ur_rtde_worker import _worker_main; _worker_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=root, close_fds=True,
        )
        self._finalizer = weakref.finalize(self, _shutdown_process, self.proc)
        try:
            hello = self._read(time.monotonic() + start_timeout_s)
        except TimeoutError:
            self.kill("the ur-rtde worker process did not start")
            raise RobotError(
                f"the ur-rtde worker process for {host} did not start within {start_timeout_s} s"
            ) from None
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
        it failed, ``WatchdogExpired`` (worker killed) if no reply came within ``timeout_s``.
        With ``wait_s``, returns ``BUSY`` if another request (a move) is still in flight after
        waiting that long (s) for it."""
        if not self._lock.acquire(timeout=-1 if wait_s is None else wait_s):
            return BUSY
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
                raise WatchdogExpired(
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


# --------------------------------------------------------------------------- worker side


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
        if (hasattr(self.ctrl, "getInverseKinematicsHasSolution")
                and not self.ctrl.getInverseKinematicsHasSolution(pose)):
            return False, (f"no inverse kinematics solution for {rounded(pose)} "
                           "(controller's getInverseKinematicsHasSolution)")
        if not self.ctrl.isPoseWithinSafetyLimits(pose):
            return False, f"{rounded(pose)} violates the controller's safety limits (isPoseWithinSafetyLimits)"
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
            raise RuntimeError(
                f"the UR robot at {self.host}: {what} raised {type(e).__name__}: {e} ({self._status()})"
            ) from None
        if not ok:
            raise RuntimeError(
                f"the UR robot at {self.host} refused or failed {what}: returned False ({self._status()})"
            )

    def move_l(self, pose: list[float], speed: float, accel: float) -> None:
        self._connected()
        ok, reason = self._reach(pose)
        if not ok:
            raise RuntimeError(f"the UR robot at {self.host} cannot reach the moveL target: {reason}")
        self._command(f"moveL to {rounded(pose)} at {speed} m/s, {accel} m/s^2", self.ctrl.moveL, pose, speed, accel)

    def move_j(self, q: list[float], speed: float, accel: float) -> None:
        self._connected()
        if not self.ctrl.isJointsWithinSafetyLimits(q):
            raise RuntimeError(
                f"the UR robot at {self.host}: moveJ target {rounded(q)} rad violates the controller's safety limits "
                "(isJointsWithinSafetyLimits)"
            )
        self._command(f"moveJ to {rounded(q)} rad at {speed} rad/s, {accel} rad/s^2", self.ctrl.moveJ, q, speed, accel)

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
