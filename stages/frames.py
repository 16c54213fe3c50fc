"""Stage ``frames``: keep the frames in which an object moves, drop the rest (with the reason).

The selection is ``stages/perception/frame_selection.py``'s: flow outside the robot masks.
"""

from __future__ import annotations

from pipeline import Stage
from stages.perception.frame_selection import FrameSelectionParams


def run(ctx) -> None:
    import json

    from stages.perception.frame_selection import select_moving_frames

    p: FrameSelectionParams = ctx.params.frames
    selection = select_moving_frames(ctx.inputs["flow"], ctx.inputs["robot_masks"], p, ctx.progress)
    ctx.outputs["frames"].write_text(json.dumps(selection, indent=1))
    ctx.metrics.update({"total": selection["total"], "kept": len(selection["kept"]),
                        "dropped": len(selection["dropped"])})


STAGE = Stage(
    name="frames",
    run=run,
    inputs={"flow": "flow.flow", "robot_masks": "robot_masks.masks"},
    params={"frames": FrameSelectionParams},
    outputs={"frames": "frames.json"},
    description="frames in which an object moves (flow outside the robot mask), with the reason for each drop",
)
