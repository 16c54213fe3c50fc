"""Stage ``evaluate_oracle``: memorization on the simulator's true models, beside ours.

The same synthetic set, PVNet training and pose estimation (the same ``synthesize``,
``train_pvnet`` and ``estimate_pose`` params) on the true models, with the recorded frames'
true poses and segmentation, scored like ``evaluate_memorization``
(``stages.evaluation.memorization_oracle``). An evaluation stage: it reads ground truth by
design, and nothing but evaluation reads it back.
"""

from __future__ import annotations

from pipeline import Stage
from stages.evaluation.memorization_scores import MemorizationEvalParams
from stages.memorization.pose_estimation import EstimateParams
from stages.memorization.synthesis_params import SynthesizeParams
from stages.memorization.training import PVNetParams


def run(ctx) -> None:
    from stages.evaluation.memorization_oracle import run_oracle
    from stages.neural.training import pick_device

    i, p = ctx.inputs, ctx.params
    out = ctx.outputs["oracle"]
    out.mkdir()
    metrics = run_oracle(i["gt"], i["recording"], i["recon_masks"], i["test_recording"], i["test_gt"], p.synthesize,
                         p.train_pvnet, p.estimate_pose, p.evaluate_memorization, ctx.workdir, out,
                         pick_device(p.train_pvnet.device), ctx.progress, ctx.log)
    ctx.metrics.update(metrics)


STAGE = Stage(
    name="evaluate_oracle",
    run=run,
    inputs={"gt": "poke.gt", "recording": "poke.recording", "recon_masks": "reconstruct.masks",
            "test_recording": "test_scenes.recording", "test_gt": "test_scenes.gt"},
    params={"synthesize": SynthesizeParams, "train_pvnet": PVNetParams, "estimate_pose": EstimateParams,
            "evaluate_memorization": MemorizationEvalParams},
    outputs={"oracle": "oracle"},
    description="the memorization oracle: synthesize + PVNet + estimation on the true models, scored the same",
)
