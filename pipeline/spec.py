"""Stage declarations: what a stage reads, which params it depends on, what it writes."""

from __future__ import annotations

import dataclasses
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

from pipeline.errors import DagError

if TYPE_CHECKING:
    from pipeline.context import Context

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
_OUTPUT_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_PARAM_PATH = re.compile(r"^[a-z][a-z0-9_]*(\.[a-z][a-z0-9_]*)*$")


@dataclass(frozen=True)
class InputRef:
    """A reference to another stage's output: ``"stage.output"``, or ``"stage"`` for all of it."""

    stage: str
    output: str | None = None

    @classmethod
    def parse(cls, text: str) -> "InputRef":
        stage, _, output = text.partition(".")
        return cls(stage, output or None)

    def __str__(self) -> str:
        return f"{self.stage}.{self.output}" if self.output else self.stage


@dataclass
class Stage:
    """One step of the DAG.

    Attributes:
        name: unique stage name (``[a-z][a-z0-9_]*``); also its folder in the store.
        run: ``run(ctx)``: reads ``ctx.inputs``/``ctx.params``, writes ``ctx.outputs``.
        inputs: local name -> ``"stage.output"`` (or ``"stage"`` for the whole version).
        params: config subtree path (``"reconstruct"``, ``"scene.camera"``) -> a dataclass
            that types it. Only these subtrees enter the stage's version key.
        outputs: output name -> path inside the version folder (a file or a folder the
            stage creates). A sequence of names means each name is its own path.
        description: one line shown by ``poke dag``.
        code: extra project files (paths relative to the project root) whose content
            enters the code fingerprint, for data the code reads (a URDF, a shader).
    """

    name: str
    run: Callable[["Context"], None]
    inputs: Mapping[str, str] = field(default_factory=dict)
    params: Mapping[str, type] = field(default_factory=dict)
    outputs: Mapping[str, str] | Sequence[str] = field(default_factory=dict)
    description: str = ""
    code: Sequence[str] = ()

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise DagError(f"stage name {self.name!r} must match [a-z][a-z0-9_]*")
        if not isinstance(self.outputs, Mapping):
            self.outputs = {name: name for name in self.outputs}
        self.outputs = dict(self.outputs)
        self.inputs = dict(self.inputs)
        self.params = dict(self.params)
        for out, rel in self.outputs.items():
            if not _OUTPUT_NAME.match(out):
                raise DagError(f"stage '{self.name}': output name {out!r} must be an identifier")
            if Path(rel).is_absolute() or ".." in Path(rel).parts or rel in ("manifest.json", "log.txt"):
                raise DagError(f"stage '{self.name}': output path {rel!r} must be relative, inside the version")
        for path, schema in self.params.items():
            if not _PARAM_PATH.match(path):
                raise DagError(f"stage '{self.name}': params path {path!r} must be dotted lower-case names")
            if not dataclasses.is_dataclass(schema):
                raise DagError(f"stage '{self.name}': params['{path}'] must be a dataclass, got {schema!r}")
        for local, ref in self.inputs.items():
            if not _OUTPUT_NAME.match(local):
                raise DagError(f"stage '{self.name}': input name {local!r} must be an identifier")
            if not isinstance(ref, str) or not ref:
                raise DagError(f"stage '{self.name}': input '{local}' must name 'stage.output'")

    @property
    def input_refs(self) -> dict[str, InputRef]:
        return {local: InputRef.parse(ref) for local, ref in self.inputs.items()}

    @property
    def upstream(self) -> list[str]:
        """Names of the stages this one reads, without duplicates, in declaration order."""
        return list(dict.fromkeys(ref.stage for ref in self.input_refs.values()))

    @property
    def module_file(self) -> Path | None:
        """The source file that defines ``run`` (the root of the code fingerprint)."""
        module = sys.modules.get(getattr(self.run, "__module__", ""), None)
        file = getattr(module, "__file__", None)
        return Path(file).resolve() if file else None
