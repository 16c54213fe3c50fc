"""The arm's masks and rendered depth as the ``robot_masks`` stage stores them, and the
helpers that make them: ``masks/NNNNNN.png`` (255 = arm, dilated) and ``depth/NNNNNN.png``
(uint16 millimetres, 0 = no arm, undilated)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.params import non_negative
from stages.robot.ur5_model import UR5_URDF, PusherParams


@dataclass
class RobotMaskParams:
    """The arm as the recording's stages render it (config key ``robot_masks``; ``calibrate``
    reads the arm from it too)."""

    urdf: str = UR5_URDF  # absolute, or relative to example-robot-data's share folder
    pusher: PusherParams = field(default_factory=PusherParams)  # the tool on tool0
    base_frame: str = "base_link"  # the /tf_static frame of the URDF's root link
    dilation_px: int = non_negative(4)  # the silhouette grows by a disc of this radius (0: not at all)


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
