"""Reconstruction speed benchmark: the default model and the paper's on the same recording,
under equal wall-clock training budgets.

    .venv/bin/python bench/recon_speed.py [--budgets 120 300 600] [--store artifacts]
                                          [--json bench/out/recon_speed.json]

For each variant and budget, `poke run evaluate -s reconstruct.schedule.max_train_s=B`
(every upstream version is shared, so only `reconstruct`, `mesh` and `evaluate` run; both
variants get the same `COMMON` overrides: few rendered masks, 2 mm mesh voxels). It
writes per object the F-score and the mean rotation error against the budget, a PNG plot of
both, and the ratio of the times the two variants need to reach a mean F-score of 0.9 (the
smallest budget at which they do; "not reached" when neither budget sufficed).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

from poke_runs import poke_cmd, run_versions

REPO = Path(__file__).resolve().parents[1]
VARIANTS = {"default": [], "paper": ["-c", "configs/variants/paper.yaml"]}
# the same for both variants: the bench scores geometry and poses, so the rendered masks and
# previews are kept few, and meshes use 2 mm voxels (the paper's MLP is slow to query)
COMMON = ["-s", "reconstruct.mask_frame_stride=120", "-s", "reconstruct.preview_frames=0", "-s", "mesh.voxel_m=0.002",
          "-s", "mesh.colour_views=4"]


def run_budget(store: Path, variant: str, budget: float) -> dict:
    args = [*VARIANTS[variant], *COMMON, "-s", f"reconstruct.schedule.max_train_s={budget}"]
    t0 = time.monotonic()
    proc = subprocess.run([*poke_cmd(), "run", "evaluate", "--store", str(store), *args], cwd=REPO,
                          capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        return {"variant": variant, "budget_s": budget, "error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
    versions = run_versions(proc.stdout)

    def show(stage: str) -> dict:
        return json.loads(subprocess.run([*poke_cmd(), "show", f"{stage}@{versions[stage]}", "--json", "--store",
                                          str(store)], cwd=REPO, capture_output=True, text=True, check=True).stdout)

    ev, rc = show("evaluate"), show("reconstruct")
    objects = {name: {"fscore": r.get("fscore"), "rot_mean_deg": r["rot_mean_deg"], "chamfer": r.get("chamfer")}
               for name, r in ev["metrics"]["objects"].items()}
    fs = [o["fscore"] or 0.0 for o in objects.values()]
    return {"variant": variant, "budget_s": budget, "wall_s": round(wall, 1),
            "iterations": rc["metrics"]["iterations"], "train_s": rc["metrics"]["train_s"],
            "objects": objects, "mean_fscore": round(sum(fs) / max(len(fs), 1), 4),
            "mean_rot_deg": round(sum(o["rot_mean_deg"] for o in objects.values()) / max(len(objects), 1), 3)}


def time_to_fscore(rows: list[dict], variant: str, target: float = 0.9):
    ok = [r["budget_s"] for r in rows if r["variant"] == variant and "error" not in r and r["mean_fscore"] >= target]
    return min(ok) if ok else None


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for variant in VARIANTS:
        rs = sorted((r for r in rows if r["variant"] == variant and "error" not in r), key=lambda r: r["budget_s"])
        if not rs:
            continue
        x = [r["budget_s"] / 60 for r in rs]
        for name in rs[0]["objects"]:
            axes[0].plot(x, [r["objects"][name]["fscore"] or 0 for r in rs], "o-", label=f"{variant}: {name}")
            axes[1].plot(x, [r["objects"][name]["rot_mean_deg"] for r in rs], "o-", label=f"{variant}: {name}")
    axes[0].axhline(0.9, color="grey", lw=0.8, ls="--")
    axes[0].set(xlabel="training budget (min)", ylabel="F-score @ 1 cm", ylim=(0, 1),
                title="mesh F-score against the training budget")
    axes[1].set(xlabel="training budget (min)", ylabel="rotation error mean (deg)",
                title="pose rotation error against the training budget")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budgets", type=float, nargs="+", default=[120, 300, 600])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    ap.add_argument("--json", type=Path, default=REPO / "bench" / "out" / "recon_speed.json")
    args = ap.parse_args()
    rows = []
    for variant in args.variants:
        for budget in args.budgets:
            r = run_budget(args.store, variant, budget)
            rows.append(r)
            print(json.dumps(r), flush=True)
    summary = {v: time_to_fscore(rows, v) for v in args.variants}
    ratio = (summary["paper"] / summary["default"]) if summary.get("paper") and summary.get("default") else None
    out = {"rows": rows, "time_to_fscore_0.9_s": summary, "ratio_paper_over_default": ratio}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    plot(rows, args.json.with_suffix(".png"))
    print("\n| variant | budget (min) | iterations | mean F-score | mean rotation error (deg) |")
    print("|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['variant']} | {r['budget_s'] / 60:g} | failed: {r['error']} | | |")
        else:
            print(f"| {r['variant']} | {r['budget_s'] / 60:g} | {r['iterations']} | {r['mean_fscore']:.3f} | "
                  f"{r['mean_rot_deg']:.2f} |")
    print(f"\ntime to mean F-score 0.9: {summary}; ratio paper/default: {ratio if ratio else 'not measurable'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
