"""The objects' masks rendered from the trained scene (paper Sec. III-B): each object's
opacity, with the background's density 0, over the pixels whose rays may meet it.

Labels (H, W) uint8: 0 = none, object k of the scene = k + 1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.neural.data import TrainingData
from stages.neural.params import SampleCounts
from stages.neural.renderers import render_rays_chunked


def projected_box_rect(T_world_object: np.ndarray, lo, hi, data: TrainingData, pad: int = 2):
    """Pixel rectangle (u0, v0, u1, v1), exclusive ends, covering the object's box; None if off-image."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ T_world_object[:3, :3].T + T_world_object[:3, 3]
    T = data.T_world_cam
    cam = (world - T[:3, 3]) @ T[:3, :3]
    if (cam[:, 2] <= 0.01).any():
        return None
    uv = cam[:, :2] / cam[:, 2:3] * [data.K[0, 0], data.K[1, 1]] + [data.K[0, 2], data.K[1, 2]]
    w, h = data.size
    u0, v0 = np.floor(uv.min(0)).astype(int) - pad
    u1, v1 = np.ceil(uv.max(0)).astype(int) + pad + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
    return None if u0 >= u1 or v0 >= v1 else (u0, v0, u1, v1)


def occupied_pixels(occupancy: np.ndarray, lo: np.ndarray, hi: np.ndarray, T_world_object: np.ndarray,
                    data: TrainingData, pad: int = 1) -> np.ndarray | None:
    """(H, W) bool: the pixels whose rays may meet a non-empty cell of an object's occupancy
    grid (``DecomposedScene.update_occupancy``: (r, r, r) over the box [lo, hi], object frame,
    metres) at pose ``T_world_object``; None when a cell is behind the camera.

    A sample takes the state of its nearest cell centre, so each cell stands for the cube of
    one cell's size around its centre. A ray from outside that meets a non-empty cube first
    crosses one next to an empty cube (or at the grid's border): the shell. Each shell cube
    lies in the ball of radius rho (its half diagonal) about its centre c (camera frame), whose
    image lies within f rho (1 + |c_x| / c_z) / (c_z - rho) pixels of c's image along u (and
    likewise along v); that rectangle is marked, ``pad`` pixels wider. Elsewhere every sample
    of the object is empty, its density 0."""
    from scipy.ndimage import binary_erosion

    w, h = data.size
    out = np.zeros((h, w), bool)
    filled = occupancy > 0
    shell = filled & ~binary_erosion(filled, structure=np.ones((3, 3, 3), bool), border_value=0)
    cells = np.argwhere(shell)
    if len(cells) == 0:
        return out
    r = occupancy.shape[0]
    size = (np.asarray(hi, np.float64) - lo) / (r - 1)
    rho = 0.5 * float(np.linalg.norm(size))
    T = data.T_world_cam
    c = ((lo + cells * size) @ T_world_object[:3, :3].T + T_world_object[:3, 3] - T[:3, 3]) @ T[:3, :3]
    z = c[:, 2:3]
    if (z <= rho + 0.01).any():
        return None
    f = np.array([data.K[0, 0], data.K[1, 1]])
    uv = c[:, :2] / z * f + [data.K[0, 2], data.K[1, 2]]
    reach = f * rho * (1 + np.abs(c[:, :2]) / z) / (z - rho)  # (N, 2) pixels
    u0, v0 = (np.floor(uv - reach).astype(np.int64) - pad).T
    u1, v1 = (np.ceil(uv + reach).astype(np.int64) + pad).T
    u0, v0, u1, v1 = np.maximum(u0, 0), np.maximum(v0, 0), np.minimum(u1, w - 1), np.minimum(v1, h - 1)
    keep = (u0 <= u1) & (v0 <= v1)
    u0, v0, u1, v1 = u0[keep], v0[keep], u1[keep], v1[keep]
    for du in range(int((u1 - u0).max(initial=-1)) + 1):
        for dv in range(int((v1 - v0).max(initial=-1)) + 1):
            sel = (u0 + du <= u1) & (v0 + dv <= v1)
            out[v0[sel] + dv, u0[sel] + du] = True
    return out


