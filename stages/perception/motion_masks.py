"""Initial per-object masks from optical flow (the ``masks`` stage's domain code).

In each kept frame, the pixels whose flow norm exceeds the threshold (towards the next
frame, and carried over from the previous one), minus the robot mask, closed and
hole-filled, then completed with the above-table depth region it lies in, split into
connected components. Components belong to the object being poked
at that moment (the poke events name its proposal): the largest one, and any that overlap
that object's mask in the previous frame. Once the object has had a mask, the largest
component counts only if it lies near that last mask (``max_mask_jump_px``): an object pushed
out of the image must not hand its label to flow elsewhere. Before its first mask, the
proposal's own pixels (its points from discovery, projected) stand in for that last mask, so
flow at the arm's edge on another object cannot become the poked object's first mask.
The pixels of every other object's last mask (its proposal before its first) are left out of
the poked object's flow and of its depth completion: objects resting against each other form
one above-table region, which the completion would otherwise hand whole to the poked one.
Objects that move while another one is poked (one leaning on the poked object, or one left
balanced on an edge that tips when the table is disturbed) are followed too: moving pixels,
away from the poked object's mask, that cover at least ``bystander_min_share`` of another
object's last mask become that object's mask (``track_bystanders``). Proposals the poke
events mark pruned (immovable) are never bystanders.
Last, a frame's mask far smaller than its object's usual mask (``min_mask_share`` of the
median) is dropped: such a sliver is the strip the pusher uncovers as it lifts away.
Label PNGs: 0 = none, k + 1 = proposal k.

The robot mask (dilated by a margin, since flow bleeds past the arm's edge) is removed from
the flow seed. The depth completion uses a depth-aware robot mask instead: near the arm, only
pixels whose measured depth lies at the arm's rendered depth count as arm, so the strip of
an object beside the pusher, or in front of the arm, is given back.

``write_initial_masks`` labels a recording's kept frames this way; the functions above it are
its steps on one frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from pipeline.params import non_negative, positive, share


@dataclass
class MaskParams:
    flow_threshold_px: float = non_negative(1.0)  # a pixel moves when its flow norm exceeds this (pixels)
    min_component_px: int = non_negative(60)  # smaller connected components are not an object's (pixels)
    close_px: int = non_negative(3)  # radius of the morphological closing (pixels)
    robot_margin_px: int = non_negative(6)  # extra dilation of the robot mask: flow bleeds past the arm's edge
    min_height_m: float = non_negative(0.006)  # pixels on the table plane (or below) are not the object (m)
    max_height_m: float = positive(0.35)  # pixels higher above the table plane are not the object (m)
    # complete each flow mask with the above-table region it lies in (slow-moving or
    # textureless parts of the object have little flow); needs this share of the region
    complete_with_depth: bool = True
    completion_overlap: float = share(0.1)
    # near the arm, a pixel is arm only if its depth is within this of the arm's rendered depth
    # around it (0 turns the depth-aware robot mask off: the dilated mask is used throughout)
    robot_depth_tol_m: float = non_negative(0.015)
    robot_depth_window_px: int = non_negative(12)  # how far from a pixel the arm's rendered depth is looked up
    # once an object has a mask, the largest moving component is its own only within this of
    # its last mask (0: anywhere): when it leaves the image or hides behind the arm, flow
    # elsewhere (another object at the arm's edge) must not take its label
    max_mask_jump_px: int = non_negative(40)
    # before an object's first mask, its proposal's projected points are its last mask (False:
    # none, the largest moving component anywhere is taken)
    seed_with_proposal: bool = True
    # leave the other objects' last masks out of the poked object's flow and completion
    exclude_other_objects: bool = True
    # a frame's mask under this share of its object's median mask area (over the frames that
    # have one) is dropped (0 = keep every mask): as the pusher lifts off, the sliver of the
    # object it uncovers carries the pusher's flow, not the object's motion, and chaining the
    # pose through it would turn the track
    min_mask_share: float = share(0.25)
    # an object that moves while another is poked gets a mask from the moving pixels on its last
    # mask, when they cover at least this share of it, away from the poked object's mask by
    # ``bystander_owner_band_px`` (flow bleeds a few pixels past a moving edge)
    track_bystanders: bool = True
    bystander_min_share: float = share(0.2)
    bystander_owner_band_px: int = non_negative(8)


def poke_windows(events: list[dict]) -> list[tuple[int, int, int]]:
    """(proposal, start stamp, end stamp) of every executed poke, from the poke events."""
    out, open_ = [], {}
    for e in events:
        if e.get("phase") == "start":
            open_[e["proposal"]] = e["stamp_ns"]
        elif e.get("phase") == "end" and e["proposal"] in open_:
            out.append((e["proposal"], open_.pop(e["proposal"]), e["stamp_ns"]))
    return out


def poked_proposal(windows: list[tuple[int, int, int]], stamp_ns: int) -> int | None:
    """The proposal being poked at ``stamp_ns`` (one of ``poke_windows``), None between pokes."""
    return next((pid for pid, a, b in windows if a <= stamp_ns <= b), None)


def labels_own_motion(owner: int | None, immovable: set[int]) -> bool:
    """Whether the motion seen while ``owner`` is poked becomes ``owner``'s mask: not for a
    proposal the poke events mark pruned. Its poke found it immovable, so what moved was the
    pusher's fringe or flow noise, which would otherwise give a fixed object a mask, a pose
    track and a mesh."""
    return owner is not None and owner not in immovable


def moving_mask(flow_out, flow_in, threshold: float):
    """(H, W) bool: pixels of a frame moving towards the next frame (``flow_out``, (H, W, 2)
    pixels) or reached by moving pixels of the previous frame (``flow_in``, (H, W, 2) pixels,
    splatted forward); a flow norm above ``threshold`` pixels moves. Either flow may be None."""
    import numpy as np

    mask = np.zeros((flow_out if flow_out is not None else flow_in).shape[:2], dtype=bool)
    if flow_out is not None:
        mask |= np.linalg.norm(flow_out, axis=2) > threshold
    if flow_in is not None:
        h, w = mask.shape
        v, u = np.nonzero(np.linalg.norm(flow_in, axis=2) > threshold)
        ut = np.rint(u + flow_in[v, u, 0]).astype(int)
        vt = np.rint(v + flow_in[v, u, 1]).astype(int)
        ok = (ut >= 0) & (ut < w) & (vt >= 0) & (vt < h)
        mask[vt[ok], ut[ok]] = True
    return mask


def clean_mask(mask, close_px: int):
    """(H, W) bool ``mask`` closed by a disc of radius ``close_px`` pixels, then its holes filled."""
    import cv2
    import numpy as np
    from scipy.ndimage import binary_fill_holes

    k = 2 * close_px + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    closed = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, kernel)
    return binary_fill_holes(closed > 0)


def complete_with_regions(mask, regions, min_overlap: float):
    """``mask`` plus every connected component of ``regions`` (both (H, W) bool) that the
    mask covers by at least ``min_overlap`` of its area."""
    import cv2
    import numpy as np

    count, comp, stats, _ = cv2.connectedComponentsWithStats(regions.astype(np.uint8), connectivity=8)
    if count <= 1:
        return mask
    covered = np.bincount(comp[mask], minlength=count)
    area = stats[:, cv2.CC_STAT_AREA]
    take = (covered >= min_overlap * area) & (np.arange(count) > 0)
    return mask | take[comp]


def touches_image_border(mask) -> bool:
    """Whether the (H, W) bool mask has a pixel on the image's outermost rows or columns."""
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def object_components(moving, last, min_component_px: int, max_jump_px: int):
    """The poked object's part of a frame's moving pixels ``moving`` (H, W) bool: its largest
    connected component of at least ``min_component_px`` pixels, and every one overlapping the
    object's mask in the previous frame, ``last`` ((H, W) bool, None before its first mask).
    With a last mask and ``max_jump_px`` > 0 the largest component counts only if it comes
    within ``max_jump_px`` pixels of that mask. Returns (H, W) bool."""
    import cv2
    import numpy as np

    count, comp, stats, _ = cv2.connectedComponentsWithStats(moving.astype(np.uint8), connectivity=8)
    sizes = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(moving.shape, dtype=bool)
    if not len(sizes) or sizes.max() < min_component_px:
        return keep
    largest = 1 + int(np.argmax(sizes))
    near_last = None
    if max_jump_px > 0 and last is not None:
        r = 2 * max_jump_px + 1
        near_last = cv2.dilate(last.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (r, r))) > 0
    for c in range(1, count):
        if stats[c, cv2.CC_STAT_AREA] < min_component_px:
            continue
        part = comp == c
        if (c == largest and (near_last is None or (part & near_last).any())) or (
                last is not None and (part & last).any()):
            keep |= part
    return keep


