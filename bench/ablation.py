"""The ablation table of the paper's Table III, from artifact versions (`make ablation`).

    .venv/bin/python bench/ablation.py [--store artifacts] [--object cat] [ARGS for poke run ...]

For each variant in configs/ablations/ (the paper's full, no_sparsity, sparsity_all_frames,
no_fg_sampling, no_stagewise, and our no_rest_prior) it runs
`poke run evaluate -c configs/ablations/<variant>.yaml` (every shared upstream version is
reused: only `reconstruct` and what follows it run per variant), tags the variant's
`reconstruct`, `mesh` and `evaluate` versions with its name, and writes
- `bench/out/ablation` (Markdown, printed too): the paper's Table III, one row per variant and
  per object its rotation mean (°), translation mean (cm) and F-score, with the deltas against
  `full`, e.g. `0.052 (+0.004)`;
- `bench/out/ablation` (CSV): the full comparison of
  `poke compare reconstruct@full reconstruct@no_sparsity ... --metrics-of evaluate --csv`, the
  params that differ and rotation and translation mean / max, Chamfer and F-score per object,
  with their deltas;
- `bench/out/ablation_<object>.png`: the variants' meshes of one object side by side (Fig. 7).
A second run finds everything cached and only prints the table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from poke_runs import poke, run_versions

REPO = Path(__file__).resolve().parents[1]
VARIANTS = ["full", "no_sparsity", "sparsity_all_frames", "no_fg_sampling", "no_stagewise", "no_rest_prior"]
METRICS = ["objects.*.rot_mean_deg", "objects.*.rot_max_deg", "objects.*.trans_mean_cm", "objects.*.trans_max_cm",
           "objects.*.chamfer", "objects.*.fscore"]
# the figures of Table III per object: evaluate's metric, its column heading
TABLE_III = [("rot_mean_deg", "rot. mean (°)"), ("trans_mean_cm", "trans. mean (cm)"), ("fscore", "F-score")]
TABLE_FORMAT = "table III"  # part of the cache stamp: a table written in another shape is rewritten


def run_variant(store: Path, variant: str, extra: list[str]) -> dict[str, str]:
    """Bring the variant up to date; its stage -> version (from the run's own report)."""
    config = f"configs/ablations/{variant}.yaml"
    return run_versions(poke("run", "evaluate", "-c", config, "--store", str(store), *extra))


def cached_versions(store: Path, extra: list[str]) -> dict[str, dict[str, str] | None]:
    """Per variant, its stage -> version if no stage up to ``evaluate`` would run (each is up
    to date, or cached: a stored version matches its key), else None.

    The engine's own planner (what `poke status` prints), run in this process for all the
    variants: six `poke status` processes cost six interpreters importing every stage.
    ``extra`` may hold the -c / -s / --base arguments `poke run` takes.
    """
    import argparse

    from pipeline.fingerprint import CodeFingerprinter
    from pipeline.project import Project
    from pipeline.scheduler import Scheduler
    from pipeline.store import Store

    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("-c", "--config", action="append", default=[])
    ap.add_argument("-s", "--set", action="append", default=[])
    ap.add_argument("--base", type=Path)
    opts, _ = ap.parse_known_args(extra)
    project = Project.find(REPO, store)
    st = Store(project.store_root)
    dag = project.dag()
    code = CodeFingerprinter(project.root, st.memo)  # the variants share the code: hash it once
    found: dict[str, dict[str, str] | None] = {}
    for variant in VARIANTS:
        variant_config = REPO / "configs" / "ablations" / f"{variant}.yaml"
        config = project.config(dag, [variant_config, *opts.config], opts.set, opts.base)
        plans = Scheduler(project, dag, config, st, fingerprinter=code).plan(["evaluate"])
        ok = plans and all(pl.status in ("up-to-date", "restore") for pl in plans)
        found[variant] = {pl.stage: pl.version for pl in plans} if ok else None
    return found


def mesh_figure(store: Path, versions: dict[str, dict[str, str]], name: str, path: Path) -> None:
    """The variants' meshes of the object called ``name`` side by side, each in its first-frame pose."""
    import json

    import numpy as np
    import trimesh
    from PIL import Image, ImageDraw

    from stages.meshing.extraction import render_turntable

    tiles = []
    for variant, v in versions.items():
        ev = json.loads(poke("show", f"evaluate@{v['evaluate']}", "--json", "--store", str(store)))
        obj = ev["metrics"]["objects"][name]["proposal"]
        mesh_version = json.loads(poke("show", f"mesh@{v['mesh']}", "--json", "--store", str(store)))
        mesh_dir = Path(mesh_version["path"]) / "meshes"
        tile = path.with_name(f".{path.stem}_{variant}.png")
        mesh_path = mesh_dir / f"object_{obj}.ply"
        if mesh_path.exists():
            render_turntable(trimesh.load(mesh_path, force="mesh"), tile, views=1, size=320)
            img = Image.open(tile).convert("RGB")
        else:
            img = Image.new("RGB", (320, 320), "white")
        ImageDraw.Draw(img).text((8, 8), variant, fill=(0, 0, 0))
        tiles.append(np.asarray(img))
        tile.unlink(missing_ok=True)
    Image.fromarray(np.concatenate(tiles, axis=1)).save(path)


def variant_metrics(store: Path, versions: dict[str, dict[str, str]]) -> dict[str, dict[str, dict]]:
    """Per variant, its `evaluate` version's per-object metrics (object name -> metric -> value)."""
    from pipeline.project import Project
    from pipeline.store import Store

    st = Store(Project.find(REPO, store).store_root)
    return {variant: st.manifest("evaluate", v["evaluate"]).get("metrics", {}).get("objects", {})
            for variant, v in versions.items()}


def _with_delta(value, base) -> str:
    """``value`` to 3 decimals, with its difference from ``base`` when there is one: ``0.052 (+0.004)``."""
    if value is None:
        return "—"
    if base is None:
        return f"{value:.3f}"
    return f"{value:.3f} ({value - base:+.3f})"


def table_iii(metrics: dict[str, dict[str, dict]], baseline: str = "full") -> list[str]:
    """The Markdown lines of the paper's Table III from ``metrics`` (variant -> object name ->
    metric -> value, as `evaluate` writes them): a row per variant, and per object its
    rotation mean (°), translation mean (cm) and F-score, each with its delta against the
    ``baseline`` variant (none in the baseline's own row)."""
    objects = list(dict.fromkeys(name for by_object in metrics.values() for name in by_object))
    base = metrics.get(baseline, {})
    head = "| variant | " + " | ".join(f"{name}: {label}" for name in objects for _, label in TABLE_III) + " |"
    lines = [head, "|---|" + "---|" * (len(objects) * len(TABLE_III))]
    for variant, by_object in metrics.items():
        cells = []
        for name in objects:
            for key, _ in TABLE_III:
                value = by_object.get(name, {}).get(key)
                reference = None if variant == baseline else base.get(name, {}).get(key)
                cells.append(_with_delta(value, reference))
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    ap.add_argument("--object", default="cat", help="the object shown in the mesh figure")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out")
    args, extra = ap.parse_known_args()
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = args.out / f".ablation_{args.object}.versions"
    # check every variant (the planner runs nothing), then train the stale ones one
    # at a time: several reconstructions at once on the same CPU thrash
    versions = cached_versions(args.store, extra)
    for variant in VARIANTS:
        if versions[variant] is None:
            print(f"ablation: running {variant}", flush=True)
            versions[variant] = run_variant(args.store, variant, extra)
    table_md, figure = (args.out / "ablation").with_suffix(".md"), args.out / f"ablation_{args.object}.png"
    key = repr((TABLE_FORMAT, sorted((k, v["reconstruct"], v["mesh"], v["evaluate"]) for k, v in versions.items())))
    if table_md.exists() and figure.exists() and stamp.exists() and stamp.read_text() == key:
        table = table_md.read_text()  # nothing changed since the last time: the same table
    else:
        for variant, v in versions.items():
            for stage in ("reconstruct", "mesh", "evaluate"):
                poke("tag", f"{stage}@{v[stage]}", variant, "--store", str(args.store))
        specs = [f"reconstruct@{v}" for v in VARIANTS]
        metric_args = [x for m in METRICS for x in ("--metric", m)]
        poke("compare", *specs, "--metrics-of", "evaluate", *metric_args, "--csv",
             "-o", str(table_md.with_suffix(".csv")), "--store", str(args.store))
        lines = ["Table III: ablations (deltas against `full`; the full comparison is in the CSV beside this)", "",
                 *table_iii(variant_metrics(args.store, versions))]
        table = "\n".join(lines) + "\n"
        table_md.write_text(table)
        mesh_figure(args.store, versions, args.object, figure)
        stamp.write_text(key)
    print(table)
    print(f"full table: {table_md.with_suffix('.csv')}")
    print(f"mesh figure: {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
