"""The memorization ablation from artifact versions: PVNet trained on the synthetic set only,
on the recorded frames only, and on both (`make ablation-memorize`).

    .venv/bin/python bench/memorization_ablation.py [--store artifacts] [ARGS for poke run ...]

For each variant in configs/ablations/memorization/ it runs `poke run estimate_pose -c
<variant>` (only `train_pvnet` and `estimate_pose` run per variant), tags both versions with
the variant's name, scores the variant's poses as `evaluate_memorization` does (the scoring
functions, in this process: a bench script may read ground truth) and writes
`bench/out/memorization_ablation.md` (printed too): per object and variant, ADD(-S) before
and after ICP, 5 cm 5° after ICP and found, in %. `poke compare estimate_pose@both
estimate_pose@synthetic_only ...` compares the versions' params and their own metrics.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from poke_runs import REPO, output_path, poke, run_versions, version_folder

VARIANTS = ["both", "synthetic_only", "recorded_only"]
COLUMNS = [("add_rgb", "ADD(-S) RGB"), ("add_icp", "ADD(-S) ICP"), ("cm5deg_icp", "5cm5° ICP"), ("found", "found")]


def scores(store: Path, versions: dict[str, str]) -> dict:
    """Per true object, the variant's shares (``evaluate_memorization``'s scoring)."""
    from stages.evaluation.memorization_scores import MemorizationEvalParams, map_objects, score_estimates

    folder = {s: version_folder(store, s, v) for s, v in versions.items()}
    out = {s: (lambda name, s=s: output_path(folder[s], name)) for s in folder}
    p = MemorizationEvalParams()
    mapping = map_objects(out["synthesize"]("synthetic"), out["test_scenes"]("gt"), out["poke"]("gt"),
                          out["masks"]("masks"), out["frames"]("frames"), out["reconstruct"]("poses"),
                          p.min_match_overlap, logging.getLogger("ablation"))
    shares, _ = score_estimates(out["estimate_pose"]("poses") / "poses.json", out["test_scenes"]("gt"), mapping, p)
    return shares


def main() -> None:
    import argparse

    sys.path.insert(0, str(REPO))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    opts, extra = ap.parse_known_args()
    store = opts.store
    extra = [*extra, "--store", str(store)]
    rows = {}
    for variant in VARIANTS:
        config = f"configs/ablations/memorization/{variant}.yaml"
        versions = run_versions(poke("run", "estimate_pose", "-c", config, *extra))
        for stage in ("train_pvnet", "estimate_pose"):
            poke("tag", f"{stage}@{versions[stage]}", variant, "--store", str(store))
        rows[variant] = scores(store, versions)
    lines = ["| object | variant | " + " | ".join(h for _, h in COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for name in sorted(rows["both"]):
        for variant in VARIANTS:
            r = rows[variant].get(name)
            if r:
                lines.append(f"| {name} | {variant} | " + " | ".join(f"{100 * r[k]:.1f}" for k, _ in COLUMNS) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    (REPO / "bench" / "out").mkdir(parents=True, exist_ok=True)
    (REPO / "bench" / "out" / "memorization_ablation.md").write_text(text)


if __name__ == "__main__":
    main()