def bystander_components(moving, last, min_component_px: int, min_share: float):
    """The part of a frame's moving pixels ``moving`` (H, W) bool that belongs to an object
    not being poked, whose mask in an earlier frame was ``last`` (H, W) bool: the connected
    components of at least ``min_component_px`` pixels that overlap ``last``, provided the
    moving pixels cover at least ``min_share`` of ``last`` (a thin band of flow bled from a
    neighbour is not motion). Returns (H, W) bool, all False when the object is still."""
    import cv2
    import numpy as np

    keep = np.zeros(moving.shape, dtype=bool)
    area = int(last.sum())
    covered = int((moving & last).sum())
    if area == 0 or covered < max(min_component_px, min_share * area):
        return keep
    count, comp, stats, _ = cv2.connectedComponentsWithStats(moving.astype(np.uint8), connectivity=8)
    for c in np.unique(comp[moving & last]):
        if c > 0 and stats[c, cv2.CC_STAT_AREA] >= min_component_px:
            keep |= comp == c
    return keep


def pruned_proposals(events: list[dict]) -> set[int]:
    """Proposals the poke events mark pruned: poked and found immovable."""
    return {e["proposal"] for e in events if e.get("phase") == "pruned"}


def proposal_pixels(points_world, camera, T_world_cam, close_px: int):
    """(H, W) bool: the pixels of world points (N, 3) seen by ``camera`` (a PinholeCamera at
    ``T_world_cam``), closed by ``close_px`` so the projected points form a region."""
    import cv2
    import numpy as np

    T = np.linalg.inv(T_world_cam)
    cam = np.asarray(points_world, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    uv = np.round(camera.project(cam[cam[:, 2] > 1e-6])).astype(int)
    w, h = camera.width, camera.height
    uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
    out = np.zeros((h, w), dtype=np.uint8)
    out[uv[:, 1], uv[:, 0]] = 1
    if close_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1, 2 * close_px + 1))
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, k)
    return out > 0


