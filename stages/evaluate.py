"""Stage ``evaluate``: the system's figures against the simulator's ground truth.

Definitions as in ``docs/metrics.md`` (the paper's official code). Discovered objects are
matched to the ground-truth object their initial masks overlap most, then scored per object:
``init`` (the flow masks and ``pose_init``'s poses), the reconstruction, the MaskFusion-like
baseline (``baseline_tsdf``, the "MF" rows) and discovery (``stages/evaluation/scoring.py``).
Not in the paper: each pose figure also over the frames in which the object is in view
(``*_in_view``) and over those in which it truly moves (``*_moving``) and the others
(``*_rest``). The tables ``tables/init`` and ``tables/reconstruction`` (Markdown, and CSV for
the second) print them like the paper's Tables I and II; ``tables/pose_errors.png`` plots
the errors frame by frame.
"""

from __future__ import annotations

from pipeline import Stage
from stages.evaluation.scoring import EvaluateParams


def run(ctx) -> None:
    import json

    from stages.evaluation.plots import plot_pose_errors
    from stages.evaluation.scoring import GroundTruth, RunToScore, score_run
    from stages.evaluation.tables import write_tables

    p: EvaluateParams = ctx.params.evaluate
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    truth = GroundTruth.load(ctx.inputs["gt"], kept)
    run_outputs = RunToScore.load(kept, ctx.inputs["masks"], ctx.inputs["poses"], ctx.inputs["recon_poses"],
                                  ctx.inputs["mf_poses"], ctx.inputs["recon_masks"], ctx.inputs["meshes"],
                                  ctx.inputs["mf_meshes"])
    scores = score_run(run_outputs, truth, p, ctx.log)
    tables = ctx.outputs["tables"]
    tables.mkdir()
    text = write_tables(tables, scores.init, scores.ours, scores.discovery, scores.mf, p.in_view_fraction, len(kept))
    plot_pose_errors(scores.curves, kept, tables / "pose_errors.png")
    ctx.metrics["init"] = {"objects": scores.init}
    ctx.metrics["mf"] = {"objects": scores.mf}
    ctx.metrics["objects"] = scores.ours
    ctx.metrics["discovery"] = scores.discovery
    print(text)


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
