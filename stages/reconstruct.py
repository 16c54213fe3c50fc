"""Stage ``reconstruct``: decomposed neural fields with per-frame object poses (paper Sec. III-B).

A background field plus one VolSDF per discovered object, trained stage-wise on the kept
frames (``stages.neural.reconstruction``); writes the checkpoint, the refined poses, the
rendered object masks and previews.

Default model: multi-resolution dense grids with tiny MLP heads, samples only inside each
object's box in its own frame plus a few around the measured depth; `configs/variants/
paper.yaml` selects the paper's MLPs with positional encoding and 192 uniform samples.

Loss weights are given in the paper's units (its code scales metres by 2.5) and converted:
the depth term is multiplied by ``paper_units_per_metre`` and the sparsity decay w becomes
w * paper_units_per_metre per metre.
"""

from __future__ import annotations

from pipeline import Stage
from stages.neural.params import ReconstructParams


def run(ctx) -> None:
    from stages.neural.determinism import deterministic_torch
    from stages.neural.reconstruction import ReconstructionInputs, ReconstructionOutputs, reconstruct
    from stages.neural.training import pick_device

    p: ReconstructParams = ctx.params.reconstruct
    with deterministic_torch(p.threads, p.seed):
        device = pick_device(p.device)
        metrics = reconstruct(ReconstructionInputs(**ctx.inputs), ReconstructionOutputs(**ctx.outputs), p, device,
                              ctx.progress, ctx.log)
    ctx.metrics.update(metrics)


STAGE = Stage(
    name="reconstruct",
    run=run,
    inputs={"recording": "poke.recording", "frames": "frames.frames", "masks": "masks.masks",
            "robot_masks": "robot_masks.masks", "robot_depth": "robot_masks.depth", "poses": "pose_init.poses",
            "proposals": "proposals.proposals"},
    params={"reconstruct": ReconstructParams},
    outputs={"checkpoints": "checkpoints", "poses": "poses", "masks": "masks", "previews": "previews"},
    description="background NeRF + one VolSDF per object with per-frame poses, trained stage-wise",
)
