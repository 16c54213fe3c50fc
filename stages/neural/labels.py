"""The training labels: which object each pixel of each kept frame shows.

The flow masks cover an object only while it moves: ``rest_frame_labels`` carries them into
the frames where it rests, ``static_twist_index`` says which frames share a pose (where the
object has no mask it has not moved), ``anchor_labels`` keeps the frames at the first pose,
and ``relabel`` numbers the objects as the scene does. Labels are (F, H, W) uint8 with
object k as k + 1; depth in metres along the camera z (0 = none).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stages.neural.data import TrainingData
from stages.neural.params import ReconstructParams


def static_twist_index(labels: torch.Tensor, object_ids: list[int]) -> torch.Tensor:
    """(K, F): for each object, the frame whose pose twist each kept frame uses. A frame where
    the object has no mask (it is not being poked, so it does not move) uses the previous
    frame's; frames before its first mask use frame 0's (fixed)."""
    has = torch.stack([(labels == k + 1).flatten(1).any(1) for k in object_ids])  # (K, F)
    F_ = labels.shape[0]
    out = torch.zeros(len(object_ids), F_, dtype=torch.long)
    for k in range(len(object_ids)):
        cur = 0
        for f in range(F_):
            if has[k, f] and f > 0:
                cur = f
            out[k, f] = cur
    return out


def anchor_labels(labels: torch.Tensor, twist_index: torch.Tensor) -> torch.Tensor:
    """(F, H, W) labels keeping object k's (label k + 1) only in the frames that use frame 0's
    pose twist (``twist_index`` (K, F) == 0): where its pose is exactly known."""
    out = labels.clone()
    for k in range(twist_index.shape[0]):
        off = twist_index[k] != 0
        out[off[:, None, None] & (labels == k + 1)] = 0
    return out


def above_support_regions(depth: np.ndarray, dirs: np.ndarray, origin: np.ndarray, normal: np.ndarray,
                          offset: float, min_height_m: float, max_height_m: float) -> np.ndarray:
    """(F, H, W) bool: the pixels of ``depth`` (F, H, W) metres along the camera z (0 = none)
    whose points (rays ``origin`` (3,) + z ``dirs`` (H, W, 3), camera-z component 1) lie between
    ``min_height_m`` and ``max_height_m`` above the support plane n.x + offset = 0 (n (3,) up)."""
    n = np.asarray(normal, dtype=np.float64)
    h0 = float(np.asarray(origin, dtype=np.float64) @ n) + offset
    hd = (np.asarray(dirs, dtype=np.float64) @ n).astype(np.float32)
    out = np.empty(depth.shape, bool)
    for f in range(len(depth)):  # frame by frame: a (F, H, W) float height would be ~0.5 GB
        height = h0 + depth[f] * hd
        out[f] = (depth[f] > 0) & (height > min_height_m) & (height < max_height_m)
    return out


def rest_frame_labels(labels: np.ndarray, robot: np.ndarray, depth: np.ndarray, depth_tol_m: float,
                      geometry: MaskGeometry | None = None, window: int = 8,
                      from_border: bool = True, regions: np.ndarray | None = None,
                      completion_overlap: float = 0.1, robot_margin_px: int = 6) -> np.ndarray:
    """Object masks for the frames where an object is at rest (the flow masks only cover it
    while it moves): a frame without object k's mask takes a mask of k from a nearby masked
    frame (the nearest earlier ones; before k's first motion: its first ones), since the object
    has not moved since; pixels of the robot, of another object's mask, or whose depth differs
    from the source's by more than ``depth_tol_m`` are left out.

    Without ``geometry`` the source is the nearest masked frame and its pixels are copied as
    they are. With it, the flow masks' stray pixels (points outside the object's box in its own
    frame, e.g. another object's flow) are dropped, the source is the masked frame among the
    ``window`` nearest with the most pixels left (the masks shrink as a poke slows down), and
    its points are carried into the rest frame by the object's poses and projected there.
    With ``from_border`` False, a source mask touching the image border is not carried: an
    object resting partly out of view cannot be re-registered, and copies of its one cut view
    in every rest frame would outweigh the frames that show it whole.
    With ``regions`` (F, H, W) bool (the above-table pixels, ``above_support_regions``), each
    carried mask is then completed with the connected regions of its frame that it covers by at
    least ``completion_overlap`` (``stages.perception.motion_masks.complete_with_regions``, as
    the flow masks are): the last moving frame often shows the object partly hidden behind the
    pusher, which has left by the time it rests. Only pixels no other object holds, off the robot mask dilated by
    ``robot_margin_px``, are added; one that two objects take goes to the nearer
    (``completed_rest_labels``).

    labels (F, H, W) uint8 (object k = k + 1), robot (F, H, W) bool, depth (F, H, W) metres
    (0 = none) -> (F, H, W) uint8."""
    from stages.perception.motion_masks import touches_image_border

    out = labels.copy()
    F_, H, W = labels.shape
    carried: dict[int, list[int]] = {}
    for k in (int(x) for x in np.unique(labels) if x > 0):
        own = labels == k
        if geometry is not None and k in geometry.boxes:
            own = np.stack([geometry.inside_box(k, i, own[i], depth[i]) if own[i].any() else own[i] for i in range(F_)])
            out[(labels == k) & ~own] = 0
        area = own.reshape(F_, -1).sum(1)
        masked = np.flatnonzero(area > 0)
        if len(masked) == 0:
            continue
        for f in np.flatnonzero(area == 0):
            before_first = not (masked < f).any()
            near = masked[:window] if before_first else masked[masked < f][-window:]
            if geometry is None:  # the nearest in time: the object is where it was then
                src = near[0] if before_first else near[-1]
            else:
                src = near[np.argmax(area[near])]
            if not from_border and touches_image_border(own[src]):
                continue
            if geometry is None or k not in geometry.boxes:
                mask, d_src = own[src], depth[src]
            else:
                mask, d_src = geometry.warp(k, src, f, own[src], depth[src])
            d_f = depth[f]
            agree = (d_f <= 0) | (d_src <= 0) | (np.abs(d_f - d_src) <= depth_tol_m)
            out[f][mask & ~robot[f] & (out[f] == 0) & agree] = k
            carried.setdefault(k, []).append(int(f))
    if regions is not None:
        by_frame: dict[int, list[int]] = {}
        for k, frames in carried.items():
            for f in frames:
                by_frame.setdefault(f, []).append(k)
        for f, ks in by_frame.items():
            out[f] = completed_rest_labels(out[f], ks, regions[f], robot[f], completion_overlap, robot_margin_px)
    return out


def completed_rest_labels(labels: np.ndarray, objects: list[int], region: np.ndarray, robot: np.ndarray,
                          min_overlap: float, robot_margin_px: int) -> np.ndarray:
    """One frame's labels (H, W) uint8 with each of ``objects``' masks completed by the
    connected components of ``region`` (H, W) bool it covers by at least ``min_overlap``
    (``stages.perception.motion_masks.complete_with_regions``). Only unlabelled pixels off the
    ``robot`` mask dilated by ``robot_margin_px`` are added; where the components two objects take touch (two
    resting objects seen against each other form one above-table region), each such pixel goes
    to the object whose mask is nearest."""
    import cv2
    from scipy.ndimage import distance_transform_edt

    from stages.perception.motion_masks import complete_with_regions

    near_robot = robot
    if robot.any() and robot_margin_px > 0:
        r = 2 * robot_margin_px + 1
        near_robot = cv2.dilate(robot.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (r, r))) > 0
    open_ = region & ~near_robot & (labels == 0)
    grown = {k: complete_with_regions(labels == k, region & ~near_robot, min_overlap) & open_ for k in objects}
    out = labels.copy()
    claims = np.sum(list(grown.values()), axis=0)  # how many objects take each pixel
    for k, g in grown.items():
        out[g & (claims == 1)] = k
    contested = claims > 1
    if contested.any():
        ks = [k for k, g in grown.items() if (g & contested).any()]
        dist = np.stack([np.where(grown[k], distance_transform_edt(labels != k), np.inf) for k in ks])
        nearest = np.asarray(ks, dtype=out.dtype)[np.argmin(dist, axis=0)]
        out[contested] = nearest[contested]
    return out


def relabel(labels: torch.Tensor, object_ids: list[int]) -> torch.Tensor:
    """(F, H, W) labels with object ``object_ids[i]`` (label id + 1) as i + 1, the rest 0."""
    lut = torch.zeros(256, dtype=torch.uint8)
    for i, k in enumerate(object_ids):
        lut[k + 1] = i + 1
    return lut[labels.long()]


@dataclass
class MaskGeometry:
    """What ``rest_frame_labels`` needs to check mask pixels against an object's box and carry
    them between frames: intrinsics K (3, 3), T_world_cam (4, 4), per label the object's poses
    T_world_object (F, 4, 4) and its box (lo, hi) in its own frame (metres)."""

    K: np.ndarray
    T_world_cam: np.ndarray
    T_world_object: dict
    boxes: dict

    def _world_points(self, mask: np.ndarray, depth: np.ndarray):
        """World points (N, 3) of the pixels of ``mask`` with depth, and their (u, v) (N, 2)."""
        from stages.geometry.camera import PinholeCamera
        from stages.geometry.transforms import transform_points

        cam, uv = PinholeCamera(self.K, mask.shape[1], mask.shape[0]).backproject(depth, mask)
        return transform_points(self.T_world_cam, cam), uv

    def inside_box(self, k: int, i: int, mask: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(H, W) the pixels of ``mask`` whose points (depth of frame i) lie in object k's box;
        pixels without depth are kept."""
        from stages.geometry.transforms import invert, transform_points

        x, uv = self._world_points(mask, depth)
        xo = transform_points(invert(self.T_world_object[k][i]), x)
        lo, hi = (np.asarray(b) for b in self.boxes[k])
        keep = mask & ~(depth > 0)
        ok = ((xo >= lo) & (xo <= hi)).all(1)
        keep[uv[ok, 1], uv[ok, 0]] = True
        return keep

    def warp(self, k: int, src: int, dst: int, mask: np.ndarray, depth: np.ndarray):
        """Object k's pixels ``mask`` of frame ``src`` (depth (H, W) metres) carried into frame
        ``dst`` by the object's poses: ((H, W) mask, (H, W) their depth, 0 = none), the nearest
        point per pixel, gaps of one pixel closed."""
        from scipy import ndimage

        from stages.geometry.camera import PinholeCamera
        from stages.geometry.transforms import invert, transform_points

        H, W = mask.shape
        x, _ = self._world_points(mask, depth)
        M = self.T_world_object[k][dst] @ invert(self.T_world_object[k][src])
        cam = transform_points(invert(self.T_world_cam), transform_points(M, x))
        cam = cam[cam[:, 2] > 1e-3]
        z = cam[:, 2]
        u, v = np.rint(PinholeCamera(self.K, W, H).project(cam)).astype(int).T
        on = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        zbuf = np.full((H, W), np.inf)
        np.minimum.at(zbuf, (v[on], u[on]), z[on])
        closed = ndimage.grey_erosion(zbuf, size=(3, 3))  # the nearest depth around each pixel
        zbuf = np.where(np.isfinite(zbuf), zbuf, closed)
        out = np.isfinite(zbuf)
        return out, np.where(out, zbuf, 0.0)


def training_labels(data: TrainingData, object_ids: list[int], T_init: np.ndarray, boxes: dict,
                    plane: tuple[np.ndarray, float], p: ReconstructParams) -> torch.Tensor:
    """(F, H, W) uint8 labels to train on: ``data.labels`` (the flow masks, object id k as
    k + 1) with the objects at rest labelled (``rest_frame_labels``, when ``p.rest_masks``),
    then renumbered so that object ``object_ids[i]`` is i + 1 (the scene's order).
    T_init (K, F, 4, 4) the initial T_world_object in ``object_ids``' order; ``boxes`` {id:
    (lo, hi)} each object's box in its frame (m); ``plane`` (unit normal (3,), offset m) of
    the support plane n.x + offset = 0 in the world frame."""
    labels = data.labels
    if p.rest_mask_source not in ("warped", "nearest"):
        raise ValueError(f"reconstruct.rest_mask_source must be 'warped' or 'nearest', got {p.rest_mask_source!r}")
    if p.rest_masks:
        geometry = None if p.rest_mask_source == "nearest" else MaskGeometry(
            data.K, data.T_world_cam, {k + 1: T_init[i] for i, k in enumerate(object_ids)},
            {k + 1: boxes[k] for k in object_ids})
        regions = None
        if p.rest_mask_completion_overlap > 0:
            regions = above_support_regions(data.depth.numpy(), data.dirs.numpy(), data.origin.numpy(),
                                            plane[0], plane[1], p.rest_mask_min_height_m, p.rest_mask_max_height_m)
        labels = torch.from_numpy(rest_frame_labels(labels.numpy(), data.robot.numpy(), data.depth.numpy(),
                                                    p.rest_mask_depth_tol_m, geometry, p.rest_mask_window,
                                                    p.rest_mask_from_border, regions,
                                                    p.rest_mask_completion_overlap, p.rest_mask_robot_margin_px))
    return relabel(labels, object_ids)
