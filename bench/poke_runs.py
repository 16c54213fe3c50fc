"""What the benchmark scripts share: the `poke` command of this virtualenv, the stage
versions a `poke run` reported (its lines `  <stage>  <version>  <status> ...`), a stored
version's folder and outputs, and the folders of the versions a `poke run evaluate` brought
up to date."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]


def poke_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "poke"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pipeline.cli"]


def run_versions(stdout: str) -> dict[str, str]:
    """Stage -> version from a `poke run`'s report (the versions that run used or made; after
    `--force`, the new one, which `poke show -c/-s` would not single out)."""
    return {line.split()[0]: line.split()[1] for line in stdout.splitlines()
            if line.startswith("  ") and len(line.split()) >= 3}


def poke(*args: str) -> str:
    """stdout of ``poke ARGS`` run in the repository; exits with its output when it fails."""
    proc = subprocess.run([*poke_cmd(), *args], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"poke {' '.join(args)} failed:\n{proc.stdout or ''}{proc.stderr or ''}")
    return proc.stdout or ""


def version_folder(store: Path, stage: str, version: str) -> Path:
    """The folder of ``stage``'s ``version`` in ``store``."""
    return Path(poke("show", f"{stage}@{version}", "--path", "--store", str(store)).strip())


def output_path(version_dir: Path, output: str) -> Path:
    """Where a stored version (its folder) keeps its output ``output``, from its manifest."""
    return version_dir / json.loads((version_dir / "manifest.json").read_text())["outputs"][output]["path"]


def evaluated_folders(store: Path, extra: list[str]) -> tuple[dict[str, str], Callable[[str], Path]]:
    """Bring the config ``extra`` names (``-c``/``-s`` arguments) up to ``evaluate`` in
    ``store``: its stage -> version, and a function from a stage to that version's folder."""
    versions = run_versions(poke("run", "evaluate", "--store", str(store), *extra))
    return versions, lambda stage: version_folder(store, stage, versions[stage])
