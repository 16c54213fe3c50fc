"""Stage ``evaluate``: the system's figures against the simulator's ground truth.

Definitions as in ``DESIGN.md`` (the paper's official code). Discovered objects are matched
to the ground-truth object their initial masks overlap most. Per object:
- ``init``: mask IoU of the flow masks (accumulated over the frames where the object has a
  mask) and the pose errors of ``pose_init``;
- the reconstruction: pose errors of the refined tracks (relative to the first frame; mean
  and max over the kept frames), Chamfer distance, F-score at 1 cm and normal consistency of
  the mesh against the true model (both put in the world at the first frame with their own
  poses, no alignment fitted), and the IoU of the rendered masks over all rendered frames;
- the MaskFusion-like baseline (``baseline_tsdf``, the "MF" rows): its pose tracks and
  TSDF mesh scored the same way; its masks are the initial masks it was given;
- discovery: movable objects found, immovable proposals pruned.
Not in the paper: each pose figure is also given over the frames in which the object is in
view (``*_in_view``; the true segmentation shows at least ``in_view_fraction`` of the object's
largest pixel count over the kept frames). An object pushed out of the image, or hidden
behind the arm, leaves nothing to track, and its error in those frames says so little about
the method that the table prints both.
Also not in the paper: each pose figure over the frames in which the object truly moves
(``*_moving``: its true pose differs from the previous or the next kept frame's by more than
``moving_rotation_deg`` or ``moving_translation_m``) and over the others (``*_rest``), with
their count (``moving_frames``): a rest is seen for many frames and a push for few, so the two
say where the error is.
``tables/init.md`` and ``tables/reconstruction.md`` (+ ``.csv``) print them like the paper's
Tables I and II.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import Stage


@dataclass
class EvaluateParams:
    min_match_overlap: float = 0.3  # share of an object's mask pixels on the matched true object
    mesh_seed: int = 0
    # a frame shows an object "in view" when its true segmentation holds at least this share
    # of the object's largest pixel count over the kept frames
    in_view_fraction: float = 0.5
    # a kept frame is "moving" when the object's true pose differs from the previous or the
    # next kept frame's by more than this turn or shift
    moving_rotation_deg: float = 0.05
    moving_translation_m: float = 0.0001


def match_objects(ours: dict, seg: dict, label_of_name: dict, object_ids, min_overlap: float, log) -> dict:
    """Discovered object id -> ground-truth name (most overlapped by its initial masks)."""
    import numpy as np

    out = {}
    for obj in object_ids:
        k = obj + 1
        frames = [t for t in ours if (ours[t] == k).any()]
        counts = {name: sum(int(((ours[t] == k) & (seg[t] == lab)).sum()) for t in frames)
                  for name, lab in label_of_name.items()}
        total = sum(int((ours[t] == k).sum()) for t in frames)
        name = max(counts, key=counts.get)
        if total == 0 or counts[name] < min_overlap * total:
            log.warning("object %s matches no ground-truth object (best: %s, %d of %d px)", obj, name, counts[name], total)
            continue
        out[obj] = name
    return out


def per_frame_pose_errors(track, gt_poses, name: str, kept):
    """Rotation (deg) and translation (cm) error (len(kept),) each of ``track`` {frame: 4x4}."""
    import numpy as np

    from stages.evaluation.pose_metrics import relative_pose_errors

    return relative_pose_errors([np.asarray(track[t]) for t in kept],
                                [np.array(gt_poses[t]["T_world_object"][name]) for t in kept])


def pose_error_summary(rot, trans, in_view=None, moving=None) -> dict:
    """Mean and max of per-frame rotation (deg) and translation (cm) errors (F,) each; with
    ``in_view`` (F,) bool, the same over those frames too (``*_in_view``, None where there is
    none) and their count (``in_view_frames``); with ``moving`` (F,) bool, the same over those
    frames (``*_moving``) and over the others (``*_rest``), and their count (``moving_frames``)."""
    import numpy as np

    out = {"rot_mean_deg": round(float(rot.mean()), 3), "rot_max_deg": round(float(rot.max()), 3),
           "trans_mean_cm": round(float(trans.mean()), 3), "trans_max_cm": round(float(trans.max()), 3)}
    none = dict.fromkeys(out)  # a subset without frames
    if in_view is not None:
        sel = np.asarray(in_view, dtype=bool)
        seen = pose_error_summary(rot[sel], trans[sel]) if sel.any() else none
        out.update({f"{key}_in_view": v for key, v in seen.items()})
        out["in_view_frames"] = int(sel.sum())
    if moving is not None:
        sel = np.asarray(moving, dtype=bool)
        for suffix, part in (("moving", sel), ("rest", ~sel)):
            summary = pose_error_summary(rot[part], trans[part]) if part.any() else none
            out.update({f"{key}_{suffix}": v for key, v in summary.items()})
        out["moving_frames"] = int(sel.sum())
    return out


def moving_frames(T_true, rotation_deg: float, translation_m: float):
    """Which of the frames (F,) of a true track ``T_true`` (F, 4, 4, T_world_object, kept
    frames in time order) the object moves in: its pose differs from the previous or the next
    frame's by more than ``rotation_deg`` or ``translation_m`` (the shift of the object frame's
    origin) -> (F,) bool."""
    import numpy as np

    from stages.geometry.transforms import invert, rotation_angle

    T = np.asarray(T_true, dtype=np.float64)
    step = np.zeros(max(len(T) - 1, 0), dtype=bool)
    for i in range(len(T) - 1):
        E = invert(T[i]) @ T[i + 1]
        step[i] = np.degrees(rotation_angle(E[:3, :3])) > rotation_deg or np.linalg.norm(T[i + 1][:3, 3] - T[i][:3, 3]) > translation_m
    out = np.zeros(len(T), dtype=bool)
    out[:-1] |= step
    out[1:] |= step
    return out


def in_view_frames(pixel_counts, fraction: float):
    """Which frames show an object in view: its true pixel count (F,) at least ``fraction`` of
    its largest over those frames -> (F,) bool (all False for an object never seen)."""
    import numpy as np

    counts = np.asarray(pixel_counts, dtype=np.float64)
    if counts.size == 0 or counts.max() <= 0:
        return np.zeros(counts.shape, dtype=bool)
    return counts >= fraction * counts.max()


def run(ctx) -> None:
    import json

    import imageio.v3 as iio
    import numpy as np
    import trimesh

    from stages.evaluation.mesh_metrics import mesh_metrics
    from stages.evaluation.pose_metrics import accumulated_iou
    from stages.tracking.pose_tracks import read_pose_tracks

    p: EvaluateParams = ctx.params.evaluate
    gt_dir, masks_dir = ctx.inputs["gt"], ctx.inputs["masks"]
    gt = json.loads((gt_dir / "gt.json").read_text())
    gt_poses = json.loads((gt_dir / "poses.json").read_text())["frames"]
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    init = read_pose_tracks(ctx.inputs["poses"])
    refined = read_pose_tracks(ctx.inputs["recon_poses"])
    mf_poses = read_pose_tracks(ctx.inputs["mf_poses"])
    label_of_name = {o["name"]: o["label"] for o in gt["objects"]}
    model_of_name = {o["name"]: o["model"] for o in gt["objects"]}
    seg = {t: iio.imread(gt_dir / "segmentation" / f"{t:06d}.png") for t in kept}
    ours = {t: iio.imread(masks_dir / f"{t:06d}.png") for t in kept}
    rendered_dir = ctx.inputs["recon_masks"]
    rendered = {t: iio.imread(rendered_dir / f"{t:06d}.png") for t in kept if (rendered_dir / f"{t:06d}.png").exists()}
    names = match_objects(ours, seg, label_of_name, sorted(init), p.min_match_overlap, ctx.log)
    init_results, results, mf_results = {}, {}, {}
    curves: dict[str, dict[str, tuple]] = {}
    t0 = kept[0]

    def geometry(mesh_path, track, name):
        if not mesh_path.exists():
            return {"chamfer": None, "fscore": None, "normal_consistency": None}
        est = trimesh.load(mesh_path, force="mesh", process=False)
        est.apply_transform(track[t0])
        true = trimesh.load(gt_dir / model_of_name[name], force="mesh", process=False)
        true.apply_transform(np.array(gt_poses[t0]["T_world_object"][name]))
        return {k2: round(v, 4) for k2, v in mesh_metrics(est, true, seed=p.mesh_seed).items()}

    for obj, name in names.items():
        k, lab = obj + 1, label_of_name[name]
        frames = [t for t in kept if (ours[t] == k).any()]
        errors = {method: per_frame_pose_errors(track[obj], gt_poses, name, kept)
                  for method, track in (("init", init), ("MF", mf_poses), ("ours", refined)) if obj in track}
        view = in_view_frames([int((seg[t] == lab).sum()) for t in kept], p.in_view_fraction)
        moving = moving_frames([gt_poses[t]["T_world_object"][name] for t in kept], p.moving_rotation_deg,
                               p.moving_translation_m)
        curves[name] = (errors, view)
        init_results[name] = {"proposal": obj, "mask_iou": round(accumulated_iou((ours[t] == k, seg[t] == lab) for t in frames), 4),
                              "mask_frames": len(frames), **pose_error_summary(*errors["init"], view, moving)}
        r = {"proposal": obj, **pose_error_summary(*errors["ours"], view, moving),
             **geometry(ctx.inputs["meshes"] / f"object_{obj}.ply", refined[obj], name)}
        if obj in mf_poses:
            mf_results[name] = {"proposal": obj, **pose_error_summary(*errors["MF"], view, moving),
                                **geometry(ctx.inputs["mf_meshes"] / f"object_{obj}.ply", mf_poses[obj], name),
                                "mask_iou": init_results[name]["mask_iou"]}
        r["mask_iou"] = round(accumulated_iou((rendered[t] == k, seg[t] == lab) for t in rendered), 4)
        r["mask_frames"] = len(rendered)
        results[name] = r
    proposals = gt.get("proposals", {})
    movable = [pid for pid, v in proposals.items() if v["movable"]]
    immovable = [pid for pid, v in proposals.items() if not v["movable"]]
    discovery = {"movable_found": sum(1 for pid in movable if int(pid) in init),
                 "movable": len(movable),
                 "immovable_pruned": sum(1 for pid in immovable if int(pid) not in init),
                 "immovable": len(immovable)}
    tables = ctx.outputs["tables"]
    tables.mkdir()
    write_tables(tables, init_results, results, discovery, mf_results, p.in_view_fraction, len(kept))
    plot_pose_errors(curves, kept, tables / "pose_errors.png")
    ctx.metrics["init"] = {"objects": init_results}
    ctx.metrics["mf"] = {"objects": mf_results}
    ctx.metrics["objects"] = results
    ctx.metrics["discovery"] = discovery
    print((tables / "reconstruction.md").read_text())


def plot_pose_errors(curves: dict, kept: list[int], path) -> None:
    """``pose_errors.png``: per object (rows), rotation (deg) and translation (cm) error against
    the frame index for each method, the frames where the object is out of view shaded;
    ``curves`` {object: ({method: (rot (F,), trans (F,))}, in view (F,) bool)}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        return
    fig, axes = plt.subplots(len(curves), 2, figsize=(11, 2.6 * len(curves)), squeeze=False)
    for row, (name, (methods, view)) in zip(axes, curves.items()):
        for method, (rot, trans) in methods.items():
            row[0].plot(kept, rot, label=method, lw=1)
            row[1].plot(kept, trans, label=method, lw=1)
        for start, stop in out_of_view_spans(kept, view):
            for ax in row:
                ax.axvspan(start, stop, color="0.9", lw=0, zorder=0)
        row[0].set_ylabel(f"{name}\nrotation error (deg)")
        row[1].set_ylabel("translation error (cm)")
        if not all(view):
            row[0].plot([], [], color="0.85", lw=6, label="out of view")
        row[0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def out_of_view_spans(kept: list[int], view) -> list[tuple[float, float]]:
    """(first frame - 0.5, last frame + 0.5) of each run of consecutive kept frames whose
    ``view`` (F,) bool is False."""
    spans, start = [], None
    for i, (t, seen) in enumerate(zip(kept, view)):
        if not seen and start is None:
            start = t - 0.5
        if start is not None and (seen or i == len(kept) - 1):
            spans.append((start, (t if not seen else kept[i - 1]) + 0.5))
            start = None
    return spans


def _f(v, fmt):
    return "—" if v is None else format(v, fmt)


def write_tables(tables, init_results: dict, results: dict, discovery: dict, mf_results: dict | None = None,
                 in_view_fraction: float = 0.5, kept_frames: int | None = None) -> None:
    mf_results = mf_results or {}
    rows = ["| object | mask IoU | rotation mean / max (deg) | translation mean / max (cm) |", "|---|---|---|---|"]
    for name, r in init_results.items():
        rows.append(f"| {name} | {r['mask_iou']:.3f} | {r['rot_mean_deg']:.2f} / {r['rot_max_deg']:.2f} | "
                    f"{r['trans_mean_cm']:.2f} / {r['trans_max_cm']:.2f} |")
    (tables / "init.md").write_text("Initial masks and poses (flow masks; scene flow + least squares + ICP)\n\n"
                                    + "\n".join(rows) + "\n")
    lines = ["Table I: object pose errors over the kept frames (relative to the first frame)", "",
             "| object | method | rotation mean / max (deg) | translation mean / max (cm) |", "|---|---|---|---|"]
    csv = ["object,method,rot_mean_deg,rot_max_deg,trans_mean_cm,trans_max_cm,chamfer,fscore,normal_consistency,mask_iou"]
    def rows_of(name):
        return ([("init", init_results[name])] + ([("MF", mf_results[name])] if name in mf_results else [])
                + [("ours", results[name])])

    for name, r in results.items():
        i = init_results[name]
        for method, x in rows_of(name):
            lines.append(f"| {name} | {method} | {x['rot_mean_deg']:.2f} / {x['rot_max_deg']:.2f} | "
                         f"{x['trans_mean_cm']:.2f} / {x['trans_max_cm']:.2f} |")
        csv.append(f"{name},init,{i['rot_mean_deg']},{i['rot_max_deg']},{i['trans_mean_cm']},{i['trans_max_cm']},,,,{i['mask_iou']}")
        for method, x in rows_of(name)[1:]:
            csv.append(f"{name},{method},{x['rot_mean_deg']},{x['rot_max_deg']},{x['trans_mean_cm']},{x['trans_max_cm']},"
                       f"{x.get('chamfer')},{x.get('fscore')},{x.get('normal_consistency')},{x['mask_iou']}")
    if any("in_view_frames" in r for r in results.values()):
        of = f" of {kept_frames}" if kept_frames else ""
        lines += ["", f"Table I, in view: the same over the frames where at least {in_view_fraction:.0%} of the object "
                      "is in view (its largest true pixel count over the kept frames)", "",
                  "| object | frames in view | method | rotation mean / max (deg) | translation mean / max (cm) |",
                  "|---|---|---|---|---|"]
        for name in results:
            for method, x in rows_of(name):
                lines.append(f"| {name} | {x['in_view_frames']}{of} | {method} | {_f(x['rot_mean_deg_in_view'], '.2f')} / "
                             f"{_f(x['rot_max_deg_in_view'], '.2f')} | {_f(x['trans_mean_cm_in_view'], '.2f')} / "
                             f"{_f(x['trans_max_cm_in_view'], '.2f')} |")
    if any("moving_frames" in r for r in results.values()):
        lines += ["", "Table I, moving and resting: the rotation and translation means over the frames in which the "
                      "object truly moves, and over the others", "",
                  "| object | frames moving | method | rotation mean, moving / resting (deg) | "
                  "translation mean, moving / resting (cm) |", "|---|---|---|---|---|"]
        for name in results:
            for method, x in rows_of(name):
                lines.append(f"| {name} | {x['moving_frames']} | {method} | {_f(x['rot_mean_deg_moving'], '.2f')} / "
                             f"{_f(x['rot_mean_deg_rest'], '.2f')} | {_f(x['trans_mean_cm_moving'], '.3f')} / "
                             f"{_f(x['trans_mean_cm_rest'], '.3f')} |")
    lines += ["", "Table II: geometry and segmentation (C.D. x1000 m², F-score at 1 cm, N.C.; mask IoU: MF = the initial "
                  "flow masks it was given, ours = rendered)", "",
              "| object | method | C.D. | F-score | N.C. | mask IoU |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        for method, x in ([("MF", mf_results[name])] if name in mf_results else []) + [("ours", r)]:
            lines.append(f"| {name} | {method} | {_f(x.get('chamfer'), '.4f')} | {_f(x.get('fscore'), '.3f')} | "
                         f"{_f(x.get('normal_consistency'), '.3f')} | {x['mask_iou']:.3f} |")
    d = discovery
    lines += ["", f"Discovery: movable objects found {d['movable_found']}/{d['movable']}, "
                  f"immovable proposals pruned {d['immovable_pruned']}/{d['immovable']}"]
    (tables / "reconstruction.md").write_text("\n".join(lines) + "\n")
    (tables / "reconstruction.csv").write_text("\n".join(csv) + "\n")


STAGE = Stage(
    name="evaluate",
    run=run,
    inputs={"gt": "poke.gt", "masks": "masks.masks", "poses": "pose_init.poses", "frames": "frames.frames",
            "recon_poses": "reconstruct.poses", "recon_masks": "reconstruct.masks", "meshes": "mesh.meshes",
            "mf_poses": "baseline_tsdf.poses", "mf_meshes": "baseline_tsdf.meshes"},
    params={"evaluate": EvaluateParams},
    outputs={"tables": "tables"},
    description="metrics against the simulator's ground truth: init and reconstruction, shaped like the paper's tables",
)
