"""What the benchmark scripts share: the `poke` command of this virtualenv, the stage
versions a `poke run` reported (its lines `  <stage>  <version>  <status> ...`), and the
folders of the versions a `poke run evaluate` brought up to date."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]


def poke_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "poke"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pipeline.cli"]


def run_versions(stdout: str) -> dict[str, str]:
    """Stage -> version from a `poke run`'s report. `poke show` takes no config, so a
    benchmark that ran with `-c`/`-s` finds its own versions here."""
    return {l.split()[0]: l.split()[1] for l in stdout.splitlines() if l.startswith("  ") and len(l.split()) >= 3}


def poke(*args: str) -> str:
    """stdout of ``poke ARGS`` run in the repository; exits with its output when it fails."""
    proc = subprocess.run([*poke_cmd(), *args], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"poke {' '.join(args)} failed:\n{proc.stdout or ''}{proc.stderr or ''}")
    return proc.stdout or ""


def evaluated_folders(store: Path, extra: list[str]) -> tuple[dict[str, str], Callable[[str], Path]]:
    """Bring the config ``extra`` names (``-c``/``-s`` arguments) up to ``evaluate`` in
    ``store``: its stage -> version, and a function from a stage to that version's folder."""
    versions = run_versions(poke("run", "evaluate", "--store", str(store), *extra))

    def folder(stage: str) -> Path:
        return Path(poke("show", f"{stage}@{versions[stage]}", "--path", "--store", str(store)).strip())

    return versions, folder
