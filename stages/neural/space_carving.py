"""Space carving of an object's box: the part of it that the recording shows must be solid.

A camera ray that measured depth D at a pixel saw empty space everywhere in front of D. Mapped
into an object's frame by its pose in each frame, the voxels of the object's box that no frame
ever saw empty form its carved hull: the object plus whatever nothing could see, such as the
far side of a box below its top face, or the table's shadow behind it. The solid core keeps
of that hull only what lies below a measured surface point of the object itself (in the world
column of the frame that measured it), at least ``margin_m`` inside that region and above the
support plane: the unseen inside of an object resting on a table, not the shadow beside it.

Units: metres. Object frames as in ``stages.neural.scene``: x_world = T_world_object x_object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class SolidCore:
    """A boolean voxel grid over an object's box in its own frame: True = solid."""

    lo: np.ndarray  # (3,) m, the grid's corner
    voxel_m: float
    solid: np.ndarray  # (nx, ny, nz) bool
    _on_device: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: whether object-frame points ``x`` (N, 3) m fall in a solid voxel (points
        outside the grid are not solid). Called every iteration: the grid, its corner and its
        size are copied to ``x``'s device once."""
        key = (x.device, x.dtype)
        if key not in self._on_device:
            self._on_device[key] = (torch.as_tensor(self.solid, device=x.device),
                                    torch.as_tensor(self.lo, dtype=x.dtype, device=x.device),
                                    torch.as_tensor(self.solid.shape, device=x.device))
        grid, lo, size = self._on_device[key]
        idx = torch.floor((x - lo) / self.voxel_m).long()
        inside = ((idx >= 0) & (idx < size)).all(-1)
        out = torch.zeros(len(x), dtype=torch.bool, device=x.device)
        i = idx[inside]
        out[inside] = grid[i[:, 0], i[:, 1], i[:, 2]]
        return out

    @property
    def volume_m3(self) -> float:
        return float(self.solid.sum()) * self.voxel_m ** 3


def voxel_centres(lo, hi, voxel_m: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Centres (N, 3) m of the voxels of edge ``voxel_m`` tiling the box lo..hi (3,) each, in
    C order over the grid shape (nx, ny, nz) returned with them."""
    axes = [np.arange(float(a) + voxel_m / 2, float(b), voxel_m) for a, b in zip(lo, hi)]
    shape = tuple(len(a) for a in axes)
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), shape


def carve_solid_core(depth: np.ndarray, object_mask: np.ndarray, camera, T_world_cam: np.ndarray,
                     T_world_object: np.ndarray, lo, hi, plane: tuple[np.ndarray, float], *,
                     voxel_m: float = 0.004, free_margin_m: float = 0.005, min_free_views: int = 2,
                     margin_m: float = 0.006) -> SolidCore:
    """The solid core of one object (see the module docstring).

    depth (F, H, W) m along the camera z (0 = none); object_mask (F, H, W) bool, the object's
    pixels; camera a ``stages.geometry.camera.PinholeCamera`` at T_world_cam (4, 4); T_world_object
    (F, 4, 4) the object's pose in each frame; lo, hi (3,) its box in its frame; plane =
    (unit normal (3,), offset) of the support plane n.x + offset = 0, n pointing up. A voxel
    counts as seen empty in a frame when its camera depth is at least ``free_margin_m`` in
    front of the depth measured at its pixel, and as carved when ``min_free_views`` frames saw
    it empty (a single flying pixel carves nothing).
    """
    from scipy import ndimage

    from stages.geometry.transforms import invert, transform_points

    X, shape = voxel_centres(lo, hi, voxel_m)
    up = np.asarray(plane[0], dtype=np.float64)
    up = up / np.linalg.norm(up)
    offset = float(plane[1])
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    T_cam_world = invert(T_world_cam)
    free = np.zeros(len(X), np.int32)
    under = np.zeros(len(X), bool)
    above = np.ones(len(X), bool)
    for f in range(len(depth)):
        xw = transform_points(T_world_object[f], X)
        height = xw @ up + offset
        above &= height > margin_m
        xc = transform_points(T_cam_world, xw)
        ahead = np.nonzero(xc[:, 2] > 0)[0]
        uv = np.floor(camera.project(xc[ahead]) + 0.5).astype(np.int64)
        on = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        ahead, uv = ahead[on], uv[on]
        d = depth[f][uv[:, 1], uv[:, 0]]
        free[ahead[(d > 0) & (xc[ahead, 2] < d - free_margin_m)]] += 1
        pts, _ = camera.backproject(depth[f], object_mask[f])
        if len(pts) == 0:
            continue
        ps = transform_points(T_world_cam, pts)
        # the highest measured point of the object in each world column of voxel_m
        ia, ib = np.floor(ps @ e1 / voxel_m).astype(np.int64), np.floor(ps @ e2 / voxel_m).astype(np.int64)
        a0, b0 = ia.min(), ib.min()
        top = np.full((ia.max() - a0 + 1, ib.max() - b0 + 1), -np.inf)
        np.maximum.at(top, (ia - a0, ib - b0), ps @ up + offset)
        xa = np.floor(xw @ e1 / voxel_m).astype(np.int64) - a0
        xb = np.floor(xw @ e2 / voxel_m).astype(np.int64) - b0
        col = (xa >= 0) & (xa < top.shape[0]) & (xb >= 0) & (xb < top.shape[1])
        below = np.zeros(len(X), bool)
        below[col] = height[col] < top[xa[col], xb[col]]
        under |= below
    # margin_m inside both the hull and the measured columns: a column's edge is a voxel wide,
    # and beside an unseen side the hull holds the side's shadow
    covered = (free < min_free_views).reshape(shape) & under.reshape(shape)
    solid = (ndimage.distance_transform_edt(covered, sampling=voxel_m) > margin_m) & above.reshape(shape)
    return SolidCore(np.asarray(lo, dtype=np.float64), voxel_m, solid)
