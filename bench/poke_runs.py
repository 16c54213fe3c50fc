"""What the benchmark scripts share: the `poke` command of this virtualenv, and the stage
versions a `poke run` reported (its lines `  <stage>  <version>  <status> ...`)."""

from __future__ import annotations

import sys
from pathlib import Path


def poke_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "poke"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pipeline.cli"]


def run_versions(stdout: str) -> dict[str, str]:
    """Stage -> version from a `poke run`'s report. `poke show` takes no config, so a
    benchmark that ran with `-c`/`-s` finds its own versions here."""
    return {l.split()[0]: l.split()[1] for l in stdout.splitlines() if l.startswith("  ") and len(l.split()) >= 3}
