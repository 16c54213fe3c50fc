"""What a stage's ``run(ctx)`` sees: its inputs, params, output paths, metrics, log, progress."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from tqdm import tqdm


class ParamSet(dict):
    """Params by subtree path; top-level names also read as attributes (``ctx.params.mesh``)."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            reads = ", ".join(self) or "none"
            raise AttributeError(f"this stage does not declare params '{name}' (it reads: {reads})") from None


class Context:
    """Handed to ``Stage.run``.

    Attributes:
        stage: the stage name.
        version: the version id being written.
        params: a :class:`ParamSet` of the validated dataclass instances the stage declared.
        inputs: input name -> path of that upstream output (inside a committed version; read only).
        input_versions: input name -> ``"stage@version"``.
        outputs: output name -> path to write, inside the temporary version folder.
        workdir: the temporary version folder (extra files here are kept with the version).
        metrics: a dict the stage fills; it is stored in the manifest (``poke show``, ``compare``).
        log: a logger writing to the version's ``log.txt``.
    """

    def __init__(
        self,
        stage: str,
        version: str,
        params: Mapping[str, Any],
        inputs: Mapping[str, Path],
        input_versions: Mapping[str, str],
        outputs: Mapping[str, str],
        workdir: Path,
        log: logging.Logger,
    ):
        self.stage = stage
        self.version = version
        self.params = ParamSet(params)
        self.inputs = dict(inputs)
        self.input_versions = dict(input_versions)
        self.workdir = Path(workdir)
        self.outputs = {name: self.workdir / rel for name, rel in outputs.items()}
        self.metrics: dict[str, Any] = {}
        self.log = log

    def progress(self, iterable: Iterable | None = None, total: int | None = None, desc: str | None = None,
                 unit: str = "it"):
        """A progress bar (rate and time left) on the terminal; a summary line goes to the log."""
        return _LoggedBar(self.log, iterable=iterable, total=total, desc=desc or self.stage, unit=unit)


class _LoggedBar(tqdm):
    def __init__(self, log: logging.Logger, **kwargs):
        self._log = log
        self._t0 = time.monotonic()
        interactive = sys.__stderr__ is not None and sys.__stderr__.isatty()
        super().__init__(
            file=sys.__stderr__,
            leave=False,
            dynamic_ncols=True,
            mininterval=0.1 if interactive else 5.0,
            **kwargs,
        )

    def close(self) -> None:
        if not self.disable and getattr(self, "_log", None) is not None:
            dt = time.monotonic() - self._t0
            rate = self.n / dt if dt > 0 else float("inf")
            self._log.info("%s: %d %s in %.1f s (%.1f %s/s)", self.desc, self.n, self.unit, dt, rate, self.unit)
            self._log = None
        super().close()
