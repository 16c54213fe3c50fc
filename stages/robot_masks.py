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

from dataclasses import dataclass, field

from pipeline import Stage
from stages.robot.ur5_model import UR5_URDF, PusherParams


@dataclass
class RobotMaskParams:
    urdf: str = UR5_URDF  # absolute, or relative to example-robot-data's share folder
    pusher: PusherParams = field(default_factory=PusherParams)  # the tool on tool0
    base_frame: str = "base_link"  # the /tf_static frame of the URDF's root link
    dilation_px: int = 4


def dilate_mask(mask, radius_px: int):
    """(H, W) bool ``mask`` grown by a disc of ``radius_px`` pixels."""
    import cv2
    import numpy as np

    if radius_px <= 0:
        return mask
    k = 2 * radius_px + 1
    return cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0


def depth_to_mm_png(depth):
    """(H, W) metres, inf = nothing -> uint16 millimetres, 0 = nothing (the ROS depth convention)."""
    import numpy as np

    mm = np.where(np.isfinite(depth), np.rint(depth * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def load_arm_depth(depth_dir, frame: int):
    """The arm's rendered depth at ``frame`` from the ``depth`` output: (H, W) float64 metres,
    inf where the arm is not."""
    import imageio.v3 as iio
    import numpy as np

    mm = iio.imread(depth_dir / f"{frame:06d}.png").astype(np.float64)
    return np.where(mm > 0, mm / 1000.0, np.inf)


def run(ctx) -> None:
    import imageio.v3 as iio
    import numpy as np

    from stages.recording import Recording
    from stages.robot.ur5_model import write_robot_urdf
    from stages.robot_renderer import RobotRenderer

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
