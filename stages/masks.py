"""Stage ``masks``: initial per-object masks from optical flow (``stages.perception.motion_masks``)."""

from __future__ import annotations

from pipeline import Stage
from stages.perception.motion_masks import MaskParams


def run(ctx) -> None:
    import json

    from stages.perception.motion_masks import write_initial_masks

    p: MaskParams = ctx.params.masks
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    out = ctx.outputs["masks"]
    out.mkdir()
    ctx.metrics.update(write_initial_masks(ctx.inputs["recording"], ctx.inputs["flow"], ctx.inputs["robot_masks"],
                                           ctx.inputs["robot_depth"], ctx.inputs["proposals"], kept, out, p,
                                           ctx.progress, ctx.log))


STAGE = Stage(
    name="masks",
    run=run,
    inputs={"recording": "poke.recording", "flow": "flow.flow", "frames": "frames.frames",
            "robot_masks": "robot_masks.masks", "robot_depth": "robot_masks.depth",
            "proposals": "proposals.proposals"},
    params={"masks": MaskParams},
    outputs={"masks": "masks"},
    description="initial per-object masks: moving pixels minus the robot, split by the poke events",
)
