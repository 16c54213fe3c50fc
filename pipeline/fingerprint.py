"""Code fingerprints: a stage's own module plus the project modules it imports.

Only files inside the project root count, and the engine package itself does not (editing
the engine must not rerun every stage). A file's fingerprint is a digest of its syntax tree
without docstrings, so reformatting or editing comments does not invalidate a stage.
Imports are found statically (also those inside functions, where heavy imports belong).
"""

from __future__ import annotations

import ast
import os
from pathlib import Path
from typing import Iterable

from pipeline.hashing import HashMemo, hash_bytes, hash_file_contents


class CodeFingerprinter:
    """Computes ``{relative path: digest}`` for a module and its project imports."""

    def __init__(self, root: Path, memo: HashMemo | None = None, exclude_packages: Iterable[str] = ("pipeline",)):
        self.root = Path(root).resolve()
        self.memo = memo
        self.exclude = tuple(exclude_packages)
        self._file_digest: dict[Path, str] = {}
        self._imports: dict[Path, list[Path]] = {}

    # -- public -----------------------------------------------------------------------
    def fingerprint(self, module_file: Path, extra_files: Iterable[str] = ()) -> dict[str, str]:
        """Digests of ``module_file``, the project modules it imports transitively, and
        ``extra_files`` (relative to the root, hashed byte for byte)."""
        out: dict[str, str] = {}
        todo = [Path(module_file).resolve()]
        seen: set[Path] = set()
        while todo:
            path = todo.pop()
            if path in seen:
                continue
            seen.add(path)
            out[self._rel(path)] = self._digest(path)
            todo.extend(self._project_imports(path))
        for rel in extra_files:
            path = (self.root / rel).resolve()
            if not path.is_file():
                raise FileNotFoundError(f"code file {rel!r} declared by a stage does not exist under {self.root}")
            out[self._rel(path)] = self._memo_hash(path, hash_file_contents)
        return dict(sorted(out.items()))

    # -- internals --------------------------------------------------------------------
    def _rel(self, path: Path) -> str:
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return path.as_posix()

    def _memo_hash(self, path: Path, compute) -> str:
        if path in self._file_digest:
            return self._file_digest[path]
        digest = None
        st = os.stat(path)
        memo_path = Path(f"{path}#ast") if compute is _ast_digest else path
        if self.memo is not None:
            digest = self.memo.lookup(memo_path, st)
        if digest is None:
            digest = compute(path)
            if self.memo is not None:
                self.memo.remember(memo_path, st, digest)
        self._file_digest[path] = digest
        return digest

    def _digest(self, path: Path) -> str:
        return self._memo_hash(path, _ast_digest)

    def _project_imports(self, path: Path) -> list[Path]:
        if path not in self._imports:
            self._imports[path] = self._resolve_imports(path)
        return self._imports[path]

    def _resolve_imports(self, path: Path) -> list[Path]:
        try:
            tree = ast.parse(path.read_text(), filename=str(path))
        except (SyntaxError, UnicodeDecodeError):
            return []
        package = self._package_of(path)
        found: list[Path] = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    found.extend(self._module_files(alias.name))
            elif isinstance(node, ast.ImportFrom):
                base = self._absolute_base(node, package)
                if base is None:
                    continue
                found.extend(self._module_files(base))
                for alias in node.names:
                    if alias.name != "*":
                        name = f"{base}.{alias.name}" if base else alias.name
                        found.extend(self._module_files(name, only_module=True))
        return found

    def _package_of(self, path: Path) -> list[str]:
        rel = path.relative_to(self.root) if path.is_relative_to(self.root) else None
        if rel is None:
            return []
        parts = list(rel.with_suffix("").parts)
        return parts[:-1] if parts[-1] != "__init__" else parts[:-1]

    @staticmethod
    def _absolute_base(node: ast.ImportFrom, package: list[str]) -> str | None:
        if node.level == 0:
            return node.module or ""
        if node.level - 1 > len(package):
            return None
        base = package[: len(package) - (node.level - 1)]
        return ".".join(base + ([node.module] if node.module else []))

    def _module_files(self, dotted: str, only_module: bool = False) -> list[Path]:
        """Project files that importing ``dotted`` executes: each package ``__init__`` on
        the way and the module itself. ``only_module`` keeps just the last one (for the
        names of ``from x import y``, which may be attributes rather than modules)."""
        if not dotted:
            return []
        parts = dotted.split(".")
        if parts[0] in self.exclude:
            return []
        files = []
        for i in range(1, len(parts) + 1):
            stem = self.root.joinpath(*parts[:i])
            if (stem / "__init__.py").is_file():
                files.append((stem / "__init__.py").resolve())
            elif stem.with_suffix(".py").is_file():
                files.append(stem.with_suffix(".py").resolve())
                if i < len(parts):
                    break
            else:
                if only_module:
                    return []
                break
        else:
            return files[-1:] if only_module else files
        return [] if only_module else files


def _ast_digest(path: Path) -> str:
    source = path.read_bytes()
    try:
        tree = ast.parse(source, filename=str(path))
    except SyntaxError:
        return hash_bytes(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return hash_bytes(ast.dump(tree, include_attributes=False).encode())
