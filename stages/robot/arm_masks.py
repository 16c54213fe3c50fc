"""The arm's masks and rendered depth as the ``robot_masks`` stage stores them, and the
helpers that make them: ``masks/NNNNNN.png`` (255 = arm, dilated) and ``depth/NNNNNN.png``
(uint16 millimetres, 0 = no arm, undilated)."""

from __future__ import annotations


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
