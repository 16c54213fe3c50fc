"""Stage ``baseline_tsdf``: the MaskFusion-like baseline of the paper's evaluation (Sec. IV-B).

ICP tracking and TSDF fusion of each object's masked depth in its frame, from the same initial
masks and pose tracks as the reconstruction (``stages/baselines/maskfusion.py``). Outputs
mirror ``mesh`` and ``reconstruct``'s poses, so ``evaluate`` scores it with the same metrics
(the "MF" rows).
"""

from __future__ import annotations

from pipeline import Stage
from stages.baselines.maskfusion import BaselineTSDFParams


def run(ctx) -> None:
    import json

    from stages.baselines.maskfusion import track_and_fuse
    from stages.geometry.registration import one_openmp_thread
    from stages.recording.reader import Recording
    from stages.tracking.pose_tracks import read_pose_tracks, write_pose_tracks

    p: BaselineTSDFParams = ctx.params.baseline_tsdf
    rec = Recording(ctx.inputs["recording"])
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    tracks = read_pose_tracks(ctx.inputs["poses"])
    if not tracks:
        raise ValueError(f"{ctx.inputs['poses']}: no object pose tracks: nothing to fuse")
    out_meshes = ctx.outputs["meshes"]
    out_meshes.mkdir()
    with one_openmp_thread():  # byte-identical tracks from run to run
        refined, stats = track_and_fuse(rec, kept, tracks, ctx.inputs["masks"], out_meshes, p, ctx.progress, ctx.log)
    write_pose_tracks(ctx.outputs["poses"], refined, rec.stamps_ns(),
                      "T_world_object, metres; pose_init tracks" + (" re-tracked by ICP against the fused model"
                                                                    if p.track_against_model else ""))
    ctx.metrics["objects"] = stats


STAGE = Stage(
    name="baseline_tsdf",
    run=run,
    inputs={"recording": "poke.recording", "masks": "masks.masks", "poses": "pose_init.poses",
            "frames": "frames.frames"},
    params={"baseline_tsdf": BaselineTSDFParams},
    outputs={"meshes": "meshes", "poses": "poses"},
    description="MaskFusion-like baseline: TSDF fusion of the masked depth in each object's frame (open3d)",
)
