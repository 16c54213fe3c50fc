"""Frame selection: keep the frames in which an object moves, drop the rest with the reason.

Motion is measured by the optical flow outside the robot masks: a frame is kept when the
flow from the previous frame exceeds ``flow_threshold_px`` on at least ``min_moving_pixels``
pixels that are the arm's in neither frame. The first frame is always kept (it defines the
object frames).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from pipeline.params import non_negative


@dataclass
class FrameSelectionParams:
    flow_threshold_px: float = non_negative(1.0)  # a pixel moves when its flow norm exceeds this (pixels)
    min_moving_pixels: int = non_negative(150)  # fewer moving pixels outside the robot: nothing moved


def select_frames(moving_pixels: list[int], min_moving: int) -> tuple[list[int], list[dict]]:
    """Kept frame ids and the dropped ones with reasons, from the moving-pixel count of each
    pair (i, i+1) (``moving_pixels[i]``)."""
    kept, dropped = [0], []
    for i, n in enumerate(moving_pixels):
        if n >= min_moving:
            kept.append(i + 1)
        else:
            dropped.append({"frame": i + 1, "moving_pixels": int(n),
                            "reason": f"no object motion: {n} moving pixels outside the robot mask (< {min_moving})"})
    return kept, dropped


def moving_pixel_counts(flow_dir: Path, robot_dir: Path, pairs: list[dict], threshold_px: float,
                        progress: Callable[..., Iterable]) -> list[int]:
    """Per frame pair of the ``flow`` stage (``pairs``: {"from", "to"} frame ids), how many
    pixels move by more than ``threshold_px`` outside the robot masks (``robot_dir``, label
    PNGs) of both frames. ``progress(iterable, desc=, unit=)`` wraps the loop (a progress bar)."""
    import imageio.v3 as iio
    import numpy as np

    from stages.perception.optical_flow import load_flow

    counts = []
    for pair in progress(pairs, desc="frame selection", unit="pair"):
        f = load_flow(flow_dir, pair["from"])
        arm = ((iio.imread(robot_dir / f"{pair['from']:06d}.png") > 0)
               | (iio.imread(robot_dir / f"{pair['to']:06d}.png") > 0))
        counts.append(int(((np.linalg.norm(f, axis=2) > threshold_px) & ~arm).sum()))
    return counts


def select_moving_frames(flow_dir: Path, robot_dir: Path, p: FrameSelectionParams,
                         progress: Callable[..., Iterable]) -> dict:
    """The ``frames`` stage's selection from the ``flow`` stage's folder (``pairs.json`` and the
    flows) and the robot masks: {"kept": frame ids, "dropped": [{frame, moving_pixels, reason}],
    "total": recorded frames}."""
    import json

    pairs = json.loads((flow_dir / "pairs.json").read_text())["pairs"]
    counts = moving_pixel_counts(flow_dir, robot_dir, pairs, p.flow_threshold_px, progress)
    kept, dropped = select_frames(counts, p.min_moving_pixels)
    return {"kept": kept, "dropped": dropped, "total": len(pairs) + 1}
