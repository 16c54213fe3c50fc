"""The ``evaluate`` stage's tables, shaped like the paper's Tables I and II: the initial masks
and poses (``init``), and the reconstruction's pose errors, geometry and segmentation beside
``pose_init``'s and the MaskFusion-like baseline's (``reconstruction``, Markdown and CSV).
Definitions: ``docs/metrics.md``.

Each results dict maps an object's ground-truth name to its figures (``scoring.py``): pose
errors in degrees and centimetres, Chamfer distance (x1000 m²), F-score at 1 cm, normal
consistency, mask IoU.
"""

from __future__ import annotations

from pathlib import Path

_CSV_HEADER = ("object,method,rot_mean_deg,rot_max_deg,trans_mean_cm,trans_max_cm,chamfer,fscore,normal_consistency,"
               "mask_iou,chamfer_whole,fscore_whole,normal_consistency_whole")


def _f(v, fmt):
    return "—" if v is None else format(v, fmt)


def _write(folder: Path, stem: str, suffix: str, lines: list[str]) -> str:
    text = "\n".join(lines) + "\n"
    (folder / stem).with_suffix(suffix).write_text(text)
    return text


def init_table(init_results: dict) -> list[str]:
    """The ``init`` table's lines: per object, the flow masks' IoU and ``pose_init``'s errors."""
    rows = ["Initial masks and poses (flow masks; scene flow + least squares + ICP)", "",
            "| object | mask IoU | rotation mean / max (deg) | translation mean / max (cm) |", "|---|---|---|---|"]
    for name, r in init_results.items():
        rows.append(f"| {name} | {r['mask_iou']:.3f} | {r['rot_mean_deg']:.2f} / {r['rot_max_deg']:.2f} | "
                    f"{r['trans_mean_cm']:.2f} / {r['trans_max_cm']:.2f} |")
    return rows


def _methods(name: str, init_results: dict, results: dict, mf_results: dict) -> list[tuple[str, dict]]:
    return ([("init", init_results[name])] + ([("MF", mf_results[name])] if name in mf_results else [])
            + [("ours", results[name])])


def pose_tables(init_results: dict, results: dict, mf_results: dict, in_view_fraction: float,
                kept_frames: int | None) -> list[str]:
    """Table I's lines (each method's pose errors per object), then the same over the frames in
    view and over the moving and resting frames, where the results hold them."""
    lines = ["Table I: object pose errors over the kept frames (relative to the first frame)", "",
             "| object | method | rotation mean / max (deg) | translation mean / max (cm) |", "|---|---|---|---|"]
    for name in results:
        for method, x in _methods(name, init_results, results, mf_results):
            lines.append(f"| {name} | {method} | {x['rot_mean_deg']:.2f} / {x['rot_max_deg']:.2f} | "
                         f"{x['trans_mean_cm']:.2f} / {x['trans_max_cm']:.2f} |")
    if any("in_view_frames" in r for r in results.values()):
        of = f" of {kept_frames}" if kept_frames else ""
        lines += ["", f"Table I, in view: the same over the frames where at least {in_view_fraction:.0%} of the object "
                      "is in view (its largest true pixel count over the kept frames)", "",
                  "| object | frames in view | method | rotation mean / max (deg) | translation mean / max (cm) |",
                  "|---|---|---|---|---|"]
        for name in results:
            for method, x in _methods(name, init_results, results, mf_results):
                lines.append(f"| {name} | {x['in_view_frames']}{of} | {method} | "
                             f"{_f(x['rot_mean_deg_in_view'], '.2f')} / {_f(x['rot_max_deg_in_view'], '.2f')} | "
                             f"{_f(x['trans_mean_cm_in_view'], '.2f')} / {_f(x['trans_max_cm_in_view'], '.2f')} |")
    if any("moving_frames" in r for r in results.values()):
        lines += ["", "Table I, moving and resting: the rotation and translation means over the frames in which the "
                      "object truly moves, and over the others", "",
                  "| object | frames moving | method | rotation mean, moving / resting (deg) | "
                  "translation mean, moving / resting (cm) |", "|---|---|---|---|---|"]
        for name in results:
            for method, x in _methods(name, init_results, results, mf_results):
                lines.append(f"| {name} | {x['moving_frames']} | {method} | {_f(x['rot_mean_deg_moving'], '.2f')} / "
                             f"{_f(x['rot_mean_deg_rest'], '.2f')} | {_f(x['trans_mean_cm_moving'], '.3f')} / "
                             f"{_f(x['trans_mean_cm_rest'], '.3f')} |")
    return lines


