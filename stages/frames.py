"""Stage ``frames``: keep the frames in which an object moves, drop the rest (with the reason).

Motion is measured by the optical flow outside the robot masks: a frame is kept when the
flow from the previous frame exceeds the threshold on enough pixels that are not the arm's
in either frame. The first frame is always kept (it defines the object frames).
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import Stage


@dataclass
class FrameSelectionParams:
    flow_threshold_px: float = 1.0
    min_moving_pixels: int = 150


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


def run(ctx) -> None:
    import json

    import imageio.v3 as iio
    import numpy as np

    from stages.perception.optical_flow import load_flow

    p: FrameSelectionParams = ctx.params.frames
    flow_dir, robot_dir = ctx.inputs["flow"], ctx.inputs["robot_masks"]
    pairs = json.loads((flow_dir / "pairs.json").read_text())["pairs"]
    counts = []
    for pair in ctx.progress(pairs, desc="frame selection", unit="pair"):
        f = load_flow(flow_dir, pair["from"])
        arm = (iio.imread(robot_dir / f"{pair['from']:06d}.png") > 0) | (iio.imread(robot_dir / f"{pair['to']:06d}.png") > 0)
        counts.append(int(((np.linalg.norm(f, axis=2) > p.flow_threshold_px) & ~arm).sum()))
    kept, dropped = select_frames(counts, p.min_moving_pixels)
    ctx.outputs["frames"].write_text(json.dumps({"kept": kept, "dropped": dropped, "total": len(pairs) + 1}, indent=1))
    ctx.metrics.update({"total": len(pairs) + 1, "kept": len(kept), "dropped": len(dropped)})


STAGE = Stage(
    name="frames",
    run=run,
    inputs={"flow": "flow.flow", "robot_masks": "robot_masks.masks"},
    params={"frames": FrameSelectionParams},
    outputs={"frames": "frames.json"},
    description="frames in which an object moves (flow outside the robot mask), with the reason for each drop",
)
