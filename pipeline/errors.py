"""Errors the engine raises. Each message says what was wrong, where, and what to do."""


class PipelineError(Exception):
    """Base class of every error the engine reports to a user."""


class DagError(PipelineError):
    """The stage declarations do not form a valid DAG (cycle, missing input, bad name)."""


class ConfigError(PipelineError):
    """A config file or override does not match the params the stages declare."""


class StoreError(PipelineError):
    """The artifact store holds something unexpected (unknown version, bad tag)."""


class LockTimeout(PipelineError):
    """Another process held a lock for longer than the wait timeout."""


class StageFailed(PipelineError):
    """A stage's run() raised; the message names the stage and its log file."""

    def __init__(self, stage: str, message: str, log_path: str | None):
        self.stage = stage
        self.log_path = log_path
        where = f" (log: {log_path})" if log_path else ""
        super().__init__(f"stage '{stage}' failed: {message}{where}")