def render_object_masks(scene, data: TrainingData, i: int, counts, device, arm_depth=None, threshold=0.5):
    """(H, W) uint8 labels of kept frame ``i`` rendered as in the paper: background density 0
    and each object's radiance 1, which renders its opacity, so only the densities are
    evaluated (no radiance); label k + 1 where object k's opacity exceeds ``threshold``. Pixels
    where the arm (rendered depth ``arm_depth``, H x W metres, inf = none) is in front of the
    object are 0 (the arm occludes it).

    Rendered are the pixels whose rays may meet an object: with the scene's occupancy grids
    cached, those of ``occupied_pixels`` (a fraction of the boxes' rectangles), else the
    rectangles of the projected boxes."""
    w, h = data.size
    T = scene.object_poses(torch.tensor([i], device=device))[:, 0].cpu().double().numpy()
    todo = np.zeros((h, w), bool)
    for k, o in enumerate(scene.objects):
        lo, hi = o.lo.cpu().numpy().astype(np.float64), o.hi.cpu().numpy().astype(np.float64)
        seen = None
        if scene.occupancy is not None:
            seen = occupied_pixels(scene.occupancy[k].cpu().numpy(), lo, hi, T[k], data)
        if seen is not None:
            todo |= seen
            continue
        r = projected_box_rect(T[k], lo, hi, data)
        if r is not None:
            todo[r[1]:r[3], r[0]:r[2]] = True
    labels = np.zeros((h, w), np.uint8)
    vv, uu = np.nonzero(todo)
    if len(vv):
        _label_pixels(scene, data, i, counts, device, vv, uu, labels, arm_depth, threshold)
    return labels


def _label_pixels(scene, data, i, counts, device, vv, uu, labels, arm_depth, threshold) -> None:
    """Render the pixels (vv, uu) (N,) each of kept frame ``i`` and label them. The rays are
    rendered in groups that meet the same object boxes: a ray gets samples in those boxes
    only, not also those of the boxes its neighbours in a batch meet."""
    dirs = data.dirs[vv, uu].to(device)
    origins = data.origin.to(device).expand(len(dirs), 3)
    frames = torch.full((len(dirs),), i, dtype=torch.long, device=device)
    hits = scene.box_hits(origins, dirs, frames)  # (K, N)
    signature = (hits.long() << torch.arange(len(hits), device=device)[:, None]).sum(0)
    for sig in signature.unique().tolist():
        if sig == 0:  # no box on the ray: nothing to label
            continue
        group = (signature == sig).nonzero()[:, 0]
        _label_rays(scene, counts, origins[group], dirs[group], frames[group], vv[group.cpu().numpy()],
                    uu[group.cpu().numpy()], labels, arm_depth, threshold)


def _label_rays(scene, counts, origins, dirs, frames, vv, uu, labels, arm_depth, threshold) -> None:
    out = render_rays_chunked(scene, origins, dirs, frames, counts, with_background=False, with_colour=False)
    op = out["field_opacity"][1:].cpu().numpy()  # (K, N)
    best = op.argmax(0)
    on = op.max(0) > threshold
    if arm_depth is not None:
        depth = (out["depth"] / out["opacity"].clamp_min(1e-6)).cpu().numpy()
        on &= ~(arm_depth[vv, uu] < depth - 0.01)
    labels[vv[on], uu[on]] = (best[on] + 1).astype(np.uint8)


def render_masks(scene, data: TrainingData, object_ids: list[int], p, device, out: Path, arm_depth_dir: Path,
                 progress) -> None:
    """Rendered label PNGs ``NNNNNN.png`` (H, W) uint8 (0 = none, id + 1 = object id) in
    ``out`` for every ``p.mask_frame_stride``-th kept frame, with ``p.mask_samples`` samples
    per ray in each box and beta ``p.mask_beta_m`` (``ReconstructParams``); the arm's rendered
    depth (``arm_depth_dir``) occludes the objects."""
    import imageio.v3 as iio

    from stages.neural.fields import fixed_beta
    from stages.robot.arm_masks import load_arm_depth

    out.mkdir(parents=True, exist_ok=True)
    counts = SampleCounts(background=0, near_depth=0, object=p.mask_samples)
    lut = np.zeros(256, np.uint8)
    for k, oid in enumerate(object_ids):
        lut[k + 1] = oid + 1
    with fixed_beta(scene.objects, p.mask_beta_m):
        scene.update_occupancy()
        frames = range(0, len(data.kept), max(1, p.mask_frame_stride))
        for i in progress(frames, desc="reconstruct: render masks", unit="frame"):
            t = data.kept[i]
            labels = render_object_masks(scene, data, i, counts, device, load_arm_depth(arm_depth_dir, t))
            iio.imwrite(out / f"{t:06d}.png", lut[labels])
    scene.clear_occupancy()
