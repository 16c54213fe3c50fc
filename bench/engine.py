"""Engine benchmark: a synthetic DAG of 10 stages writing about 2 GB in total.

Prints the cold run time, the no-op run time (target <= 0.5 s), and which stages rerun
after one mid-DAG param changes (must be exactly that stage and its descendants).

    .venv/bin/python bench/engine.py [--total-gb 2.0] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# stage -> the stages it reads. Two sources, branches and joins.
EDGES = {
    "s0": [], "s1": ["s0"], "s2": ["s0"], "s3": ["s1"], "s4": ["s1", "s2"],
    "s5": ["s3"], "s6": ["s4"], "s7": ["s5", "s6"], "s8": ["s2"], "s9": ["s7", "s8"],
}
CHANGED = "s4"

PAYLOAD = '''
import hashlib
import numpy as np


def write_payload(ctx, mb: float, seed: int) -> None:
    """Deterministic pseudo-random bytes: 4 big files and 100 small ones, seeded by the
    params and by the digest of every input file (so content flows down the DAG)."""
    h = hashlib.sha256(str(seed).encode())
    for name in sorted(ctx.inputs):
        h.update((ctx.inputs[name] / "small" / "000.bin").read_bytes())
    rng = np.random.default_rng(int.from_bytes(h.digest()[:8], "little"))
    out = ctx.outputs["data"]
    (out / "small").mkdir(parents=True)
    big = int(mb * 1e6 / 4)
    for i in ctx.progress(range(4), total=4, desc=f"{ctx.stage} big files", unit="file"):
        (out / f"big{i}.bin").write_bytes(rng.bytes(big))
    for i in range(100):
        (out / "small" / f"{i:03d}.bin").write_bytes(rng.bytes(1000))
    ctx.metrics["bytes"] = 4 * big + 100 * 1000
'''

STAGE = '''
from dataclasses import dataclass
from pipeline import Stage


@dataclass
class Params:
    seed: int = 0
    mb: float = 200.0


def run(ctx):
    from bench_stages.payload import write_payload
    p = ctx.params["{name}"]
    write_payload(ctx, p.mb, p.seed)


STAGE = Stage(name="{name}", run=run, inputs={inputs}, params={{"{name}": Params}}, outputs={{"data": "data"}})
'''


def make_project(root: Path, mb_per_stage: float) -> None:
    (root / "bench_stages").mkdir(parents=True)
    (root / "pyproject.toml").write_text(
        '[tool.poke]\nstages = "bench_stages"\nstore = "artifacts"\nbase_config = "base.yaml"\n'
    )
    (root / "bench_stages" / "__init__.py").write_text("")
    (root / "bench_stages" / "payload.py").write_text(textwrap.dedent(PAYLOAD))
    for name, ups in EDGES.items():
        inputs = {f"in_{u}": f"{u}.data" for u in ups}
        (root / "bench_stages" / f"{name}.py").write_text(STAGE.format(name=name, inputs=inputs))
    (root / "base.yaml").write_text("".join(f"{n}:\n  mb: {mb_per_stage}\n" for n in EDGES))


def poke(root: Path, *args: str) -> tuple[float, subprocess.CompletedProcess]:
    poke_bin = Path(sys.executable).parent / "poke"
    cmd = [str(poke_bin)] if poke_bin.exists() else [sys.executable, "-m", "pipeline.cli"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    t0 = time.perf_counter()
    proc = subprocess.run([*cmd, *args], cwd=root, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"poke {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return dt, proc


def ran_stages(proc: subprocess.CompletedProcess) -> list[str]:
    rows = [line.split() for line in proc.stdout.splitlines()]
    return [row[0] for row in rows if len(row) >= 3 and row[2] == "ran"]


def descendants(stage: str) -> set[str]:
    out = {stage}
    changed = True
    while changed:
        changed = False
        for name, ups in EDGES.items():
            if name not in out and any(u in out for u in ups):
                out.add(name)
                changed = True
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--total-gb", type=float, default=2.0)
    ap.add_argument("--noop-repeats", type=int, default=5)
    ap.add_argument("--keep", type=Path, help="build the project here and keep it")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args()

    root = args.keep or Path(tempfile.mkdtemp(prefix="poke-bench-"))
    if args.keep and root.exists():
        shutil.rmtree(root)
    mb = args.total_gb * 1000 / len(EDGES)
    make_project(root, mb)
    try:
        cold, proc = poke(root, "run")
        store_bytes = sum(f.stat().st_size for f in (root / "artifacts").rglob("*") if f.is_file())
        assert sorted(ran_stages(proc)) == sorted(EDGES), proc.stdout
        noops = []
        for _ in range(args.noop_repeats):
            dt, proc = poke(root, "run")
            assert ran_stages(proc) == [], proc.stdout
            noops.append(dt)
        status_s, _ = poke(root, "status")
        change_s, proc = poke(root, "run", "-s", f"{CHANGED}.seed=1")
        rerun = ran_stages(proc)
        expected = descendants(CHANGED)
        exact = set(rerun) == expected
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)

    figures = {
        "machine": f"{platform.node()} ({os.cpu_count()} cores, {platform.python_version()})",
        "stages": len(EDGES),
        "store_gb": round(store_bytes / 1e9, 3),
        "cold_run_s": round(cold, 2),
        "noop_run_s_median": round(statistics.median(noops), 3),
        "noop_run_s_max": round(max(noops), 3),
        "status_s": round(status_s, 3),
        "changed_param": f"{CHANGED}.seed",
        "rerun_stages": sorted(rerun),
        "expected_rerun": sorted(expected),
        "rerun_exact": exact,
        "change_run_s": round(change_s, 2),
    }
    print(f"engine benchmark on {figures['machine']}")
    print(f"  store                     {figures['store_gb']:.2f} GB in {len(EDGES)} stages")
    print(f"  cold run                  {cold:8.2f} s")
    print(f"  no-op run (median of {args.noop_repeats})   {figures['noop_run_s_median']:8.3f} s   "
          f"(max {figures['noop_run_s_max']:.3f} s; target <= 0.5 s)")
    print(f"  status (dry run)          {status_s:8.3f} s")
    print(f"  change {CHANGED}.seed, rerun    {change_s:8.2f} s   ran: {', '.join(sorted(rerun))}")
    verdict = "exact" if exact else "MISMATCH"
    print(f"  expected                            {', '.join(sorted(expected))}   -> {verdict}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    ok = exact and figures["noop_run_s_median"] <= 0.5
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
