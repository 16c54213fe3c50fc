"""The reconstruction's training data: the kept frames' colour, depth, object and robot masks
(on the CPU), their camera rays, and the boxes the fields live in.

Shapes: F kept frames of H x W pixels; R rays in a batch. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class TrainingData:
    """The kept frames, on the CPU: rgb (F, H, W, 3) uint8, depth (F, H, W) float32 metres
    (0 = none), labels (F, H, W) uint8 (object id k has label k + 1 as loaded; ``reconstruct``
    relabels them so that the scene's i-th object has i + 1), robot (F, H, W) bool,
    z_max (H, W) float32 (each pixel's largest depth over the frames, 0 = never measured),
    z_support (H, W) float32 (z_max or, where farther, the depth at which the pixel's ray meets
    the support plane: the background surface under objects that never leave a pixel),
    dirs (H, W, 3) world ray directions with camera-z component 1, origin (3,) metres;
    K (3, 3) intrinsics and T_world_cam (4, 4) of the static camera."""

    kept: list[int]
    rgb: torch.Tensor
    depth: torch.Tensor
    labels: torch.Tensor
    robot: torch.Tensor
    z_max: torch.Tensor
    z_support: torch.Tensor
    dirs: torch.Tensor
    origin: torch.Tensor
    K: np.ndarray
    T_world_cam: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) pixels."""
        return self.rgb.shape[2], self.rgb.shape[1]

    def batch(self, f, v, u, device):
        """Rays of pixels (frame index f, row v, column u) (R,) each, on ``device``: frames,
        origins (R, 3), dirs (R, 3), rgb (R, 3) in [0, 1], depth, labels, z_max, z_support (R,)."""
        f, v, u = (torch.as_tensor(np.asarray(a), dtype=torch.long) for a in (f, v, u))
        return {"frames": f.to(device), "origins": self.origin.expand(len(f), 3).to(device),
                "dirs": self.dirs[v, u].to(device), "rgb": (self.rgb[f, v, u].float() / 255).to(device),
                "depth": self.depth[f, v, u].to(device), "labels": self.labels[f, v, u].to(device),
                "z_max": self.z_max[v, u].to(device),
                "z_support": self.z_support[v, u].to(device)}


def load_training_data(rec, kept: list[int], masks_dir: Path, robot_dir: Path, progress,
                       plane: tuple[np.ndarray, float] | None = None) -> TrainingData:
    """The kept frames of ``rec`` with their masks; ``plane`` = (unit normal (3,), offset m) of
    the support plane n.x + offset = 0 in the world frame (None: z_support = z_max)."""
    import imageio.v3 as iio

    w, h = rec.image_size
    F_ = len(kept)
    rgb = np.empty((F_, h, w, 3), np.uint8)
    depth = np.empty((F_, h, w), np.float32)
    labels = np.empty((F_, h, w), np.uint8)
    robot = np.empty((F_, h, w), bool)
    index = {t: i for i, t in enumerate(kept)}
    for frame in progress(rec.frames(kept), total=F_, desc="reconstruct: load frames", unit="frame"):
        i = index[frame.index]
        rgb[i] = frame.rgb
        d = np.nan_to_num(frame.depth, nan=0.0)
        depth[i] = np.where(np.isfinite(d) & (d > 0), d, 0.0)
        labels[i] = iio.imread(masks_dir / f"{frame.index:06d}.png")
        robot[i] = iio.imread(robot_dir / f"{frame.index:06d}.png") > 0
    K = np.asarray(rec.K, dtype=np.float64)
    T = np.asarray(rec.T_world_cam, dtype=np.float64)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
    dirs = d_cam @ T[:3, :3].T
    z_max = depth.max(0)
    z_support = z_max if plane is None else np.maximum(z_max, plane_depth(dirs, T[:3, 3], *plane))
    return TrainingData(kept, torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(labels),
                        torch.from_numpy(robot), torch.from_numpy(z_max),
                        torch.from_numpy(z_support.astype(np.float32)), torch.from_numpy(dirs.astype(np.float32)),
                        torch.as_tensor(T[:3, 3], dtype=torch.float32), K, T)


def plane_depth(dirs: np.ndarray, origin: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """(...) depth (metres along the camera z) at which rays ``origin`` (3,) + t ``dirs`` (..., 3)
    (camera-z component 1) meet the plane n.x + offset = 0; 0 where they never do in front."""
    n = np.asarray(normal, dtype=np.float64)
    nd = dirs @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(float(origin @ n) + offset) / nd
    return np.where(np.isfinite(t) & (t > 0), t, 0.0)


def _world_points(data: TrainingData, z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) world points of the pixels of ``mask`` with a depth in ``z`` (H, W metres, 0 = none)."""
    v, u = np.nonzero((z > 0) if mask is None else (mask & (z > 0)))
    return data.origin.numpy()[None] + data.dirs.numpy()[v, u] * z[v, u, None]


def object_box(data: TrainingData, obj: int, T_world_object: np.ndarray, margin_m: float,
               per_frame: int = 2000, seed: int = 0, voxel_m: float = 0.01) -> tuple[list[float], list[float]]:
    """The object's box in its own frame (lo, hi metres): its mask points over the kept frames,
    mapped through its initial poses (F, 4, 4) into the object frame, voxelised; the densest
    connected blob of voxels (a mask's stray pixels and a bad initial pose scatter a few
    points far away), plus a margin."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    pts = []
    for i in range(len(data.kept)):
        mask = data.labels[i].numpy() == obj + 1
        if not mask.any():
            continue
        p = _world_points(data, data.depth[i].numpy(), mask)
        if len(p) > per_frame:
            p = p[rng.choice(len(p), per_frame, replace=False)]
        T = T_world_object[i]
        pts.append((p - T[:3, 3]) @ T[:3, :3])
    if not pts:
        raise ValueError(f"object {obj} has no mask pixel with depth in any kept frame: cannot bound it")
    pts = np.concatenate(pts)
    cells = np.floor(pts / voxel_m).astype(np.int64)
    base = cells.min(0)
    cells -= base
    grid = np.zeros(cells.max(0) + 1, np.int64)
    np.add.at(grid, tuple(cells.T), 1)
    dense = grid >= max(2, 0.1 * np.median(grid[grid > 0]))
    comp, n = ndimage.label(dense, structure=np.ones((3, 3, 3)))
    if n == 0:
        raise ValueError(f"object {obj}: its mask points form no dense blob: cannot bound it")
    weight = ndimage.sum(grid, comp, index=np.arange(1, n + 1))
    keep = np.argwhere(comp == 1 + int(np.argmax(weight)))
    lo = (keep.min(0) + base) * voxel_m - margin_m
    hi = (keep.max(0) + 1 + base) * voxel_m + margin_m
    return lo.round(4).tolist(), hi.round(4).tolist()


def background_box(data: TrainingData, margin_m: float = 0.03, max_extent_m: float = 4.0):
    """The world box (lo, hi metres) holding every pixel's farthest measured point, plus a margin."""
    pts = _world_points(data, data.z_max.numpy())
    if len(pts) == 0:
        raise ValueError("no valid depth in any kept frame: cannot bound the background")
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    hi = np.minimum(hi, lo + max_extent_m)
    return lo.round(4).tolist(), hi.round(4).tolist()
