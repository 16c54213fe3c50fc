"""Stage ``estimate_pose``: every memorized object's pose in every test image.

PVNet segments the whole image, looks again at a crop around each object it finds, votes for
the keypoints (RANSAC), solves EPnP, and refines the pose by ICP of the depth inside the
predicted mask against the reconstructed model (``stages.memorization.recognition``). Poses
before and after ICP, in the frames of the synthetic set's ``models/``, as JSON and as BOP
results CSVs; a picture per image with the estimated boxes.
"""

from __future__ import annotations

from pipeline import Stage
from stages.memorization.pose_estimation import EstimateParams


def run(ctx) -> None:
    from stages.memorization.recognition import estimate_recording

    out = ctx.outputs["poses"]
    out.mkdir()
    metrics = estimate_recording(ctx.inputs["weights"], ctx.inputs["synthetic"] / "models", ctx.inputs["recording"],
                                 ctx.params.estimate_pose, out, ctx.progress, ctx.log)
    ctx.metrics.update(metrics)


STAGE = Stage(
    name="estimate_pose",
    run=run,
    inputs={"weights": "train_pvnet.weights", "synthetic": "synthesize.synthetic",
            "recording": "test_scenes.recording"},
    params={"estimate_pose": EstimateParams},
    outputs={"poses": "poses"},
    description="poses of the memorized objects in the test images (PVNet, voting, EPnP, ICP; BOP CSVs)",
)
