"""Per-artifact locks: an OS file lock (``flock``) plus a record of who holds it.

The kernel releases a ``flock`` when its process dies, so a lock left by a ``kill -9``-ed
run is free for the next one; the holder record it left behind tells the next holder that
it took over from a dead process. While a lock is busy, the record names the holder (pid,
host, command, since when) for the waiting process to report.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipeline.errors import LockTimeout


@dataclass
class Holder:
    pid: int
    host: str
    since: float
    command: str

    def describe(self) -> str:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.since))
        return f"pid {self.pid} on {self.host} since {when} ({self.command})"


def _me() -> Holder:
    return Holder(os.getpid(), socket.gethostname(), time.time(), " ".join(sys.argv)[:200] or "python")


def _read_holder(fd: int) -> Holder | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        raw = os.read(fd, 4096)
        return Holder(**json.loads(raw)) if raw.strip() else None
    except (OSError, ValueError, TypeError):
        return None


class FileLock:
    """An exclusive lock on ``path`` (created if missing). Use as a context manager."""

    def __init__(self, path: Path, timeout_s: float = 600.0, on_wait: Callable[[str], None] | None = None):
        self.path = Path(path)
        self.timeout_s = timeout_s
        self.on_wait = on_wait
        self.took_over: Holder | None = None
        self._fd: int | None = None

    def acquire(self) -> "FileLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self.timeout_s
        told = False
        delay = 0.02
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                holder = _read_holder(fd)
                who = holder.describe() if holder else "another process"
                if time.monotonic() >= deadline:
                    os.close(fd)
                    raise LockTimeout(
                        f"gave up after {self.timeout_s:.0f} s waiting for lock {self.path}, held by {who}; "
                        f"wait for it to finish or stop that process"
                    ) from None
                if not told and self.on_wait is not None:
                    self.on_wait(f"waiting for lock {self.path.name}, held by {who}")
                    told = True
                time.sleep(delay)
                delay = min(delay * 1.5, 0.5)
        # A holder record left in the file means its writer died without releasing.
        self.took_over = _read_holder(fd)
        me = json.dumps(_me().__dict__).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, me, 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FileLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def pid_alive(pid: int) -> bool:
    """Whether a process with ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
