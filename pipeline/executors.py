"""Where stage jobs run. The scheduler only needs ``submit(job) -> Future``.

``InlineExecutor`` runs a job in this process (``-j 1``, the default);
``LocalProcessExecutor`` runs up to N jobs at once in worker processes (``-j N``).
A distributed executor (Ray) implements the same interface.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from abc import ABC, abstractmethod
from concurrent.futures import Future, ProcessPoolExecutor

from pipeline.execute import JobResult, StageJob, execute_job


class Executor(ABC):
    name = "abstract"

    @abstractmethod
    def submit(self, job: StageJob) -> "Future[JobResult]":
        """Start ``job``; the future resolves to its :class:`JobResult`."""

    def shutdown(self) -> None:
        pass

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()


class InlineExecutor(Executor):
    name = "inline"

    def submit(self, job: StageJob) -> "Future[JobResult]":
        future: Future = Future()
        future.set_result(execute_job(job))
        return future


def _exit_with_parent(parent: int, period_s: float) -> None:
    """End this worker once its driver ``parent`` is gone (killed, even by SIGKILL, which no
    handler sees): an orphan would go on computing a stage nobody waits for. What it leaves in
    the store's ``_tmp`` is an interrupted run's debris, which the next run clears."""
    while os.getppid() == parent:
        time.sleep(period_s)
    os._exit(1)


def _init_worker(paths: list[str]) -> None:
    for p in reversed(paths):
        if p not in sys.path:
            sys.path.insert(0, p)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(), 0.5), daemon=True,
                     name="exit-with-parent").start()


class LocalProcessExecutor(Executor):
    name = "local"

    def __init__(self, jobs: int):
        # spawn, not fork: stages use threaded libraries (torch, open3d) that do not survive fork.
        self._pool = ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(list(sys.path),),
        )

    def submit(self, job: StageJob) -> "Future[JobResult]":
        return self._pool.submit(execute_job, job)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_executor(jobs: int) -> Executor:
    return InlineExecutor() if jobs <= 1 else LocalProcessExecutor(jobs)
