"""Finding the project (``[tool.poke]`` in pyproject.toml) and loading its stage declarations."""

from __future__ import annotations

import ast
import importlib
import os
import pkgutil
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from pipeline.config import RawConfig, ResolvedConfig, build_schema, load_layers, resolve
from pipeline.dag import Dag
from pipeline.errors import DagError, PipelineError
from pipeline.spec import Stage


@dataclass
class Project:
    root: Path
    stages_package: str
    store_root: Path
    base_config: Path | None

    @classmethod
    def find(cls, start: Path | None = None, store: Path | None = None) -> "Project":
        """The nearest directory at or above ``start`` whose pyproject.toml has ``[tool.poke]``."""
        start = Path(start or os.environ.get("POKE_PROJECT") or Path.cwd()).resolve()
        for d in [start, *start.parents]:
            py = d / "pyproject.toml"
            if py.is_file():
                try:
                    tool = tomllib.loads(py.read_text()).get("tool", {}).get("poke")
                except tomllib.TOMLDecodeError as exc:
                    raise PipelineError(f"{py} is not valid TOML: {exc}") from None
                if tool is not None:
                    return cls._from_table(d, tool, store)
        raise PipelineError(f"no pyproject.toml with a [tool.poke] table at or above {start}")

    @classmethod
    def _from_table(cls, root: Path, tool: dict, store: Path | None) -> "Project":
        known = {"stages", "store", "base_config"}
        unknown = set(tool) - known
        if unknown:
            raise PipelineError(
                f"{root / 'pyproject.toml'} [tool.poke]: unknown keys {sorted(unknown)} (known: {sorted(known)})"
            )
        store_root = Path(store) if store else root / tool.get("store", "artifacts")
        base = tool.get("base_config")
        return cls(
            root=root,
            stages_package=tool.get("stages", "stages"),
            store_root=store_root.resolve(),
            base_config=(root / base) if base else None,
        )

    # -- stages -------------------------------------------------------------------------
    def load_stages(self) -> list[Stage]:
        """Import the stage modules of the stages package and collect their ``Stage`` objects.

        Only modules that call ``Stage(...)`` at their top level are imported, so shared
        helper modules (and their heavy imports) stay out of the CLI's start-up.
        """
        if str(self.root) not in sys.path:
            sys.path.insert(0, str(self.root))
        try:
            package = importlib.import_module(self.stages_package)
        except ImportError as exc:
            raise PipelineError(
                f"cannot import the stages package '{self.stages_package}' from {self.root}: {exc}"
            ) from None
        stages: list[Stage] = []
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
            base = Path(package.__path__[0]) / info.name
            source = base / "__init__.py" if info.ispkg else base.with_suffix(".py")
            if not source.is_file() or not _declares_stage(source):
                continue
            module = importlib.import_module(f"{self.stages_package}.{info.name}")
            found = [v for v in vars(module).values() if isinstance(v, Stage)]
            if not found:
                raise DagError(f"{source} calls Stage(...) but defines no module-level Stage")
            stages.extend(s for s in found if not any(s is t for t in stages))
        return stages

    def dag(self) -> Dag:
        return Dag(self.load_stages())

    # -- config -------------------------------------------------------------------------
    def display(self, path: Path) -> str:
        path = Path(path).resolve()
        for base in (Path.cwd(), self.root):
            try:
                return os.path.relpath(path, base) if path.is_relative_to(base) else str(path)
            except ValueError:
                continue
        return str(path)

    def raw_config(self, files: Iterable[str | Path] = (), overrides: Iterable[str] = (),
                   base: str | Path | None = None) -> RawConfig:
        """The base config, the ``files`` layered on it, then the ``key=value`` overrides (not validated)."""
        layers = []
        base_path = Path(base) if base else self.base_config
        if base_path is not None and (base or base_path.is_file()):
            layers.append(base_path)
        layers.extend(Path(f) for f in files)
        return load_layers([(p, self.display(p)) for p in layers], overrides)

    def config(self, dag: Dag, files: Iterable[str | Path] = (), overrides: Iterable[str] = (),
               base: str | Path | None = None) -> ResolvedConfig:
        """The validated config: types, unknown keys and ranges checked (ConfigError names each problem)."""
        from pipeline.producers import SECTION, PipelineParams

        declared = [(s.name, path, cls) for s in dag.stages.values() for path, cls in s.params.items()]
        schema = build_schema([*declared, ("(the engine)", SECTION, PipelineParams)])
        return resolve(self.raw_config(files, overrides, base), schema)

    def configured(self, files: Iterable[str | Path] = (), overrides: Iterable[str] = (),
                   base: str | Path | None = None) -> tuple[Dag, ResolvedConfig]:
        """The DAG as the config wires it (``pipeline.producers``: which stage's output an input
        reads) and the validated config."""
        from pipeline.producers import SECTION, with_producers

        dag = self.dag()
        config = self.config(dag, files, overrides, base)
        return with_producers(dag, config.section(SECTION).producers), config


def _declares_stage(source: Path) -> bool:
    try:
        tree = ast.parse(source.read_text(), filename=str(source))
    except SyntaxError as exc:
        raise DagError(f"{source}:{exc.lineno}: syntax error: {exc.msg}") from None
    for node in tree.body:
        value = getattr(node, "value", None)
        if isinstance(value, ast.Call):
            fn = value.func
            name = fn.id if isinstance(fn, ast.Name) else fn.attr if isinstance(fn, ast.Attribute) else None
            if name == "Stage":
                return True
    return False