def arm_like_pixels(band, arm_depth, depth, radius_px: int, tol_m: float):
    """(H, W) bool: pixels of ``band`` (the dilated robot mask) that may show the arm: no
    depth measurement, or a measured ``depth`` (H, W metres, NaN = none) within ``tol_m`` of
    the arm's rendered depth (``arm_depth``, H, W metres, inf = no arm) somewhere within
    ``radius_px``. Pixels clearly in front of or behind the arm are left out."""
    import cv2
    import numpy as np

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    finite = np.isfinite(arm_depth)
    nearest = cv2.erode(np.where(finite, arm_depth, 1e6).astype(np.float32), k)
    farthest = cv2.dilate(np.where(finite, arm_depth, 0.0).astype(np.float32), k)
    measured = np.isfinite(depth) & (depth > 0)
    at_arm = (depth > nearest - tol_m) & (depth < farthest + tol_m)
    return band & (~measured | at_arm)


def drop_small_masks(folder, frames: list[int], min_share: float) -> dict[int, list[int]]:
    """Clear, in the label PNGs ``folder/{t:06d}.png`` of ``frames``, each object's mask whose
    area is under ``min_share`` of that object's median area over the frames where it has one;
    returns {proposal id: the frames cleared}."""
    import imageio.v3 as iio
    import numpy as np

    if min_share <= 0:
        return {}
    labels = {t: iio.imread(folder / f"{t:06d}.png") for t in frames}
    areas: dict[int, dict[int, int]] = {}
    for t, lab in labels.items():
        values, sizes = np.unique(lab[lab > 0], return_counts=True)
        for v, a in zip(values.tolist(), sizes.tolist()):
            areas.setdefault(v, {})[t] = a
    dropped: dict[int, list[int]] = {}
    for v, by_frame in areas.items():
        floor = min_share * float(np.median(list(by_frame.values())))
        for t, a in by_frame.items():
            if a < floor:
                labels[t][labels[t] == v] = 0
                iio.imwrite(folder / f"{t:06d}.png", labels[t])
                dropped.setdefault(v - 1, []).append(t)
    return {k: sorted(v) for k, v in sorted(dropped.items())}


# ----------------------------------------------------------------------------- the masks of a recording
@dataclass
class _FrameView:
    """What one frame shows, all (H, W) bool: the dilated robot mask, the pixels above the
    table, those of them not on another object's last mask, the moving pixels, and the
    depth-aware robot mask (None without depth completion)."""

    arm: Any
    above: Any
    free: Any
    moving: Any
    arm_like: Any = None


