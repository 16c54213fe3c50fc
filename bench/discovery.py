"""Discovery benchmark over scene seeds: objects found, immovable proposals pruned, arm
contacts with non-target objects, accumulated rotation of each object, wall time.

    .venv/bin/python bench/discovery.py [--seeds 10] [--jobs 2] [--json bench/out/discovery.json]

Seed 0 (the default scene) runs first and alone from an empty store, so its wall time is
that of `poke run poke` on the default scene; the other seeds then run --jobs at a time
(on one store: the engine's locks keep them apart).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from poke_runs import poke_cmd, run_versions

REPO = Path(__file__).resolve().parents[1]


def run_seed(store: Path, seed: int, extra: list[str]) -> dict:
    t0 = time.monotonic()
    proc = subprocess.run([*poke_cmd(), "run", "poke", "--store", str(store), "-s", f"scene.seed={seed}", *extra],
                          cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        error = proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"
        return {"seed": seed, "error": error, "wall_s": wall}
    # `show poke` would give the latest version, which a parallel seed may have replaced: find ours
    version = run_versions(proc.stdout)["poke"]
    m = json.loads(subprocess.run([*poke_cmd(), "show", f"poke@{version}", "--json", "--store", str(store)],
                                  cwd=REPO, capture_output=True, text=True, check=True).stdout)
    gt = json.loads((Path(m["path"]) / "gt" / "gt.json").read_text())
    metrics = m["metrics"]
    movable = {o["name"] for o in gt["objects"] if o["movable"]}
    immovable = {o["name"] for o in gt["objects"] if not o["movable"]}
    obj_of = {int(k): v["object"] for k, v in gt["proposals"].items()}
    found = {obj_of[p] for p in metrics["discovered"] if obj_of.get(p)}
    pruned = {obj_of[p] for p in metrics["pruned"] if obj_of.get(p)}
    return {
        "seed": seed,
        "wall_s": round(wall, 1),
        "poke_stage_s": m["duration_s"],
        "frames": metrics["frames"],
        "movable_found": len(found & movable),
        "movable": len(movable),
        "movable_pruned_wrongly": sorted(pruned & movable),
        "immovable_pruned": len((pruned - found) & immovable),
        "immovable": len(immovable),
        "immovable_kept": sorted(found & immovable),
        "unmatched_proposals": sorted(p for p, o in obj_of.items() if o is None),
        "not_poked": sorted(str(obj_of.get(p)) for p in metrics.get("not_poked", [])),
        "contacts_non_target_steps": sum(metrics["sim"]["contacts_non_target_steps"].values()),
        "contacts_by_object": metrics["sim"]["contacts_non_target_steps"],
        "yaw_deg": {k: round(v, 1) for k, v in metrics["sim"]["accumulated_yaw_deg"].items() if k in movable},
        "pokes_executed": sum(metrics["pokes_executed"].values()),
        "pokes_skipped": sum(metrics["pokes_skipped"].values()),
        "protective_stops": metrics["protective_stops"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--store", type=Path, help="store to use (default: a fresh temporary one)")
    ap.add_argument("-s", "--set", action="append", default=[], help="extra config overrides")
    args = ap.parse_args()
    store = args.store or Path(tempfile.mkdtemp(prefix="poke-discovery-"))
    extra = [x for kv in args.set for x in ("-s", kv)]
    results = [run_seed(store, 0, extra)]
    with ThreadPoolExecutor(args.jobs) as pool:
        results += list(pool.map(lambda s: run_seed(store, s, extra), range(1, args.seeds)))
    ok = [r for r in results if "error" not in r]
    print(f"discovery benchmark, {len(results)} seeds, store {store}")
    print(f"{'seed':>4} {'found':>7} {'pruned':>7} {'contacts':>8} {'frames':>6} {'wall s':>7}  accumulated yaw (deg)")
    for r in results:
        if "error" in r:
            print(f"{r['seed']:>4}  ERROR {r['error']}")
            continue
        yaw = ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["yaw_deg"].items()))
        print(f"{r['seed']:>4} {r['movable_found']:>3}/{r['movable']:<3} "
              f"{r['immovable_pruned']:>3}/{r['immovable']:<3} "
              f"{r['contacts_non_target_steps']:>8} {r['frames']:>6} {r['wall_s']:>7.1f}  {yaw}")
    found = sum(r["movable_found"] for r in ok)
    movable = sum(r["movable"] for r in ok)
    pruned = sum(r["immovable_pruned"] for r in ok)
    immovable = sum(r["immovable"] for r in ok)
    yaws = [v for r in ok for v in r["yaw_deg"].values()]
    summary = {
        "seeds": len(results),
        "failed_seeds": [r["seed"] for r in results if "error" in r],
        "movable_found_pct": round(100 * found / max(movable, 1), 1),
        "immovable_pruned_pct": round(100 * pruned / max(immovable, 1), 1),
        "contacts_non_target_steps": sum(r["contacts_non_target_steps"] for r in ok),
        "objects_with_yaw_ge_120": f"{sum(y >= 120 for y in yaws)}/{len(yaws)}",
        "yaw_deg_min": min(yaws) if yaws else None,
        "yaw_deg_median": sorted(yaws)[len(yaws) // 2] if yaws else None,
        "default_scene_wall_s": results[0].get("wall_s"),
    }
    print(f"movable objects found   {summary['movable_found_pct']}%   (target 100%)")
    print(f"immovable pruned        {summary['immovable_pruned_pct']}%   (target 100%)")
    print(f"non-target arm contacts {summary['contacts_non_target_steps']} physics steps   (target 0)")
    print(f"objects rotated >= 120  {summary['objects_with_yaw_ge_120']}   "
          f"(min {summary['yaw_deg_min']}, median {summary['yaw_deg_median']})")
    print(f"default scene wall time {summary['default_scene_wall_s']} s   (target <= 180 s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": summary, "seeds": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
