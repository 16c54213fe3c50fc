"""Times the memorization stages: `poke run STAGE --only --force` for synthesize, train_pvnet
and estimate_pose in turn (after bringing everything upstream up to date), each as its own
process: wall seconds, peak resident memory, and the per-image time estimate_pose reports.

    .venv/bin/python bench/memorization.py [-c CONFIG] [-s KEY=VALUE ...] [--store DIR] [--json OUT]

The figures go to bench/out/memorization.json (and the table to stdout).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

from poke_runs import REPO, poke, poke_cmd, run_versions

STAGES = ("synthesize", "train_pvnet", "estimate_pose")
TARGETS_S = {"synthesize": 300, "train_pvnet": 1500}  # issue targets on the 2-core CPU


def timed_run(args: list[str]) -> tuple[float, float, str]:
    """(wall seconds, peak RSS in GB, stdout) of ``poke ARGS`` as a child process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([*poke_cmd(), *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"poke {' '.join(args)} exited {proc.returncode}:\n{out}")
    return time.perf_counter() - t0, usage.ru_maxrss / 1e6, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--config", action="append", default=[])
    ap.add_argument("-s", "--set", action="append", default=[])
    ap.add_argument("--json", type=Path, default=REPO / "bench" / "out" / "memorization.json")
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    a = ap.parse_args()
    extra = [x for c in a.config for x in ("-c", c)] + [x for s in a.set for x in ("-s", s)]
    extra += ["--store", str(a.store)]
    poke("run", "estimate_pose", *extra)
    rows = {}
    for stage in STAGES:
        wall, rss, out = timed_run(["run", stage, "--only", "--force", *extra])
        version = run_versions(out)[stage]
        metrics = json.loads(poke("show", f"{stage}@{version}", "--json", "--store", str(a.store)))["metrics"]
        rows[stage] = {"version": version, "wall_s": round(wall, 1), "peak_rss_gb": round(rss, 2)}
        if stage == "estimate_pose":
            rows[stage]["seconds_per_image"] = metrics.get("seconds_per_image")
    print("| stage | version | wall (s) | target (s) | peak RSS (GB) | note |")
    print("|---|---|---|---|---|---|")
    for stage, r in rows.items():
        note = f"{r['seconds_per_image']} s per image (target 1)" if "seconds_per_image" in r else ""
        target = TARGETS_S.get(stage, "-")
        print(f"| {stage} | {r['version']} | {r['wall_s']} | {target} | {r['peak_rss_gb']} | {note} |")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