@dataclass
class _Labeller:
    """The labelling of a recording's kept frames: what every frame reads, and what is carried
    from one frame to the next (each proposal's last mask, how many frames each got)."""

    rec: Any  # stages.recording.reader.Recording
    camera: Any  # stages.geometry.camera.PinholeCamera
    plane: Any  # stages.perception.discovery.Plane, the table
    margin: Any  # the robot mask's dilation kernel
    stamps: list[int]
    windows: list[tuple[int, int, int]]
    immovable: set[int]
    flow_dir: Path
    robot_dir: Path
    arm_depth_dir: Path
    p: MaskParams
    previous: dict[int, Any] = field(default_factory=dict)  # proposal -> its last mask (H, W) bool
    counts: dict[int, int] = field(default_factory=dict)
    bystander_frames: dict[int, int] = field(default_factory=dict)

    def frame_labels(self, t: int):
        """The label image (H, W) uint8 of frame ``t`` (0 = none, k + 1 = proposal k)."""
        import numpy as np

        owner = poked_proposal(self.windows, self.stamps[t])
        labels = np.zeros((self.rec.image_size[1], self.rec.image_size[0]), dtype=np.uint8)
        if owner is not None:
            view = self.view(t, owner)
            keep = self.label_poked(owner, view, labels)
            if self.p.track_bystanders:
                self.label_bystanders(owner, keep, view, labels)
        return labels

    def view(self, t: int, owner: int) -> _FrameView:
        """Frame ``t``'s robot mask, table-free pixels and motion while ``owner`` is poked."""
        import cv2
        import imageio.v3 as iio
        import numpy as np

        from stages.perception.discovery import world_points
        from stages.perception.optical_flow import load_flow
        from stages.robot.arm_masks import load_arm_depth

        p, n = self.p, len(self.stamps)
        f_out = load_flow(self.flow_dir, t) if t + 1 < n else None
        f_in = load_flow(self.flow_dir, t - 1) if t > 0 else None
        arm = cv2.dilate((iio.imread(self.robot_dir / f"{t:06d}.png") > 0).astype(np.uint8), self.margin) > 0
        depth = self.rec.frame(t).depth.astype(np.float64)
        pts, uv = world_points(depth, self.camera, self.rec.T_world_cam)
        h = self.plane.height(pts)
        above = np.zeros(arm.shape, dtype=bool)
        ok = (h > p.min_height_m) & (h < p.max_height_m)
        above[uv[ok, 1], uv[ok, 0]] = True
        free = above.copy()
        if p.exclude_other_objects:
            for pid, last in self.previous.items():
                if pid != owner:
                    free &= ~last
        view = _FrameView(arm, above, free, moving_mask(f_out, f_in, p.flow_threshold_px))
        if p.complete_with_depth:
            view.arm_like = arm
            if p.robot_depth_tol_m > 0:
                view.arm_like = arm_like_pixels(arm, load_arm_depth(self.arm_depth_dir, t), depth,
                                                p.robot_depth_window_px, p.robot_depth_tol_m)
        return view

    def label_poked(self, owner: int, view: _FrameView, labels):
        """Label the poked object's part of the frame's motion in ``labels`` (unless its poke
        found it immovable); returns that part, (H, W) bool."""
        p, arm, free = self.p, view.arm, view.free
        m = clean_mask(view.moving & ~arm & free, p.close_px) & ~arm & free
        if p.complete_with_depth:
            m = complete_with_regions(m, free & ~view.arm_like, p.completion_overlap)
        keep = object_components(m, self.previous.get(owner), p.min_component_px, p.max_mask_jump_px)
        if keep.any() and labels_own_motion(owner, self.immovable):
            labels[keep] = owner + 1
            self.previous[owner] = keep
            self.counts[owner] = self.counts.get(owner, 0) + 1
        return keep

    def label_bystanders(self, owner: int, keep, view: _FrameView, labels) -> None:
        """Label, in ``labels``, every other object that moves while ``owner`` is poked: motion
        away from the poked object's part ``keep`` (H, W) bool, on the object's last mask."""
        import cv2
        import numpy as np

        p, arm, above = self.p, view.arm, view.above
        b = 2 * p.bystander_owner_band_px + 1
        near_owner = cv2.dilate(keep.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (b, b))) > 0
        raw = view.moving & ~arm & above & ~near_owner
        candidates = [pid for pid, last in self.previous.items()
                      if pid != owner and pid not in self.immovable and (raw & last).sum() >= p.min_component_px]
        if candidates:  # closing and hole filling only where another object shows motion at all
            stirred = clean_mask(raw, p.close_px) & ~arm & above & ~near_owner
        for pid in candidates:
            last = self.previous[pid]
            own = above & ~near_owner
            for other, other_last in self.previous.items():
                if other not in (pid, owner):
                    own &= ~other_last
            moved = bystander_components(stirred & own, last, p.min_component_px, p.bystander_min_share)
            if not moved.any():
                continue
            if p.complete_with_depth:
                moved = complete_with_regions(moved, own & ~view.arm_like, p.completion_overlap)
            moved &= labels == 0
            if moved.sum() >= p.min_component_px:
                labels[moved] = pid + 1
                self.previous[pid] = moved
                self.counts[pid] = self.counts.get(pid, 0) + 1
                self.bystander_frames[pid] = self.bystander_frames.get(pid, 0) + 1


