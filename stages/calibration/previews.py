"""Pictures of a calibration: the arm's rendered outline over a recorded frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def outline_overlay(rgb: np.ndarray, masks: list[tuple[np.ndarray, tuple[int, int, int]]], path: Path) -> None:
    """Write ``rgb`` (H, W, 3) uint8 with the outline of each (H, W) bool mask drawn in its
    RGB colour (2 px) as a PNG at ``path``."""
    import cv2

    out = np.ascontiguousarray(rgb[..., ::-1].copy())
    for mask, colour in masks:
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, colour[::-1], 2)
    cv2.imwrite(str(path), out)


def calibration_outline(rec, urdf: Path, frames: list[int], T_start: np.ndarray, T_result: np.ndarray,
                        path: Path) -> None:
    """``outline_overlay`` of the one of the recording's ``frames`` that shows most of the arm
    (``urdf``, rendered at ``T_result``): the arm's outline from the camera pose ``T_start``
    (4, 4, base frame) in red, from ``T_result`` in green."""
    from stages.robot.renderer import RobotRenderer

    width, height = rec.image_size
    with RobotRenderer(urdf, np.eye(4), rec.K, width, height, T_result) as renderer:
        shown = [(renderer.render(dict(zip(f.joint_names, f.joint_positions)))[0], f) for f in rec.frames(frames)]
        after, frame = max(shown, key=lambda s: int(s[0].sum()))
        renderer.set_camera(T_start)
        before = renderer.render(dict(zip(frame.joint_names, frame.joint_positions)))[0]
    outline_overlay(frame.rgb, [(before, (230, 40, 40)), (after, (40, 220, 60))], path)
