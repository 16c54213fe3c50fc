"""Stage ``evaluate_grasp``: the grasp trials scored against the simulator's truth
(``stages.evaluation.grasp_scores``), per true object over the test scenes, beside the
oracle (grasps planned on the true model at the true pose, executed the same way:
``stages.evaluation.grasp_oracle``), with the reason of every failure and the calibration's
error against the simulator's camera. Writes ``tables/grasp.md`` and ``tables/oracle.json``.
"""

from __future__ import annotations

from pipeline import Stage
from stages.evaluation.grasp_scores import GraspEvalParams
from stages.grasping.execution import GraspParams
from stages.grasping.params import GraspPlanParams
from stages.sim.test_scenes import TestScenesParams
from stages.sim.world import SceneParams


def run(ctx) -> None:
    import json

    import numpy as np

    from stages.evaluation.grasp_oracle import oracle_trials
    from stages.evaluation.grasp_scores import calibration_error, grasp_table, score_trials
    from stages.evaluation.memorization_scores import map_objects

    p: GraspEvalParams = ctx.params.evaluate_grasp
    g: GraspParams = ctx.params.grasp
    i = ctx.inputs
    mapping = map_objects(i["synthetic"], i["test_gt"], i["gt"], i["masks"], i["frames"], i["recon_poses"],
                          p.min_match_overlap, ctx.log)
    scenes = json.loads((i["test_gt"] / "scenes.json").read_text())["scenes"]
    scenes = scenes if g.scenes == 0 else [s for s in scenes if int(s["scene_id"]) < g.scenes]
    trials = json.loads((i["trials"] / "trials.json").read_text())["trials"]
    truth = json.loads((i["grasp_gt"] / "truth.json").read_text())["trials"]
    ours = score_trials(trials, truth, scenes, {k: m.name for k, m in mapping.items()},
                        {k: m.T_recon_true for k, m in mapping.items()}, g.lift_m, p)
    o_trials, o_truth, names = oracle_trials(i["test_gt"], i["world"], ctx.params.scene, ctx.params.test_scenes,
                                             ctx.params.grasp_plan, g, ctx.workdir, ctx.progress, ctx.log,
                                             i["test_recording"])
    oracle = score_trials(o_trials, o_truth, scenes, names, {k: np.eye(4) for k in names}, g.lift_m, p)
    calibration = calibration_error(i["calibration"] / "calibration.json", i["world"] / "world.json")
    out = ctx.outputs["tables"]
    out.mkdir()
    text = grasp_table(ours, oracle, calibration)
    (out / "grasp.md").write_text(text)
    (out / "oracle.json").write_text(json.dumps({"trials": o_trials, "truth": o_truth}, indent=1))
    ctx.metrics["objects"] = {name: {**rec, "oracle_success_rate": oracle.get(name, {}).get("success_rate")}
                              for name, rec in ours.items()}
    ctx.metrics["oracle"] = {"objects": oracle}
    ctx.metrics["calibration"] = calibration
    print(text)


STAGE = Stage(
    name="evaluate_grasp",
    run=run,
    inputs={"trials": "grasp.trials", "grasp_gt": "grasp.gt", "test_gt": "test_scenes.gt",
            "test_recording": "test_scenes.recording", "world": "scene.world",
            "calibration": "calibrate.calibration", "synthetic": "synthesize.synthetic", "gt": "poke.gt",
            "masks": "masks.masks", "frames": "frames.frames", "recon_poses": "reconstruct.poses"},
    params={"evaluate_grasp": GraspEvalParams, "grasp": GraspParams, "grasp_plan": GraspPlanParams,
            "scene": SceneParams, "test_scenes": TestScenesParams},
    outputs={"tables": "tables"},
    description="grasp success per object over the test scenes, beside the oracle's; the calibration's error",
)