def _labeller(recording: Path, flow_dir: Path, robot_dir: Path, arm_depth_dir: Path, proposals_dir: Path,
              p: MaskParams) -> _Labeller:
    """The labeller of a recording: its camera, the table plane fitted to its first frame, the
    poke windows and pruned proposals, and (``seed_with_proposal``) the proposals' pixels as
    their last masks."""
    import json

    import cv2
    import numpy as np

    from stages.geometry.camera import PinholeCamera
    from stages.perception.discovery import ProposalParams, fit_plane, world_points
    from stages.recording.reader import Recording

    rec = Recording(recording)
    stamps = rec.stamps_ns()
    events = rec.poke_events()
    cam = PinholeCamera(rec.K, *rec.image_size)
    pts0, uv0 = world_points(rec.frame(0).depth.astype(np.float64), cam, rec.T_world_cam)
    plane, _ = fit_plane(pts0, uv0, ProposalParams())
    k = 2 * p.robot_margin_px + 1
    margin = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    lab = _Labeller(rec, cam, plane, margin, stamps, poke_windows(events), pruned_proposals(events),
                    flow_dir, robot_dir, arm_depth_dir, p)
    if p.seed_with_proposal:
        points = np.load(proposals_dir / "points.npz")
        for d in json.loads((proposals_dir / "proposals.json").read_text()):
            lab.previous[d["id"]] = proposal_pixels(points[f"proposal_{d['id']}"], cam, rec.T_world_cam, p.close_px)
    return lab


def write_initial_masks(recording: Path, flow_dir: Path, robot_dir: Path, arm_depth_dir: Path, proposals_dir: Path,
                        kept: list[int], out: Path, p: MaskParams, progress: Callable[..., Iterable],
                        log: logging.Logger) -> dict:
    """The ``masks`` stage's work (see the module doc): one label PNG ``out/<t:06d>.png`` per
    kept frame ``t`` (0 = none, k + 1 = proposal k), from the recording (an MCAP file), the
    ``flow`` stage's folder, the robot masks and rendered arm depth, and the proposals' folder
    (``proposals.json``, ``points.npz``). ``progress(iterable, desc=, unit=)`` wraps the frame
    loop. Returns the metrics: frames, frames_with_mask, sliver_masks_dropped and
    bystander_frames (proposal id -> count)."""
    import imageio.v3 as iio

    lab = _labeller(recording, flow_dir, robot_dir, arm_depth_dir, proposals_dir, p)
    for t in progress(kept, desc="masks", unit="frame"):
        iio.imwrite(out / f"{t:06d}.png", lab.frame_labels(t))
    counts, bystander_frames = lab.counts, lab.bystander_frames
    slivers = drop_small_masks(out, kept, p.min_mask_share)
    for pid, frames in slivers.items():
        counts[pid] -= len(frames)
        log.info("proposal %s: masks dropped as slivers (under %.0f%% of its median area) at frames %s",
                 pid, 100 * p.min_mask_share, frames)
    for pid, nf in sorted(bystander_frames.items()):
        log.info("proposal %s moved in %d frames while another proposal was poked", pid, nf)
    return {"frames": len(kept),
            "frames_with_mask": {str(k): v for k, v in sorted(counts.items()) if v},
            "sliver_masks_dropped": {str(k): v for k, v in sorted(slivers.items())},
            # frames in which an object moved while another one was poked
            "bystander_frames": {str(k): v for k, v in sorted(bystander_frames.items())}}
