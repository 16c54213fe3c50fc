"""Stage ``robot_masks``: where the arm and its tool are in every recorded frame.

The arm's URDF (with the pusher) is posed at each frame's recorded joint states, placed at
the recorded ``/tf_static`` base pose, and rendered from the recorded camera pose with
pybullet's headless renderer; the mask is dilated by a margin. Only the recording and the
URDF named in the config are used, so a real robot's bag works the same way.

Besides the dilated masks (``masks/NNNNNN.png``, 255 = arm) it writes the arm's rendered
depth, undilated (``depth/NNNNNN.png``, uint16 millimetres, 0 = no arm), so that later
stages can tell the arm from an object next to it or in front of it.
"""

from __future__ import annotations

from pipeline import Stage
from stages.robot.arm_masks import RobotMaskParams


def run(ctx) -> None:
    import imageio.v3 as iio
    import numpy as np

    from stages.recording.reader import Recording
    from stages.robot.arm_masks import depth_to_mm_png, dilate_mask
    from stages.robot.ur5_model import write_robot_urdf
    from stages.robot.renderer import RobotRenderer

    p: RobotMaskParams = ctx.params.robot_masks
    rec = Recording(ctx.inputs["recording"], require=("color", "depth", "camera_info", "tf_static", "joint_states"))
    urdf = write_robot_urdf(ctx.workdir / "robot" / "robot.urdf", p.pusher, p.urdf)
    width, height = rec.image_size
    out, depth_out = ctx.outputs["masks"], ctx.outputs["depth"]
    out.mkdir()
    depth_out.mkdir()
    fractions = []
    with RobotRenderer(urdf, rec.transform("world", p.base_frame), rec.K, width, height, rec.T_world_cam) as renderer:
        names, stamps, positions = rec.joint_states()
        for i, stamp in ctx.progress(list(enumerate(rec.stamps_ns())), desc="robot masks", unit="frame"):
            k = int(np.searchsorted(stamps, stamp, side="right")) - 1
            if k < 0:
                raise ValueError(f"{ctx.inputs['recording']}: frame {i} comes before the first /joint_states message")
            silhouette, depth = renderer.render(dict(zip(names, positions[k])))
            mask = dilate_mask(silhouette, p.dilation_px)
            iio.imwrite(out / f"{i:06d}.png", (mask * 255).astype(np.uint8))
            iio.imwrite(depth_out / f"{i:06d}.png", depth_to_mm_png(depth))
            fractions.append(float(mask.mean()))
    ctx.metrics["frames"] = len(fractions)
    ctx.metrics["mean_mask_fraction"] = float(np.mean(fractions)) if fractions else 0.0


STAGE = Stage(
    name="robot_masks",
    run=run,
    inputs={"recording": "poke.recording"},
    params={"robot_masks": RobotMaskParams},
    outputs={"masks": "masks", "depth": "depth"},
    description="per-frame masks of the arm and tool, rendered from the URDF at the recorded joint states",
)
