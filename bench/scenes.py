"""The DAG over generated scenes (`scene.generator`): poking, discovery and every per-object
figure, per scene and in aggregate.

    .venv/bin/python bench/scenes.py --seeds 101 102 103 [--until evaluate] [--jobs 1]
        [--store artifacts] [--json bench/out/scenes.json] [--png bench/out/scenes.png] [ARGS ...]
    .venv/bin/python bench/scenes.py --n 12          # the report seeds, REPORT_SEEDS[:12]

Each seed runs `poke run <until> -c configs/scenes/generated.yaml -s scene.generator.seed=N`
(ARGS after the options go to every run). Per scene: pokes executed and planned (executed
plus skipped: every poke the policy wanted), proposals with fewer than 3 executed pokes and
why, movable objects found, fixed ones pruned and proposals never poked; with `--until
evaluate` also each object's figures, which of the reconstruction issue's targets they meet,
and how many beat MF's. The aggregate
(`aggregate` in the JSON): `movable_found_share`, `fixed_pruned_share`, `not_poked`,
`objects_all_targets_share`, `median_rot_mean_deg`, `pokes_executed_share`, `beats_mf_share`,
each figure's median, 90th percentile and worst; the PNG shows their distributions.

The report seeds below were fixed before any tuning on generated scenes; tune on others
(`TUNING_SEEDS`) and report these.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from poke_runs import poke_cmd, run_versions
from seed_spread import TARGETS, meets

REPO = Path(__file__).resolve().parents[1]
REPORT_SEEDS = list(range(101, 113))  # 12 scenes never looked at while choosing params
TUNING_SEEDS = list(range(0, 10))
MIN_POKES = 3  # the "every proposal gets >= 3 executed pokes"


def _show(store: Path, stage: str, version: str) -> dict:
    out = subprocess.run([*poke_cmd(), "show", f"{stage}@{version}", "--json", "--store", str(store)], cwd=REPO,
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out)


def poking_summary(poke_meta: dict) -> dict:
    """Pokes and discovery of one scene from its `poke` version's manifest (metrics and the
    `gt` output's proposal -> object matching, which this benchmark may read)."""
    m = poke_meta["metrics"]
    gt = json.loads((Path(poke_meta["path"]) / "gt" / "gt.json").read_text())
    log = json.loads((Path(poke_meta["path"]) / "poke_log.json").read_text())
    objects = {o["name"]: o["movable"] for o in gt["objects"]}
    obj_of = {int(k): v["object"] for k, v in gt["proposals"].items()}
    found = {obj_of[p] for p in m["discovered"] if obj_of.get(p)}
    pruned = {obj_of[p] for p in m["pruned"] if obj_of.get(p)}
    executed = {int(k): v for k, v in m["pokes_executed"].items()}
    few = {}
    for pid, n in executed.items():
        if n < MIN_POKES and int(pid) not in m["pruned"]:
            reasons = [e.get("reason", e["status"]) for e in log if e["proposal"] == pid and e["status"] != "executed"]
            few[str(pid)] = {"object": obj_of.get(pid), "pokes": n, "why": reasons[-1] if reasons else "none"}
    movable = {n for n, mv in objects.items() if mv}
    fixed = {n for n, mv in objects.items() if not mv}
    return {"objects": sorted(objects), "movable": len(movable), "fixed": len(fixed),
            "movable_found": len(found & movable), "fixed_pruned": len((pruned - found) & fixed),
            "movable_pruned_wrongly": sorted(pruned & movable), "fixed_kept": sorted(found & fixed),
            "not_poked": [obj_of.get(p) for p in m.get("not_poked", [])],
            "pokes_executed": sum(executed.values()),
            "pokes_planned": sum(executed.values()) + sum(m["pokes_skipped"].values()),
            "fewer_than_3_pokes": few, "view_spread_deg": m.get("view_spread_deg", {})}


def object_figures(ev_meta: dict) -> dict:
    """Per object: its figures (the geometry on the visible surface, and on the whole mesh as
    ``*_whole``), the targets it misses (visible-surface figures), and its figures better
    than MF's."""
    ours, mf = ev_meta["metrics"]["objects"], ev_meta["metrics"].get("mf", {}).get("objects", {})
    out = {}
    for name, r in ours.items():
        figs = {k: r[k] for k in TARGETS if r.get(k) is not None}
        missed = sorted(k for k, v in figs.items() if not meets(v, k))
        better = [(figs[k] < mf[name][k]) if TARGETS[k][1] == "<=" else (figs[k] > mf[name][k])
                  for k in figs if name in mf and mf[name].get(k) is not None]
        whole = {f"{k}_whole": r.get(f"{k}_whole") for k in ("chamfer", "fscore", "normal_consistency")}
        out[name] = {**figs, **whole, "missed": missed, "beats_mf": [int(sum(better)), len(better)]}
    return out


def run_scene(store: Path, seed: int, until: str, extra: list[str]) -> dict:
    t0 = time.monotonic()
    args = ["-c", "configs/scenes/generated.yaml", "-s", f"scene.generator.seed={seed}", "--store", str(store), *extra]
    proc = subprocess.run([*poke_cmd(), "run", until, *args], cwd=REPO, capture_output=True, text=True)
    wall = round(time.monotonic() - t0, 1)
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout or "failed").strip().splitlines()
        return {"seed": seed, "error": lines[-1] if lines else "failed", "wall_s": wall}
    versions = run_versions(proc.stdout)
    poke_meta = _show(store, "poke", versions["poke"])
    out = {"seed": seed, "wall_s": wall, "poke": versions["poke"], **poking_summary(poke_meta)}
    if "evaluate" in versions:
        out["figures"] = object_figures(_show(store, "evaluate", versions["evaluate"]))
    return out


