"""The layout's rules, checked on the repository itself: the lint passes, modules and
functions stay small, imports point one way, stage modules stay thin, comments carry no
experiment log, and every document the code cites is in the repository."""

from __future__ import annotations

import ast
import io
import re
import subprocess
import sys
import tokenize
from pathlib import Path

from conftest import REPO

CODE_DIRS = ("pipeline", "stages", "tests", "bench")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
MAX_STAGE_RUN_LINES = 40
# Listed exceptions: path -> reason. Keep this empty unless a split would hurt a reader more.
MODULE_EXCEPTIONS: dict[str, str] = {}
FUNCTION_EXCEPTIONS: dict[str, str] = {}


def _python_files(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (REPO / d).rglob("*.py") if "__pycache__" not in p.parts)


def _rel(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


def _stage_modules() -> list[Path]:
    return sorted(p for p in (REPO / "stages").glob("*.py") if p.name != "__init__.py")


def test_ruff_lint_passes():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_modules_and_functions_stay_small():
    too_long = []
    for path in _python_files(*CODE_DIRS):
        text = path.read_text()
        n = len(text.splitlines())
        if n > MAX_MODULE_LINES and _rel(path) not in MODULE_EXCEPTIONS:
            too_long.append(f"{_rel(path)}: {n} lines (at most {MAX_MODULE_LINES})")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                key = f"{_rel(path)}::{node.name}"
                if length > MAX_FUNCTION_LINES and key not in FUNCTION_EXCEPTIONS:
                    too_long.append(f"{key}: {length} lines (at most {MAX_FUNCTION_LINES})")
    assert not too_long, "\n".join(too_long)


def _imports_of(path: Path) -> set[str]:
    """Every ``stages.*`` / ``pipeline.*`` module ``path`` imports, at any depth (also inside functions)."""
    package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{a.name}" for a in node.names)
    return {m for m in found if m.split(".")[0] in ("stages", "pipeline")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _project_graph() -> dict[str, set[str]]:
    files = _python_files("pipeline", "stages")
    names = {_module_name(p) for p in files}
    return {_module_name(p): {m for m in _imports_of(p) if m in names and m != _module_name(p)} for p in files}


def test_imports_point_one_way():
    graph = _project_graph()
    stage_names = {_module_name(p) for p in _stage_modules()}
    wrong = []
    for module, imported in sorted(graph.items()):
        if module.startswith("pipeline"):
            wrong += [f"{module} (engine) imports {m}" for m in imported if m.startswith("stages")]
        elif module in stage_names:
            wrong += [f"stage {module} imports stage {m}" for m in imported if m in stage_names]
        elif module != "stages":
            wrong += [f"domain {module} imports stage {m}" for m in imported if m in stage_names]
            wrong += [f"domain {module} imports the engine's {m}" for m in imported
                      if m.startswith("pipeline") and m not in ("pipeline", "pipeline.params")]
    assert not wrong, "\n".join(wrong)


def test_the_import_graph_has_no_cycles():
    graph = _project_graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(path[path.index(nxt):] + [nxt]) if nxt in path else f"{node} -> {nxt}")
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    # a package's __init__ importing its own submodule is not a cycle worth reporting
    real = [c for c in cycles if not all(m.startswith(c.split(" -> ")[0]) for m in c.split(" -> "))]
    assert not real, "\n".join(real)


def test_stage_modules_are_thin_declarations():
    """Top level of stages/: only stage declarations (params dataclasses, run, STAGE)."""
    problems = []
    for path in _stage_modules():
        tree = ast.parse(path.read_text())
        functions = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
        assigns = [n for n in tree.body if isinstance(n, ast.Assign)]
        if not any(isinstance(t, ast.Name) and t.id == "STAGE" for a in assigns for t in a.targets):
            problems.append(f"{_rel(path)}: no STAGE = Stage(...) (domain code belongs in a package under stages/)")
        for fn in functions:
            if fn.name != "run":
                problems.append(f"{_rel(path)}: defines {fn.name}() (domain code belongs in a package under stages/)")
            elif fn.end_lineno - fn.lineno + 1 > MAX_STAGE_RUN_LINES:
                problems.append(f"{_rel(path)}: run() has {fn.end_lineno - fn.lineno + 1} lines "
                                f"(at most {MAX_STAGE_RUN_LINES}: read inputs, call domain code, write outputs)")
    assert not problems, "\n".join(problems)


def test_domain_code_knows_nothing_of_the_stage_context():
    offenders = []
    for path in _python_files("stages"):
        if path.parent == REPO / "stages":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if any(a.arg == "ctx" for a in node.args.args + node.args.kwonlyargs):
                    offenders.append(f"{_rel(path)}::{node.name} takes ctx")
    assert not offenders, "\n".join(offenders)


# A commit hash (7 to 40 hex digits with a letter and a digit), or a "before -> after" figure.
_HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
_BEFORE_AFTER = re.compile(r"\d(?:[\d.]*)\s*(?:->|→)\s*-?\d")
_DIARY = re.compile(r"\b(?:the default scene's|on seed \d|at seed \d|scene seed \d|measured on)\b", re.IGNORECASE)


def _comments_and_docstrings(path: Path) -> list[tuple[int, str]]:
    text = path.read_text()
    out = [(tok.start[0], tok.string) for tok in tokenize.generate_tokens(io.StringIO(text).readline)
           if tok.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                out.append((getattr(node, "lineno", 1), doc))
    return out


def test_comments_carry_no_commit_hashes_or_measured_figures():
    found = []
    for path in _python_files("pipeline", "stages"):
        for line, text in _comments_and_docstrings(path):
            for pattern, what in ((_HASH, "a commit hash"), (_BEFORE_AFTER, "a before -> after figure"),
                                  (_DIARY, "a measurement diary")):
                m = pattern.search(text)
                if m:
                    found.append(f"{_rel(path)}:{line}: {what}: {m.group(0)!r}")
    assert not found, "comments say what a knob does and why; evidence goes in commit messages:\n" + "\n".join(found)


_CITED_DOC = re.compile(r"(?<![\w/.-])((?:[\w.-]+/)*[\w.-]+\.md)\b")
# Markdown files that the pipeline and the benchmarks write (not documents to read in the tree)
_WRITTEN = ("bench/out/", "tables/")


def _cited_documents(path: Path) -> list[str]:
    """The ``*.md`` paths a Markdown file's text, or a code file's comments and docstrings, cite."""
    if path.suffix != ".py":
        texts = [path.read_text()]
    else:
        texts = [text for _, text in _comments_and_docstrings(path)]
    return [m.group(1) for text in texts for m in _CITED_DOC.finditer(text)
            if not m.group(1).startswith(_WRITTEN)]


def test_every_document_the_code_and_docs_cite_is_in_the_repository():
    outside = [f"{_rel(p)} cites a file outside the repository" for p in _python_files(*CODE_DIRS)
               if re.search(r"\.\./shared", p.read_text())]
    assert not outside, "\n".join(outside)
    missing = []
    sources = (_python_files(*CODE_DIRS) + sorted(REPO.glob("*.md")) + sorted((REPO / "docs").rglob("*.md"))
               + sorted((REPO / "configs").rglob("*.yaml")) + [REPO / "pyproject.toml", REPO / "Makefile"])
    for path in sources:
        for cited in _cited_documents(path):
            candidates = [REPO / cited, path.parent / cited, REPO / "docs" / cited]
            if not any(c.is_file() for c in candidates):
                missing.append(f"{_rel(path)} cites {cited}")
    assert not missing, "\n".join(sorted(set(missing)))


def test_readme_is_a_users_page():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines; reference pages go in docs/"
    text = "\n".join(lines)
    assert "make reconstruct" in text and "make test" in text
