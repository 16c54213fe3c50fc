"""Running one stage job: lock its version key, run into a temporary folder, commit.

This is the only code that writes versions. It runs inside whichever executor the
scheduler uses (this process or a worker), so everything it needs travels in the job.
"""

from __future__ import annotations

import io
import logging
import os
import shutil
import socket
import sys
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from pipeline.context import Context
from pipeline.errors import PipelineError
from pipeline.store import LOG, Store

_STAGE_CACHE: dict[tuple[str, str], dict] = {}


@dataclass
class StageJob:
    project_root: str
    stages_package: str
    stage: str
    store_root: str
    key: str
    key_parts: dict[str, Any]
    params: dict[str, Any]  # path -> dataclass instance
    inputs: dict[str, str]  # input name -> path of the upstream output
    input_info: dict[str, dict]  # input name -> {stage, output, version, content}
    force: bool = False
    lock_timeout_s: float = 600.0
    verbose: bool = False
    command: str = ""


@dataclass
class JobResult:
    stage: str
    status: str  # "ran" | "cached" | "failed"
    version: str | None = None
    duration_s: float = 0.0
    error: str | None = None
    log_path: str | None = None
    notes: list[str] = field(default_factory=list)


def _stage_object(job: StageJob):
    cache_key = (job.project_root, job.stages_package)
    if cache_key not in _STAGE_CACHE:
        from pipeline.project import Project

        project = Project(Path(job.project_root), job.stages_package, Path(job.store_root), None)
        _STAGE_CACHE[cache_key] = {s.name: s for s in project.load_stages()}
    return _STAGE_CACHE[cache_key][job.stage]


def execute_job(job: StageJob) -> JobResult:
    store = Store(Path(job.store_root))
    notes: list[str] = []

    def waiting(msg: str) -> None:
        print(f"  {job.stage}: {msg}", file=sys.__stderr__, flush=True)

    try:
        lock = store.lock_for(job.stage, job.key, job.lock_timeout_s, on_wait=waiting).acquire()
    except PipelineError as exc:
        return JobResult(job.stage, "failed", error=str(exc))
    try:
        if lock.took_over is not None:
            notes.append(f"took over a lock left by a dead process: {lock.took_over.describe()}")
        if not job.force:
            existing = store.find_by_key(job.stage, job.key)
            if existing is not None:
                notes.append("made meanwhile by another run")
                return JobResult(job.stage, "cached", existing, notes=notes)
        for p in store.remove_incomplete(job.stage, job.key):
            notes.append(f"removed what an interrupted run left: {p.relative_to(store.root)}")
        return _run_and_commit(job, store, notes)
    finally:
        lock.release()
        store.memo.close()


def _run_and_commit(job: StageJob, store: Store, notes: list[str]) -> JobResult:
    stage = _stage_object(job)
    version = store.next_version_id(job.stage, job.key)
    tmp = store.new_tmp_dir(job.stage, version)
    log_path = tmp / LOG
    logger, handlers = _open_log(job, version, log_path)
    started = time.time()
    t0 = time.monotonic()
    ctx = Context(
        stage=job.stage,
        version=version,
        params=job.params,
        inputs={k: Path(v) for k, v in job.inputs.items()},
        input_versions={k: f"{i['stage']}@{i['version']}" for k, i in job.input_info.items()},
        outputs=stage.outputs,
        workdir=tmp,
        log=logger,
    )
    for name, path in ctx.outputs.items():
        path.parent.mkdir(parents=True, exist_ok=True)
    logger.info("stage %s version %s key %s", job.stage, version, job.key)
    for local, info in job.input_info.items():
        logger.info("input %s = %s@%s", local, info["stage"], info["version"])
    try:
        with _captured_output(logger, job.verbose):
            stage.run(ctx)
        duration = time.monotonic() - t0
        logger.info("finished in %.2f s", duration)
        _close_log(logger, handlers)
        manifest = {
            "schema": 1,
            "stage": job.stage,
            "key": job.key,
            "key_parts": job.key_parts,
            "params": job.key_parts.get("params", {}),
            "inputs": job.input_info,
            "started": started,
            "finished": time.time(),
            "duration_s": round(duration, 3),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "command": job.command,
            "forced": job.force,
            "metrics": _jsonable(ctx.metrics),
            "log": LOG,
        }
        store.commit(job.stage, tmp, version, manifest, stage.outputs)
        return JobResult(job.stage, "ran", version, duration, notes=notes)
    except BaseException as exc:
        if logger.handlers:
            logger.error("stage failed:\n%s", traceback.format_exc(), extra={"file_only": True})
            _close_log(logger, handlers)
        elif log_path.is_file():
            with open(log_path, "a") as f:
                f.write(f"commit failed:\n{traceback.format_exc()}")
        saved = store.save_failed_log(job.stage, job.key, log_path)
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, KeyboardInterrupt):
            raise
        msg = f"{type(exc).__name__}: {exc}"
        return JobResult(job.stage, "failed", None, time.monotonic() - t0, msg, str(saved) if saved else None, notes)


def _open_log(job: StageJob, version: str, path: Path) -> tuple[logging.Logger, list[logging.Handler]]:
    logger = logging.getLogger(f"poke.stage.{job.stage}.{version}.{os.getpid()}")
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    file_handler = logging.FileHandler(path)
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    console = logging.StreamHandler(sys.__stderr__)
    console.setLevel(logging.INFO if job.verbose else logging.WARNING)
    console.setFormatter(logging.Formatter(f"  {job.stage}: %(levelname)s %(message)s"))
    console.addFilter(lambda record: not getattr(record, "file_only", False))
    handlers = [file_handler, console]
    for h in handlers:
        logger.addHandler(h)
    return logger, handlers


def _close_log(logger: logging.Logger, handlers: list[logging.Handler]) -> None:
    for h in handlers:
        logger.removeHandler(h)
        h.close()


class _LogStream(io.TextIOBase):
    """File-like object sending complete lines to a logger (and optionally a terminal)."""

    def __init__(self, logger: logging.Logger, level: int, echo=None):
        self.logger, self.level, self.echo = logger, level, echo
        self._buf = ""

    def write(self, s: str) -> int:
        if self.echo is not None:
            self.echo.write(s)
        self._buf += s
        while "\n" in self._buf:
            line, self._buf = self._buf.split("\n", 1)
            if line.strip():
                self.logger.log(self.level, line.rstrip("\r"))
        return len(s)

    def flush(self) -> None:
        if self.echo is not None:
            self.echo.flush()
        if self._buf.strip():
            self.logger.log(self.level, self._buf)
        self._buf = ""


@contextmanager
def _captured_output(logger: logging.Logger, verbose: bool) -> Iterator[None]:
    """Send a stage's prints to its log file (and to the terminal with ``-v``)."""
    old_out, old_err = sys.stdout, sys.stderr
    sys.stdout = _LogStream(logger, logging.INFO, old_out if verbose else None)
    sys.stderr = _LogStream(logger, logging.WARNING, old_err if verbose else None)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        sys.stdout, sys.stderr = old_out, old_err


def _jsonable(obj: Any) -> Any:
    """Metrics as plain JSON (numpy scalars and arrays become floats and lists)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)
