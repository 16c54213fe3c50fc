"""Stage ``test_scenes``: new table scenes with the same objects at random resting poses, the
images the memorized objects are later recognised in (the paper's Sec. III-C test images).

The images go into a ROS 2 MCAP recording, as the poke recording does (one ``test_image``
event per image names its BOP scene and image id); the simulator's ground truth goes to the
separate ``gt`` output in the BOP layout (evaluation only).
"""

from __future__ import annotations

from pipeline import Stage
from stages.sim.test_scenes import TestScenesParams
from stages.sim.world import SceneParams


def run(ctx) -> None:
    from stages.sim.test_scenes import make_test_scenes

    ctx.outputs["gt"].mkdir(parents=True, exist_ok=True)
    metrics = make_test_scenes(
        world_dir=ctx.inputs["world"], scene=ctx.params.scene, params=ctx.params.test_scenes,
        recording_path=ctx.outputs["recording"], gt_dir=ctx.outputs["gt"], preview_path=ctx.outputs["preview"],
        progress=ctx.progress, log=ctx.log,
    )
    ctx.metrics.update(metrics)


STAGE = Stage(
    name="test_scenes",
    run=run,
    inputs={"world": "scene.world"},
    params={"scene": SceneParams, "test_scenes": TestScenesParams},
    outputs={"recording": "recording.mcap", "gt": "gt", "preview": "preview.png"},
    description="test scenes: the objects at new resting poses, recorded from a few views (+ BOP ground truth)",
)
