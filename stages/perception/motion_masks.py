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
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MaskParams:
    flow_threshold_px: float = 1.0
    min_component_px: int = 60
    close_px: int = 3
    robot_margin_px: int = 6  # extra dilation of the robot mask: flow bleeds past the arm's edge
    min_height_m: float = 0.006  # pixels on the table plane (or below) are not the object
    max_height_m: float = 0.35
    # complete each flow mask with the above-table region it lies in (slow-moving or
    # textureless parts of the object have little flow); needs this share of the region
    complete_with_depth: bool = True
    completion_overlap: float = 0.1
    # near the arm, a pixel is arm only if its depth is within this of the arm's rendered depth
    # around it (0 turns the depth-aware robot mask off: the dilated mask is used throughout)
    robot_depth_tol_m: float = 0.015
    robot_depth_window_px: int = 12  # how far from a pixel the arm's rendered depth is looked up
    # once an object has a mask, the largest moving component is its own only within this of
    # its last mask (0: anywhere): when it leaves the image or hides behind the arm, flow
    # elsewhere (another object at the arm's edge) must not take its label
    max_mask_jump_px: int = 40
    # before an object's first mask, its proposal's projected points are its last mask (False:
    # none, the largest moving component anywhere is taken)
    seed_with_proposal: bool = True
    # leave the other objects' last masks out of the poked object's flow and completion
    exclude_other_objects: bool = True
    # a frame's mask under this share of its object's median mask area (over the frames that
    # have one) is dropped (0 = keep every mask): as the pusher lifts off, the sliver of the
    # object it uncovers carries the pusher's flow, not the object's motion (the default
    # scene's duck got 73-121 px masks, against its median 2335, in four frames after its last
    # push, and pose_init chained a 14 deg step from them)
    min_mask_share: float = 0.25
    # an object that moves while another is poked gets a mask from the moving pixels on its last
    # mask, when they cover at least this share of it, away from the poked object's mask by
    # ``bystander_owner_band_px`` (flow bleeds a few pixels past a moving edge)
    track_bystanders: bool = True
    bystander_min_share: float = 0.2
    bystander_owner_band_px: int = 8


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
    pusher's fringe or flow noise (scene seed 1: 5098 moving pixels while the fixed thermos
    was poked gave it a mask, a pose track and a mesh)."""
    return owner is not None and owner not in immovable


def moving_mask(flow_out, flow_in, threshold: float):
    """(H, W) bool: pixels of a frame moving towards the next frame (``flow_out``) or reached
    by moving pixels of the previous frame (``flow_in``, splatted forward)."""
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
    """Morphological closing, then holes filled."""
    import cv2
    import numpy as np
    from scipy.ndimage import binary_fill_holes

    k = 2 * close_px + 1
    closed = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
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
