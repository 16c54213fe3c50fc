"""Stage ``evaluate``: the system's figures against the simulator's ground truth.

This first part scores the initial masks and pose tracks (metrics under ``init``): per
discovered object, the mask IoU accumulated over the frames where it has a mask, and the
pose errors relative to the first frame (mean and max over the kept frames). Objects are
matched to the ground-truth object their masks overlap most. ``tables/init.md``
prints the table.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import Stage


@dataclass
class EvaluateParams:
    min_match_overlap: float = 0.3  # share of an object's mask pixels on the matched true object


def run(ctx) -> None:
    import json

    import imageio.v3 as iio
    import numpy as np

    from stages.metrics import accumulated_iou, relative_pose_errors

    p: EvaluateParams = ctx.params.evaluate
    gt_dir, masks_dir = ctx.inputs["gt"], ctx.inputs["masks"]
    gt = json.loads((gt_dir / "gt.json").read_text())
    gt_poses = json.loads((gt_dir / "poses.json").read_text())["frames"]
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    est = json.loads((ctx.inputs["poses"] / "poses.json").read_text())["objects"]
    label_of_name = {o["name"]: o["label"] for o in gt["objects"]}
    seg = {t: iio.imread(gt_dir / "segmentation" / f"{t:06d}.png") for t in kept}
    ours = {t: iio.imread(masks_dir / f"{t:06d}.png") for t in kept}
    results = {}
    for obj, track in sorted(est.items(), key=lambda kv: int(kv[0])):
        k = int(obj) + 1
        frames = [t for t in kept if (ours[t] == k).any()]
        counts = {name: sum(int(((ours[t] == k) & (seg[t] == lab)).sum()) for t in frames)
                  for name, lab in label_of_name.items()}
        total = sum(int((ours[t] == k).sum()) for t in frames)
        name = max(counts, key=counts.get)
        if counts[name] < p.min_match_overlap * total:
            ctx.log.warning("object %s matches no ground-truth object (best: %s, %d px)", obj, name, counts[name])
            continue
        lab = label_of_name[name]
        iou = accumulated_iou((ours[t] == k, seg[t] == lab) for t in frames)
        T_est = [np.array(track[t]["T_world_object"]) for t in kept]
        T_gt = [np.array(gt_poses[t]["T_world_object"][name]) for t in kept]
        rot, trans = relative_pose_errors(T_est, T_gt)
        results[name] = {
            "proposal": int(obj), "mask_iou": round(iou, 4), "mask_frames": len(frames),
            "rot_mean_deg": round(float(rot.mean()), 3), "rot_max_deg": round(float(rot.max()), 3),
            "trans_mean_cm": round(float(trans.mean()), 3), "trans_max_cm": round(float(trans.max()), 3),
        }
    tables = ctx.outputs["tables"]
    tables.mkdir()
    rows = ["| object | mask IoU | rotation mean / max (deg) | translation mean / max (cm) |", "|---|---|---|---|"]
    for name, r in results.items():
        rows.append(f"| {name} | {r['mask_iou']:.3f} | {r['rot_mean_deg']:.2f} / {r['rot_max_deg']:.2f} | "
                    f"{r['trans_mean_cm']:.2f} / {r['trans_max_cm']:.2f} |")
    (tables / "init.md").write_text("Initial masks and poses (flow masks; scene flow + least squares + ICP)\n\n"
                                    + "\n".join(rows) + "\n")
    ctx.metrics["init"] = {"objects": results}
    print("\n".join(rows))


STAGE = Stage(
    name="evaluate",
    run=run,
    inputs={"gt": "poke.gt", "masks": "masks.masks", "poses": "pose_init.poses", "frames": "frames.frames"},
    params={"evaluate": EvaluateParams},
    outputs={"tables": "tables"},
    description="metrics against the simulator's ground truth (init masks and poses so far)",
)
