"""Whether a stage gives the same bytes when rerun with the same version key (`make bench-determinism`).

    .venv/bin/python bench/determinism.py [--stage reconstruct] [--runs 3] [--busy 0]
        [--store artifacts] [-c CONFIG] [-s KEY=VALUE ...]

Brings the stage up to date (its first version: run 0, alone, or from the cache), then runs
`poke run STAGE --only --force` `--runs` more times and compares every run's output content
hashes (the manifest's `outputs.*.content`, over every file of the output) with run 0's.
`--busy N` runs N busy-looping processes beside each forced run, to check the bytes do not
depend on the load. Writes `bench/out/determinism.md` and
`bench/out/determinism.json`, prints the table, and exits 1 when the runs differ.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from poke_runs import poke, run_versions

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"


@contextmanager
def busy_processes(n: int) -> Iterator[None]:
    """``n`` processes that spin a core each until the block ends (killed by their pid), or
    until this process dies (each stops when its parent is gone)."""
    spin = "import os\nparent = os.getppid()\nwhile os.getppid() == parent:\n    pass\n"
    procs = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def output_hashes(store: Path, stage: str, version: str) -> dict[str, str]:
    """Output name -> content hash of ``stage@version`` (from its manifest)."""
    shown = json.loads(poke("show", f"{stage}@{version}", "--json", "--store", str(store)))
    return {name: info["content"] for name, info in sorted(shown["outputs"].items())}


def rerun(store: Path, stage: str, extra: list[str], busy: int) -> tuple[str, dict[str, str], float]:
    """One `poke run STAGE --only --force`: (version, output hashes, wall seconds)."""
    t0 = time.monotonic()
    with busy_processes(busy):
        out = poke("run", stage, "--only", "--force", "--store", str(store), *extra)
    seconds = time.monotonic() - t0
    version = run_versions(out)[stage]
    return version, output_hashes(store, stage, version), seconds


def report(stage: str, runs: list[tuple[str, dict[str, str], float]], busy: int) -> tuple[str, bool]:
    """The Markdown table of the runs and whether every run gave the same bytes."""
    names = list(runs[0][1])
    same = all(r[1] == runs[0][1] for r in runs)
    lines = [f"# `{stage}` rerun with the same version key", "",
             f"Run 0 brings it up to date alone (with its upstream; or from the cache); runs 1.. are "
             f"`--force` reruns with {busy} busy processes beside each.", "",
             "| run | version | wall (s) | " + " | ".join(names) + " |", "|---" * (3 + len(names)) + "|"]
    for i, (version, hashes, seconds) in enumerate(runs):
        lines.append(f"| {i} | {version} | {seconds:.1f} | " + " | ".join(hashes[n][:12] for n in names) + " |")
    lines += ["", f"identical bytes over {len(runs)} runs: {'yes' if same else 'NO'}"]
    return "\n".join(lines) + "\n", same


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage", default="reconstruct")
    ap.add_argument("--runs", type=int, default=2, help="forced reruns after run 0")
    ap.add_argument("--busy", type=int, default=0, help="busy-looping processes beside each run")
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("-c", "--config", action="append", default=[])
    ap.add_argument("-s", "--set", action="append", default=[])
    opts = ap.parse_args(argv)
    extra = [a for c in opts.config for a in ("-c", c)] + [a for s in opts.set for a in ("-s", s)]
    t0 = time.monotonic()
    first = run_versions(poke("run", opts.stage, "--store", str(opts.store), *extra))[opts.stage]
    runs = [(first, output_hashes(opts.store, opts.stage, first), time.monotonic() - t0)]
    runs += [rerun(opts.store, opts.stage, extra, opts.busy) for _ in range(opts.runs)]
    text, same = report(opts.stage, runs, opts.busy)
    opts.out.mkdir(parents=True, exist_ok=True)
    (opts.out / "determinism.md").write_text(text)
    (opts.out / "determinism.json").write_text(json.dumps(
        {"stage": opts.stage, "busy": opts.busy, "identical": same,
         "runs": [{"version": v, "outputs": h, "wall_s": round(s, 2)} for v, h, s in runs]}, indent=1))
    print(text, end="")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
