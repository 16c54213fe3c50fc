"""Stage ``evaluate_memorization``: the memorized objects' poses in the test scenes against the
simulator's ground truth (BOP definitions; ``stages.evaluation.memorization_scores``).

Estimates are carried from the reconstructed models' frames into the true models' through the
poking session's first kept frame; ADD(-S) under 10 % of the diameter, 5 cm 5 deg and the 2D
projection error under 5 px, before and after ICP, and the share of targets found. The mapped
estimates go to ``bop/results_rgb.csv`` and ``bop/results_icp.csv`` with the test scenes'
obj_ids, so a BOP tool scores them against ``test_scenes``' ``gt`` directly. The oracle's
figures (``evaluate_oracle``: the same chain on the true models) stand beside ours.
"""

from __future__ import annotations

from pipeline import Stage
from stages.evaluation.memorization_scores import MemorizationEvalParams


def run(ctx) -> None:
    import json

    from stages.evaluation.memorization_scores import (draw_test_images, map_objects, memorization_table,
                                                       score_estimates, write_mapped_results)

    p: MemorizationEvalParams = ctx.params.evaluate_memorization
    i = ctx.inputs
    mapping = map_objects(i["synthetic"], i["test_gt"], i["gt"], i["masks"], i["frames"], i["recon_poses"],
                          p.min_match_overlap, ctx.log)
    shares, mapped = score_estimates(i["poses"] / "poses.json", i["test_gt"], mapping, p)
    out = ctx.outputs["tables"]
    write_mapped_results(mapped, out / "bop")
    draw_test_images(i["test_recording"], i["test_gt"], mapped, p.pictures, out / "pictures")
    oracle = json.loads((i["oracle"] / "metrics.json").read_text())["objects"]
    text = memorization_table(shares, oracle)
    (out / "memorization.md").write_text(text)
    ctx.metrics["objects"] = shares
    ctx.metrics["oracle"] = {"objects": oracle}
    ctx.metrics["mapping"] = {m.name: {"recon_obj_id": m.recon_obj_id, "obj_id": m.obj_id, "symmetric": m.symmetric}
                              for m in mapping.values()}
    print(text)


STAGE = Stage(
    name="evaluate_memorization",
    run=run,
    inputs={"poses": "estimate_pose.poses", "synthetic": "synthesize.synthetic", "test_gt": "test_scenes.gt",
            "test_recording": "test_scenes.recording",
            "gt": "poke.gt", "masks": "masks.masks", "frames": "frames.frames", "recon_poses": "reconstruct.poses",
            "oracle": "evaluate_oracle.oracle"},
    params={"evaluate_memorization": MemorizationEvalParams},
    outputs={"tables": "tables"},
    description="ADD(-S), 5 cm 5°, 2D projection of the estimated poses in the test scenes (BOP definitions)",
)
