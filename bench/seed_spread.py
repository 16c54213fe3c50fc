"""How much the default's figures move with the training seed alone (`make bench-seeds`).

    .venv/bin/python bench/seed_spread.py [--seeds 0 1 2] [--store artifacts] [ARGS for poke run ...]

For each seed it runs `poke run evaluate -s reconstruct.seed=<seed>` (the same recording,
masks and initial poses: only `reconstruct` and what follows it run per seed; seed 0 is the
default's own version) and writes
- `bench/out/seed_spread` (Markdown): per object and metric, the value at each seed, their mean
  and range, and the issue's target; per seed, how many of the per-object targets it meets;
- `bench/out/seed_spread` (JSON): the same numbers.
A target met at one seed and missed at another is within the training's own spread. Per
seed it also counts the figures that beat `init` (`metrics.init`: the four pose figures and
the mask IoU of each object, the issue's "each better than init").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from poke_runs import poke, run_versions

REPO = Path(__file__).resolve().parents[1]
# the reconstruction issue's per-object targets: metric -> (bound, "<=" or ">=")
TARGETS = {
    "rot_mean_deg": (3.0, "<="), "rot_max_deg": (8.0, "<="), "trans_mean_cm": (0.5, "<="), "trans_max_cm": (1.5, "<="),
    "chamfer": (0.05, "<="), "fscore": (0.93, ">="), "normal_consistency": (0.85, ">="), "mask_iou": (0.85, ">="),
}


def meets(value: float, metric: str) -> bool:
    bound, sense = TARGETS[metric]
    return value <= bound if sense == "<=" else value >= bound


# the figures `init` has too, and which way is better
BEAT_INIT = {"rot_mean_deg": "<", "rot_max_deg": "<", "trans_mean_cm": "<", "trans_max_cm": "<", "mask_iou": ">"}


def figures_beating_init(objects: dict, init: dict) -> tuple[int, int]:
    """(how many, of how many) of each object's ``BEAT_INIT`` figures in ``objects`` are
    strictly better than the same figure in ``init`` (both: name -> metric -> value)."""
    better = [objects[n][m] < init[n][m] if sense == "<" else objects[n][m] > init[n][m]
              for n in objects for m, sense in BEAT_INIT.items()]
    return sum(better), len(better)


def seed_metrics(store: Path, seed: int, extra: list[str]) -> dict:
    """Bring the default at this seed up to date; its evaluate version and per-object metrics."""
    versions = run_versions(poke("run", "evaluate", "-s", f"reconstruct.seed={seed}", "--store", str(store), *extra))
    ev = json.loads(poke("show", f"evaluate@{versions['evaluate']}", "--json", "--store", str(store)))
    return {"evaluate": versions["evaluate"], "reconstruct": versions["reconstruct"],
            "objects": ev["metrics"]["objects"], "init": ev["metrics"]["init"]["objects"]}


def spread_table(results: dict[int, dict]) -> str:
    seeds = sorted(results)
    objects = list(results[seeds[0]]["objects"])
    head = "| object | metric | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | range | target |"
    lines = [head, "|" + "---|" * (len(seeds) + 5)]
    for name in objects:
        for metric, (bound, sense) in TARGETS.items():
            vals = [results[s]["objects"][name][metric] for s in seeds]
            cells = [f"**{v:.4g}**" if meets(v, metric) else f"{v:.4g}" for v in vals]
            mean = sum(vals) / len(vals)
            lines.append(f"| {name} | {metric} | " + " | ".join(cells)
                         + f" | {mean:.4g} | {min(vals):.4g}–{max(vals):.4g} | {sense} {bound:g} |")
    met = [sum(meets(results[s]["objects"][n][m], m) for n in objects for m in TARGETS) for s in seeds]
    total = len(objects) * len(TARGETS)
    lines.append("")
    lines.append("targets met (bold above): " + ", ".join(f"seed {s}: {k} of {total}" for s, k in zip(seeds, met)))
    beat = [figures_beating_init(results[s]["objects"], results[s]["init"]) for s in seeds]
    lines.append("figures better than init: " + ", ".join(f"seed {s}: {k} of {n}" for s, (k, n) in zip(seeds, beat)))
    lines.append("versions: " + ", ".join(f"seed {s}: reconstruct {results[s]['reconstruct']}, "
                                          f"evaluate {results[s]['evaluate']}" for s in seeds))
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out")
    args, extra = ap.parse_known_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for seed in args.seeds:
        print(f"seed_spread: seed {seed}", flush=True)
        results[seed] = seed_metrics(args.store, seed, extra)
    table = spread_table(results)
    out = args.out / "seed_spread"
    out.with_suffix(".md").write_text(table)
    out.with_suffix(".json").write_text(json.dumps({str(s): r for s, r in results.items()}, indent=1))
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