def geometry_table(results: dict, mf_results: dict, discovery: dict) -> list[str]:
    """Table II's lines (the meshes' geometry and the masks per object, the baseline's and
    ours), then the discovery counts."""
    lines = ["Table II: geometry and segmentation (C.D. x1000 m², F-score at 1 cm, N.C.; mask IoU: MF = the "
             "initial flow masks it was given, ours = rendered). Each geometry figure on the true model's visible "
             "outer surface, then on its whole mesh as it is (inner faces of a multi-part model included)", "",
             "| object | method | C.D. visible / whole | F-score visible / whole | N.C. visible / whole | mask IoU |",
             "|---|---|---|---|---|---|"]
    for name, r in results.items():
        for method, x in ([("MF", mf_results[name])] if name in mf_results else []) + [("ours", r)]:
            cells = [f"{_f(x.get(k), fmt)} / {_f(x.get(k + '_whole'), fmt)}"
                     for k, fmt in (("chamfer", ".4f"), ("fscore", ".3f"), ("normal_consistency", ".3f"))]
            lines.append(f"| {name} | {method} | {' | '.join(cells)} | {x['mask_iou']:.3f} |")
    d = discovery
    lines += ["", f"Discovery: movable objects found {d['movable_found']}/{d['movable']}, "
                  f"immovable proposals pruned {d['immovable_pruned']}/{d['immovable']}, "
                  f"proposals never poked {d.get('not_poked', 0)}"]
    return lines


def reconstruction_csv(init_results: dict, results: dict, mf_results: dict) -> list[str]:
    """The ``reconstruction`` CSV's lines: one per object and method, every figure."""
    csv = [_CSV_HEADER]
    for name in results:
        i = init_results[name]
        csv.append(f"{name},init,{i['rot_mean_deg']},{i['rot_max_deg']},{i['trans_mean_cm']},{i['trans_max_cm']},"
                   f",,,{i['mask_iou']},,,")
        for method, x in _methods(name, init_results, results, mf_results)[1:]:
            csv.append(f"{name},{method},{x['rot_mean_deg']},{x['rot_max_deg']},{x['trans_mean_cm']},"
                       f"{x['trans_max_cm']},{x.get('chamfer')},{x.get('fscore')},{x.get('normal_consistency')},"
                       f"{x['mask_iou']},{x.get('chamfer_whole')},{x.get('fscore_whole')},"
                       f"{x.get('normal_consistency_whole')}")
    return csv


def write_tables(tables: Path, init_results: dict, results: dict, discovery: dict, mf_results: dict | None = None,
                 in_view_fraction: float = 0.5, kept_frames: int | None = None) -> str:
    """Write ``init`` (Markdown) and ``reconstruction`` (Markdown and CSV) into the folder
    ``tables``; returns the ``reconstruction`` Markdown."""
    mf_results = mf_results or {}
    _write(tables, "init", ".md", init_table(init_results))
    lines = pose_tables(init_results, results, mf_results, in_view_fraction, kept_frames)
    lines += [""] + geometry_table(results, mf_results, discovery)
    text = _write(tables, "reconstruction", ".md", lines)
    _write(tables, "reconstruction", ".csv", reconstruction_csv(init_results, results, mf_results))
    return text