def _spread(values: list[float]) -> dict:
    if not values:
        return {}
    v = np.asarray(values, dtype=float)
    return {"median": round(float(np.median(v)), 4), "p90": round(float(np.percentile(v, 90)), 4),
            "worst_low": round(float(v.min()), 4), "worst_high": round(float(v.max()), 4), "n": len(v)}


def aggregate(results: list[dict]) -> dict:
    ok = [r for r in results if "error" not in r]
    total = lambda key: sum(r[key] for r in ok)  # noqa: E731
    share = lambda num, den: round(total(num) / total(den), 4) if total(den) else None  # noqa: E731
    objs = [f for r in ok for f in r.get("figures", {}).values()]
    beats = [sum(f["beats_mf"][0] for f in objs), sum(f["beats_mf"][1] for f in objs)]
    agg = {"scenes": len(results), "failed_seeds": [r["seed"] for r in results if "error" in r],
           "movable_found_share": share("movable_found", "movable"),
           "fixed_pruned_share": share("fixed_pruned", "fixed"),
           "not_poked": sum(len(r["not_poked"]) for r in ok),
           "proposals_under_3_pokes": sum(len(r["fewer_than_3_pokes"]) for r in ok),
           "pokes_executed_share": share("pokes_executed", "pokes_planned")}
    if objs:
        agg["objects_all_targets_share"] = round(sum(not f["missed"] for f in objs) / len(objs), 4)
        agg["median_rot_mean_deg"] = round(float(np.median([f["rot_mean_deg"] for f in objs])), 4)
        agg["beats_mf_share"] = round(beats[0] / max(beats[1], 1), 4)
        agg["figures"] = {k: _spread([f[k] for f in objs if k in f]) for k in TARGETS}
    return agg


def plot(results: list[dict], path: Path) -> None:
    """Box plots of each per-object figure over the scenes' objects, the target as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objs = [f for r in results if "error" not in r for f in r.get("figures", {}).values()]
    keys = [k for k in TARGETS if any(k in f for f in objs)]
    fig, axes = plt.subplots(1, max(len(keys), 1), figsize=(2.2 * max(len(keys), 1), 3.2))
    for ax, k in zip(np.atleast_1d(axes), keys):
        ax.boxplot([f[k] for f in objs if k in f], widths=0.5)
        ax.axhline(TARGETS[k][0], color="tab:red", lw=1, ls="--")
        ax.set_title(k, fontsize=8)
        ax.set_xticks([])
    fig.suptitle(f"{len(objs)} objects over {len(results)} generated scenes (red: target)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(results: list[dict], agg: dict) -> None:
    print(f"{'seed':>5} {'pokes':>9} {'found':>7} {'pruned':>7} {'<3 pokes':>8} {'wall s':>7}  objects")
    for r in results:
        if "error" in r:
            print(f"{r['seed']:>5}  ERROR {r['error']}")
            continue
        pokes = f"{r['pokes_executed']}/{r['pokes_planned']}"
        found, pruned = f"{r['movable_found']}/{r['movable']}", f"{r['fixed_pruned']}/{r['fixed']}"
        print(f"{r['seed']:>5} {pokes:>9} {found:>7} {pruned:>7} {len(r['fewer_than_3_pokes']):>8} {r['wall_s']:>7.0f} "
              f"{', '.join(r['objects'])}")
    print(json.dumps(agg, indent=1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+")
    ap.add_argument("--n", type=int, default=12, help="the first N report seeds (without --seeds)")
    ap.add_argument("--until", default="evaluate", help="the stage each scene is brought up to (poke: poking only)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    ap.add_argument("--json", type=Path, default=REPO / "bench" / "out" / "scenes.json")
    ap.add_argument("--png", type=Path, default=REPO / "bench" / "out" / "scenes.png")
    args, extra = ap.parse_known_args()
    seeds = args.seeds if args.seeds else REPORT_SEEDS[:args.n]
    t0 = time.monotonic()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    done: list[dict] = []

    def scene(seed: int) -> dict:
        r = run_scene(args.store, seed, args.until, extra)
        done.append(r)  # the JSON so far after every scene: a long run cut short keeps what it did
        args.json.write_text(json.dumps({"scenes": sorted(done, key=lambda x: x["seed"]), "partial": True}, indent=1))
        print(f"scene {seed}: {'ERROR ' + r['error'] if 'error' in r else 'done'} in {r['wall_s']:.0f} s", flush=True)
        return r

    with ThreadPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        results = list(pool.map(scene, seeds))
    agg = {**aggregate(results), "wall_s": round(time.monotonic() - t0, 1), "until": args.until, "seeds": seeds}
    print_table(results, agg)
    args.json.write_text(json.dumps({"scenes": results, "aggregate": agg}, indent=1))
    if any("figures" in r for r in results):
        plot(results, args.png)
    return 1 if agg["failed_seeds"] else 0


if __name__ == "__main__":
    sys.exit(main())
