"""Stage ``masks``: initial per-object masks from optical flow (``stages/perception/motion_masks.py``).
"""

from __future__ import annotations

from pipeline import Stage
from stages.perception.motion_masks import MaskParams


def run(ctx) -> None:
    import json
    from pathlib import Path

    import cv2
    import imageio.v3 as iio
    import numpy as np

    from stages.perception.optical_flow import load_flow
    from stages.perception.motion_masks import (
        arm_like_pixels, bystander_components, clean_mask, complete_with_regions, drop_small_masks, labels_own_motion,
        moving_mask, object_components, poke_windows, poked_proposal, proposal_pixels, pruned_proposals,
    )
    from stages.recording.mcap_io import Recording

    p: MaskParams = ctx.params.masks
    rec = Recording(ctx.inputs["recording"])
    stamps = rec.stamps_ns()
    events = rec.poke_events()
    windows = poke_windows(events)
    immovable = pruned_proposals(events)
    kept = json.loads(Path(ctx.inputs["frames"]).read_text())["kept"]
    flow_dir, robot_dir, arm_depth_dir = ctx.inputs["flow"], ctx.inputs["robot_masks"], ctx.inputs["robot_depth"]
    from stages.robot.arm_masks import load_arm_depth
    n = len(stamps)
    out = ctx.outputs["masks"]
    out.mkdir()
    from stages.geometry.camera import PinholeCamera
    from stages.perception.discovery import ProposalParams, fit_plane, world_points

    cam = PinholeCamera(rec.K, *rec.image_size)
    pts0, uv0 = world_points(rec.frame(0).depth.astype(np.float64), cam, rec.T_world_cam)
    plane, _ = fit_plane(pts0, uv0, ProposalParams())
    k = 2 * p.robot_margin_px + 1
    margin = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    previous: dict[int, np.ndarray] = {}
    if p.seed_with_proposal:
        points = np.load(Path(ctx.inputs["proposals"]) / "points.npz")
        for d in json.loads((Path(ctx.inputs["proposals"]) / "proposals.json").read_text()):
            previous[d["id"]] = proposal_pixels(points[f"proposal_{d['id']}"], cam, rec.T_world_cam, p.close_px)
    counts: dict[int, int] = {}
    bystander_frames: dict[int, int] = {}
    for t in ctx.progress(kept, desc="masks", unit="frame"):
        owner = poked_proposal(windows, stamps[t])
        labels = np.zeros((rec.image_size[1], rec.image_size[0]), dtype=np.uint8)
        if owner is not None:
            f_out = load_flow(flow_dir, t) if t + 1 < n else None
            f_in = load_flow(flow_dir, t - 1) if t > 0 else None
            arm = cv2.dilate((iio.imread(robot_dir / f"{t:06d}.png") > 0).astype(np.uint8), margin) > 0
            depth = rec.frame(t).depth.astype(np.float64)
            pts, uv = world_points(depth, cam, rec.T_world_cam)
            h = plane.height(pts)
            above = np.zeros(arm.shape, dtype=bool)
            ok = (h > p.min_height_m) & (h < p.max_height_m)
            above[uv[ok, 1], uv[ok, 0]] = True
            free = above.copy()
            if p.exclude_other_objects:
                for pid, last in previous.items():
                    if pid != owner:
                        free &= ~last
            moving = moving_mask(f_out, f_in, p.flow_threshold_px)
            m = clean_mask(moving & ~arm & free, p.close_px) & ~arm & free
            if p.complete_with_depth:
                arm_like = arm
                if p.robot_depth_tol_m > 0:
                    arm_like = arm_like_pixels(arm, load_arm_depth(arm_depth_dir, t), depth,
                                               p.robot_depth_window_px, p.robot_depth_tol_m)
                m = complete_with_regions(m, free & ~arm_like, p.completion_overlap)
            keep = object_components(m, previous.get(owner), p.min_component_px, p.max_mask_jump_px)
            if keep.any() and labels_own_motion(owner, immovable):
                labels[keep] = owner + 1
                previous[owner] = keep
                counts[owner] = counts.get(owner, 0) + 1
            if p.track_bystanders:
                b = 2 * p.bystander_owner_band_px + 1
                near_owner = cv2.dilate(keep.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (b, b))) > 0
                raw = moving & ~arm & above & ~near_owner
                candidates = [pid for pid, last in previous.items()
                              if pid != owner and pid not in immovable and (raw & last).sum() >= p.min_component_px]
                if candidates:  # closing and hole filling only where another object shows motion at all
                    stirred = clean_mask(raw, p.close_px) & ~arm & above & ~near_owner
                for pid in candidates:
                    last = previous[pid]
                    own = above & ~near_owner
                    for other, other_last in previous.items():
                        if other not in (pid, owner):
                            own &= ~other_last
                    moved = bystander_components(stirred & own, last, p.min_component_px, p.bystander_min_share)
                    if not moved.any():
                        continue
                    if p.complete_with_depth:
                        moved = complete_with_regions(moved, own & ~arm_like, p.completion_overlap)
                    moved &= labels == 0
                    if moved.sum() >= p.min_component_px:
                        labels[moved] = pid + 1
                        previous[pid] = moved
                        counts[pid] = counts.get(pid, 0) + 1
                        bystander_frames[pid] = bystander_frames.get(pid, 0) + 1
        iio.imwrite(out / f"{t:06d}.png", labels)
    slivers = drop_small_masks(out, kept, p.min_mask_share)
    for pid, frames in slivers.items():
        counts[pid] -= len(frames)
        ctx.log.info("proposal %s: masks dropped as slivers (under %.0f%% of its median area) at frames %s",
                     pid, 100 * p.min_mask_share, frames)
    ctx.metrics["frames"] = len(kept)
    ctx.metrics["frames_with_mask"] = {str(k): v for k, v in sorted(counts.items()) if v}
    ctx.metrics["sliver_masks_dropped"] = {str(k): v for k, v in sorted(slivers.items())}
    # frames in which an object moved while another one was poked
    ctx.metrics["bystander_frames"] = {str(k): v for k, v in sorted(bystander_frames.items())}
    for pid, nf in sorted(bystander_frames.items()):
        ctx.log.info("proposal %s moved in %d frames while another proposal was poked", pid, nf)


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
