"""The decomposed reconstruction's data, training loop, checkpoints and renderings.

Used by the ``reconstruct`` stage (training) and by ``mesh`` and ``evaluate`` (loading the
trained scene). Shapes: F kept frames of H x W pixels; K objects; R rays in a batch.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from stages.neural.scene import DecomposedScene
from stages.neural.fields import BackgroundField, GridEncoding, ObjectSDF
from stages.neural.samplers import RaySampler


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("reconstruct.device is 'cuda' but torch sees no CUDA device")
    return torch.device(name)


@dataclass
class TrainingData:
    """The kept frames, on the CPU: rgb (F, H, W, 3) uint8, depth (F, H, W) float32 metres
    (0 = none), labels (F, H, W) uint8 (object id k has label k + 1 as loaded; ``reconstruct``
    relabels them so that the scene's i-th object has i + 1), robot (F, H, W) bool,
    z_max (H, W) float32 (each pixel's largest depth over the frames, 0 = never measured),
    z_support (H, W) float32 (z_max or, where farther, the depth at which the pixel's ray meets
    the support plane: the background surface under objects that never leave a pixel),
    dirs (H, W, 3) world ray directions with camera-z component 1, origin (3,) metres."""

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
        return self.rgb.shape[2], self.rgb.shape[1]

    def batch(self, f, v, u, device):
        """Rays of pixels (frame index f, row v, column u) (R,) each."""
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
                        torch.from_numpy(robot), torch.from_numpy(z_max), torch.from_numpy(z_support.astype(np.float32)),
                        torch.from_numpy(dirs.astype(np.float32)),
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


def build_scene(p, bg_box, object_boxes, T_init: torch.Tensor, twist_index: torch.Tensor | None = None,
                mean_gauge: torch.Tensor | None = None) -> DecomposedScene:
    background = BackgroundField(bg_box[0], bg_box[1], p.background_field)
    objects = [ObjectSDF(lo, hi, p.object_field) for lo, hi in object_boxes]
    return DecomposedScene(background, objects, T_init, twist_index, mean_gauge)


def pose_gauges(twist_index: torch.Tensor, min_share: float) -> torch.Tensor:
    """(K,) bool: the objects whose frame-0 twist is shared by fewer than ``min_share`` of the
    F frames (``twist_index`` (K, F)). Holding frame 0's pose pins the shape to those frames'
    data only; when they are few (the box of the default scene, pushed from its 13th kept frame
    on), the other frames pull the shape off them and every later pose inherits the offset,
    so such an object is centred on the mean of its twists instead (DecomposedScene)."""
    return (twist_index == 0).float().mean(1) < min_share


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
                      geometry: "MaskGeometry | None" = None, window: int = 8,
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
    least ``completion_overlap`` (``stages.masks.complete_with_regions``, as the flow masks are):
    the last moving frame often shows the object partly hidden behind the pusher, which has
    left by the time it rests. Only pixels no other object holds, off the robot mask dilated by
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
    (``stages.masks.complete_with_regions``). Only unlabelled pixels off the ``robot`` mask
    dilated by ``robot_margin_px`` are added; where the components two objects take touch (two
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


class RowwiseAdam:
    """Adam on the pose twists (K, F, 6) that updates only the rows a batch touched (a frame
    that no ray saw keeps its moments and its value: no stale-momentum drift). ``lr`` is a
    scalar or one rate per twist component (6,)."""

    def __init__(self, param: torch.Tensor, lr, betas=(0.9, 0.99), eps: float = 1e-12):
        self.param, self.lr, self.betas, self.eps = param, lr, betas, eps
        self.m = torch.zeros_like(param)
        self.v = torch.zeros_like(param)
        self.t = torch.zeros(param.shape[:2], device=param.device)

    @torch.no_grad()
    def step(self, lr) -> None:
        """One step with rate ``lr``: a scalar or a (6,) tensor, one per twist component."""
        g = self.param.grad
        if g is None:
            return
        rows = g.abs().sum(-1) > 0
        if not rows.any():
            return
        b1, b2 = self.betas
        self.t[rows] += 1
        self.m[rows] = b1 * self.m[rows] + (1 - b1) * g[rows]
        self.v[rows] = b2 * self.v[rows] + (1 - b2) * g[rows] ** 2
        t = self.t[rows][:, None]
        mhat = self.m[rows] / (1 - b1 ** t)
        vhat = self.v[rows] / (1 - b2 ** t)
        self.param[rows] -= lr * mhat / (vhat.sqrt() + self.eps)


def _param_groups(modules, sched):
    grid, net = [], []
    for m in modules:
        for mod in m.modules():
            if isinstance(mod, GridEncoding):
                grid += list(mod.parameters())
        ids = {id(x) for x in grid}
        net += [x for x in m.parameters() if id(x) not in ids]
    groups = []
    if grid:
        groups.append({"params": grid, "lr": sched.lr_grid, "base_lr": sched.lr_grid})
    if net:
        groups.append({"params": net, "lr": sched.lr_network, "base_lr": sched.lr_network})
    return groups


def sparsity_weight(z_max: torch.Tensor, z: torch.Tensor, decay_per_m: float) -> torch.Tensor:
    """The paper's w_sp = exp(-w max(z_m - z_i, 0)) at sample depths z (metres): 1 on and
    behind the ray's background depth z_m, decaying in front of it (``decay_per_m`` per metre);
    1 where z_m is 0 (the ray never measured depth)."""
    return torch.where(z_max > 0, torch.exp(-decay_per_m * (z_max - z).clamp_min(0)), torch.ones_like(z))


SPARSITY_DEPTHS = ("support_plane", "all_frames")


def training_losses(scene: DecomposedScene, out: dict, batch: dict, p, phase: str, generator) -> dict:
    """The paper's loss terms for one batch (see the module docstring of ``reconstruct``)."""
    w = p.losses
    units = w.paper_units_per_metre
    n_rays = batch["rgb"].shape[0]
    losses = {"colour": (out["rgb"] - batch["rgb"]).abs().mean()}
    valid = batch["depth"] > 0
    losses["depth"] = ((out["depth"] - batch["depth"]).abs()[valid].mean() * units if valid.any()
                       else out["depth"].sum() * 0)
    eik = sparsity = curv = solid = out["rgb"].new_zeros(())
    if w.sparsity_depth not in SPARSITY_DEPTHS:
        raise ValueError(f"reconstruct.losses.sparsity_depth must be one of {SPARSITY_DEPTHS}, got {w.sparsity_depth!r}")
    if phase != "background":
        decay = w.sparsity_decay * units  # per metre
        # z_m stands for the background surface behind the ray. "all_frames": the paper's, the
        # largest depth over all frames (where an object never leaves a pixel, that is the
        # object's own far side); "support_plane": no nearer than where the ray meets the table
        z_key = "z_max" if w.sparsity_depth == "all_frames" else "z_support"
        for k, samples in enumerate(out["object_samples"]):
            if samples is None:
                continue
            ray_i, t, sigma, xo, samp_i, interval = samples
            z_m = batch[z_key][ray_i]
            w_sp = sparsity_weight(z_m, t, decay)
            if w.sparsity_visible_only:
                # in front of the background surface only what the ray can see counts: an
                # object's inside, occluded by its own front surface, is not "empty"
                seen = out["transmittance"][ray_i, samp_i].detach()
                w_sp = w_sp * torch.where((z_m > 0) & (t < z_m), seen, torch.ones_like(seen))
            if w.sparsity_behind_band_m > 0:
                # the unobserved underside of an object resting on the table lies just behind
                # z_m: nothing in the images holds it there, so the loss would lift it
                band = (z_m > 0) & (t >= z_m) & (t < z_m + w.sparsity_behind_band_m)
                w_sp = torch.where(band, torch.zeros_like(w_sp), w_sp)
            if w.sparsity_sample_spacing_m > 0:
                # a sum over samples grows with their density: each sample stands for its
                # interval, in units of the paper's uniform spacing, so the loss per unit
                # length is the paper's whatever the sampler
                w_sp = w_sp * interval / w.sparsity_sample_spacing_m
            sparsity = sparsity + (w_sp * (1 - torch.exp(-sigma / units))).sum() * (1024.0 / n_rays)
            obj = scene.objects[k]
            n = p.eikonal_points // 2
            pick = torch.randint(0, len(xo), (min(n, len(xo)),), generator=generator).to(xo.device)
            u = torch.rand(n, 3, generator=generator).to(xo.device)
            pts = torch.cat([xo[pick].detach(), obj.lo + u * (obj.hi - obj.lo)])
            h = obj.encoding.finest_voxel_m if isinstance(obj.encoding, GridEncoding) else 1e-3
            g, lap = obj.sdf_gradient_and_laplacian(pts, h, laplacian=w.curvature > 0)
            eik = eik + ((g.norm(dim=-1) - 1) ** 2).mean()
            if w.solid_core > 0 and scene.solid_cores is not None:
                solid = solid + solid_core_loss(obj, scene.solid_cores[k], pts[len(pts) - n:]) * units
            if lap is not None:
                curv = curv + lap.abs().mean() / units  # 1 / paper unit
    losses["eikonal"] = eik
    losses["curvature"] = curv
    losses["solid_core"] = solid
    losses["sparsity"] = sparsity
    losses["surface"] = (surface_loss(scene, batch, w.surface_truncation_m) * units
                         if w.surface > 0 and phase != "background" else eik.new_zeros(()))
    if phase == "joint" and scene.pose_twists.requires_grad and scene.pose_twists.shape[1] > 1:
        xi = scene.frame_twists()
        losses["pose_smoothness"] = (xi[:, 1:] - xi[:, :-1]).abs().sum(-1).mean()
    else:
        losses["pose_smoothness"] = out["rgb"].new_zeros(())
    losses["rest_pose_prior"] = (rest_pose_prior(scene, w.rest_rotation_prior, w.rest_translation_prior)
                                 if phase == "joint" and scene.pose_twists.requires_grad
                                 and (w.rest_rotation_prior > 0 or w.rest_translation_prior > 0)
                                 else out["rgb"].new_zeros(()))
    losses["total"] = (w.colour * losses["colour"] + w.depth * losses["depth"] + w.eikonal * losses["eikonal"]
                       + w.sparsity * losses["sparsity"] + w.pose_smoothness * losses["pose_smoothness"]
                       + w.surface * losses["surface"] + w.curvature * losses["curvature"]
                       + w.solid_core * losses["solid_core"] + losses["rest_pose_prior"])
    return losses


def rest_twists(twist_index: torch.Tensor) -> torch.Tensor:
    """(K, F) bool: the twists (``twist_index`` (K, F)) that later frames share, other than
    frame 0's: one per rest segment after an object's first, where it lies still."""
    K, F_ = twist_index.shape
    out = torch.zeros(K, F_, dtype=torch.bool, device=twist_index.device)
    frames = torch.arange(F_, device=twist_index.device).expand(K, F_)
    shared = twist_index != frames
    out.scatter_(1, torch.where(shared, twist_index, torch.zeros_like(twist_index)), shared)
    out[:, 0] = False
    return out


def rest_pose_prior(scene: DecomposedScene, rotation_weight: float, translation_weight: float) -> torch.Tensor:
    """Sum over the objects' rest twists (``rest_twists``) of their squared difference from
    frame 0's twist, rotation (rad^2) times ``rotation_weight`` plus translation (m^2) times
    ``translation_weight``: 0 where every rest keeps ``pose_init``'s pose relative to the
    first frame (to first order)."""
    rest = rest_twists(scene.twist_index)
    xi = scene.frame_twists()  # (K, F, 6): translation rho (m), rotation phi (rad)
    d = (xi - xi[:, :1])[rest]  # (N, 6)
    return translation_weight * (d[:, :3] ** 2).sum() + rotation_weight * (d[:, 3:] ** 2).sum()


def solid_core_loss(obj, core, points: torch.Tensor) -> torch.Tensor:
    """Mean over object-frame ``points`` (N, 3) m of max(d, 0) (m), counting only the points in
    the solid ``core`` (a space_carving.SolidCore): 0 when the SDF d is negative all over the
    core, growing with how much of the core, and how far, it leaves outside the surface."""
    inside = core.contains(points)
    if not bool(inside.any()):
        return points.new_zeros(())
    return obj.sdf(points[inside]).clamp_min(0).sum() / len(points)


def carve_solid_cores(data: TrainingData, T_init: np.ndarray, boxes: list, plane: tuple[np.ndarray, float], p,
                      progress) -> list:
    """Each object's solid core (stages.neural.space_carving) from the training depth and labels
    (object i = label i + 1) and its initial poses T_init (K, F, 4, 4); ``p`` SolidCoreParams."""
    from stages.geometry.camera import PinholeCamera
    from stages.neural.space_carving import carve_solid_core

    depth, labels = data.depth.numpy(), data.labels.numpy()
    camera = PinholeCamera(data.K, depth.shape[2], depth.shape[1])
    return [carve_solid_core(depth, labels == i + 1, camera, data.T_world_cam, T_init[i], lo, hi, plane,
                             voxel_m=p.voxel_m, free_margin_m=p.free_margin_m, min_free_views=p.min_free_views,
                             margin_m=p.margin_m)
            for i, (lo, hi) in enumerate(progress(boxes, desc="reconstruct: carve solid cores", unit="object"))]


def surface_loss(scene: DecomposedScene, batch: dict, truncation_m: float) -> torch.Tensor:
    """Mean truncated |SDF| (metres) of object k at the measured surface points of the batch's
    rays labelled k (valid depth only), mapped into k's frame by its pose at the ray's frame:
    min(|d(T_world_object^-1 x)|, truncation). Points outside the object's box and rays
    without depth do not count; 0 when no ray qualifies."""
    z, lab = batch["depth"], batch["labels"]
    total, count = z.new_zeros(()), 0
    for k, obj in enumerate(scene.objects):
        sel = ((lab == k + 1) & (z > 0)).nonzero()[:, 0]
        if len(sel) == 0:
            continue
        x = batch["origins"][sel] + batch["dirs"][sel] * z[sel, None]  # dirs: camera-z component 1
        T = scene.object_poses(batch["frames"][sel])[k]  # (n, 4, 4)
        xo = torch.einsum("nji,nj->ni", T[:, :3, :3], x - T[:, :3, 3])  # R^T (x - p)
        inside = ((xo >= obj.lo) & (xo <= obj.hi)).all(-1)
        if not bool(inside.any()):
            continue
        d = obj.sdf(xo[inside])
        total = total + d.abs().clamp_max(truncation_m).sum()
        count += int(inside.sum())
    return total / max(count, 1)


def train(scene: DecomposedScene, data: TrainingData, p, device, progress, log) -> dict:
    """The stage-wise optimisation. Returns the loss history {term: [per iteration]}."""
    from stages.neural.samplers import MODES

    if p.sampling not in ("foreground", "uniform"):
        raise ValueError(f"reconstruct.sampling must be 'foreground' or 'uniform', got {p.sampling!r} (modes: {MODES})")
    sched = p.schedule
    if sched.object_phase_frames not in ("all", "anchor"):
        raise ValueError(f"reconstruct.schedule.object_phase_frames must be 'all' or 'anchor', got {sched.object_phase_frames!r}")
    sampler = RaySampler(data.labels.numpy(), data.robot.numpy(), p.object_fraction, p.seed, p.frames_per_batch)
    object_sampler = sampler
    if sched.object_phase_frames == "anchor" and sched.object_iterations > 0:
        object_sampler = RaySampler(anchor_labels(data.labels, scene.twist_index.cpu()).numpy(), data.robot.numpy(),
                                    p.object_fraction, p.seed, p.frames_per_batch)
    gen = torch.Generator().manual_seed(p.seed)
    history: dict[str, list] = {k: [] for k in ("total", "colour", "depth", "eikonal", "curvature", "sparsity", "pose_smoothness", "rest_pose_prior", "surface", "solid_core", "phase")}
    phases = [("background", sched.background_iterations, "background"),
              ("objects", sched.object_iterations, "objects"),
              ("joint", sched.joint_iterations, p.sampling)]
    total = sum(n for _, n, _ in phases)
    for phase, n_iter, mode in phases:
        if n_iter <= 0:
            continue
        if phase == "background":
            trainable = [scene.background]
        elif phase == "objects":
            trainable = list(scene.objects)
        else:
            trainable = [scene.background, *scene.objects]
        for prm in scene.field_parameters():
            prm.requires_grad_(False)
        for m in trainable:
            for prm in m.parameters():
                prm.requires_grad_(True)
        groups = _param_groups(trainable, sched)
        poses_on = phase == "joint"
        scene.pose_twists.requires_grad_(poses_on)
        # fused: one kernel for all parameters (on this 2-core CPU 4.6 ms a step against 20.5 ms
        # for PyTorch's default per-tensor loop, on the default scene's 7 M grid values)
        opt = torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15 if device.type == "cuda" else 1e-12,
                               fused=device.type in ("cpu", "cuda"))
        # twist = (translation rho (m), rotation phi (rad)): Adam moves each component by about
        # its rate per step, so the rotation gets its own (a 1 mm step and a 1 mrad step move an
        # object's surface by very different amounts)
        pose_lr = torch.tensor([sched.lr_poses] * 3 + [sched.lr_pose_rotation] * 3, device=device)
        pose_opt = RowwiseAdam(scene.pose_twists, pose_lr) if poses_on else None
        share = sched.max_train_s * n_iter / total if sched.max_train_s > 0 else math.inf
        start = time.monotonic()
        bar = progress(range(n_iter), desc=f"reconstruct: {phase}", unit="it")
        for it in bar:
            # progress through the phase: by iterations, or by time under a wall-clock budget
            elapsed = time.monotonic() - start
            if elapsed >= share:
                log.info("phase %s: wall-clock share %.0f s used up after %d of %d iterations", phase, share, it, n_iter)
                break
            frac = max(it / max(n_iter - 1, 1), elapsed / share)
            if poses_on and frac >= 1 - sched.freeze_poses_last:
                scene.pose_twists.requires_grad_(False)
            decay = sched.lr_decay ** min(frac, 1.0)
            for g in opt.param_groups:
                g["lr"] = g["base_lr"] * decay
            rays = object_sampler if phase == "objects" else sampler
            f, v, u = rays.unravel(rays.draw(mode, p.rays_per_batch))
            batch = data.batch(f, v, u, device)
            out = scene.render(batch["origins"], batch["dirs"], batch["frames"], p.samples, depth_hint=batch["depth"],
                               generator=gen, with_objects=phase != "background")
            losses = training_losses(scene, out, batch, p, phase, gen)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            if poses_on and frac < sched.joint_pose_warmup:
                for prm in (x for obj in scene.objects for x in obj.parameters()):
                    prm.grad = None  # Adam leaves parameters without a gradient as they are
            opt.step()
            if pose_opt is not None and scene.pose_twists.requires_grad:
                if frac >= sched.freeze_poses_first:
                    pose_opt.step(pose_lr * decay)
                scene.pose_twists.grad = None
            for k in history:
                history[k].append(phase if k == "phase" else float(losses[k].detach()))
            if it % 50 == 0 and hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{history['total'][-1]:.4f}")
        bar.close()
        log.info("phase %s: %d iterations, last loss %.4f", phase, n_iter, history["total"][-1])
    for prm in scene.parameters():
        prm.requires_grad_(False)
    return history


# -- checkpoints ----------------------------------------------------------------------------

def save_scene(scene: DecomposedScene, out: Path, p, bg_box, object_boxes: dict, object_ids: list[int],
               kept: list[int], T_world_cam: np.ndarray) -> None:
    """``scene.safetensors`` (every tensor) and ``scene.json`` (what rebuilds the modules, the
    kept frames the pose parameters belong to, and the camera pose)."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in scene.state_dict().items()}
    save_file(state, str(out / "scene.safetensors"))
    meta = {"object_ids": object_ids, "background_box": bg_box,
            "object_boxes": {str(k): object_boxes[k] for k in object_ids},
            "frames": int(scene.T_init.shape[1]), "kept": list(map(int, kept)),
            "T_world_cam": np.asarray(T_world_cam).tolist(),
            "object_field": asdict(p.object_field), "background_field": asdict(p.background_field)}
    (out / "scene.json").write_text(json.dumps(meta, indent=1))


def load_scene(checkpoints: Path, device: str | torch.device = "cpu") -> tuple[DecomposedScene, dict]:
    """The trained scene from a ``reconstruct`` checkpoint folder, and its ``scene.json``."""
    from types import SimpleNamespace

    from safetensors.torch import load_file

    meta = json.loads((checkpoints / "scene.json").read_text())
    ids = meta["object_ids"]
    p = SimpleNamespace(object_field=SimpleNamespace(**meta["object_field"]),
                        background_field=SimpleNamespace(**meta["background_field"]))
    T0 = torch.eye(4).expand(len(ids), meta["frames"], 4, 4).clone()
    scene = build_scene(p, meta["background_box"], [meta["object_boxes"][str(k)] for k in ids], T0)
    state = load_file(str(checkpoints / "scene.safetensors"))
    if state["pose_free"].dim() == 2:  # a checkpoint from before per-object gauges: frame 0 held for all
        state["pose_free"] = state["pose_free"].expand(len(ids), -1, -1).clone()
        state["pose_mean_gauge"] = torch.zeros(len(ids), dtype=torch.bool)
    scene.load_state_dict(state)
    for prm in scene.parameters():
        prm.requires_grad_(False)
    return scene.to(device).eval(), meta


def refined_poses(scene: DecomposedScene, kept: list[int], n_frames: int) -> np.ndarray:
    """(K, n_frames, 4, 4) T_world_object for every recorded frame: a dropped frame (no object
    moved) takes the pose of the last kept frame before it."""
    from stages.tracking.pose_tracks import last_kept_index

    with torch.no_grad():
        T = scene.object_poses().cpu().double().numpy()
    return T[:, last_kept_index(kept, n_frames)]


# -- renderings -----------------------------------------------------------------------------

@torch.no_grad()
def render_rays_chunked(scene, origins, dirs, frames, counts, chunk=32768, depth_hint=None, **kw) -> dict:
    """``scene.render`` without gradients and without jitter, ``chunk`` rays at a time."""
    outs = []
    for s in range(0, len(dirs), chunk):
        hint = None if depth_hint is None else depth_hint[s:s + chunk]
        o = scene.render(origins[s:s + chunk], dirs[s:s + chunk], frames[s:s + chunk], counts, jitter=False,
                         depth_hint=hint, **kw)
        outs.append({k: v for k, v in o.items() if k in ("rgb", "depth", "opacity", "field_opacity") and v is not None})
    return {k: torch.cat([o[k] for o in outs], dim=-1 if k == "field_opacity" else 0) for k in outs[0]}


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
    cached, those of ``occupied_pixels`` (about a quarter of the boxes' rectangles on the
    default scene), else the rectangles of the projected boxes."""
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


def render_masks(scene, data: TrainingData, object_ids, p, device, out: Path, arm_depth_dir: Path, progress) -> None:
    """Rendered label PNGs (0 = none, id + 1 = object id) for every ``mask_frame_stride``-th kept frame."""
    import imageio.v3 as iio
    from stages.reconstruct import SampleCounts
    from stages.neural.fields import fixed_beta
    from stages.robot.arm_masks import load_arm_depth

    out.mkdir(parents=True, exist_ok=True)
    counts = SampleCounts(background=0, near_depth=0, object=p.mask_samples)
    lut = np.zeros(256, np.uint8)
    for k, oid in enumerate(object_ids):
        lut[k + 1] = oid + 1
    with fixed_beta(scene.objects, p.mask_beta_m):
        scene.update_occupancy()
        for i in progress(range(0, len(data.kept), max(1, p.mask_frame_stride)), desc="reconstruct: render masks", unit="frame"):
            t = data.kept[i]
            labels = render_object_masks(scene, data, i, counts, device, load_arm_depth(arm_depth_dir, t))
            iio.imwrite(out / f"{t:06d}.png", lut[labels])
    scene.clear_occupancy()


def write_previews(scene, data: TrainingData, p, device, out: Path, step: int = 2) -> None:
    """``frame_NNNNNN.png``: observed and rendered colour and depth for a few kept frames."""
    import imageio.v3 as iio
    from matplotlib import colormaps

    out.mkdir(parents=True, exist_ok=True)
    w, h = data.size
    vv, uu = np.mgrid[0:h:step, 0:w:step]
    shape = vv.shape
    vv, uu = vv.reshape(-1), uu.reshape(-1)
    if p.preview_frames <= 0:
        return
    picks = np.linspace(0, len(data.kept) - 1, p.preview_frames).round().astype(int)
    cmap = colormaps["turbo"]
    scene.update_occupancy()
    for i in sorted(set(picks.tolist())):
        dirs = data.dirs[vv, uu].to(device)
        depth_obs = data.depth[i][vv, uu]
        o = render_rays_chunked(scene, data.origin.to(device).expand(len(dirs), 3), dirs,
                                torch.full((len(dirs),), i, dtype=torch.long, device=device), p.samples,
                                depth_hint=depth_obs.to(device), chunk=16384)
        rgb = (o["rgb"].clamp(0, 1).cpu().numpy().reshape(*shape, 3) * 255).astype(np.uint8)
        obs = data.rgb[i][vv, uu].numpy().reshape(*shape, 3)
        lo, hi = np.percentile(data.z_max.numpy()[data.z_max.numpy() > 0], [1, 99])

        def colour(d):
            img = (cmap(np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1))[..., :3] * 255).astype(np.uint8)
            img[d <= 0] = 0
            return img

        d_obs = colour(depth_obs.numpy().reshape(shape))
        d_ren = colour(o["depth"].cpu().numpy().reshape(shape))
        grid = np.concatenate([np.concatenate([obs, rgb], 1), np.concatenate([d_obs, d_ren], 1)], 0)
        iio.imwrite(out / f"frame_{data.kept[i]:06d}.png", grid)
    scene.clear_occupancy()


def plot_losses(history: dict, path: Path) -> None:
    """Loss curves per term (log scale) with the phases shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    x = np.arange(len(history["total"]))
    for k in (k for k in history if k != "phase"):  # the loss terms, in the order train records them
        y = np.asarray(history[k], dtype=float)
        if (y > 0).any():
            win = max(1, len(y) // 100)
            ys = np.convolve(y, np.ones(win) / win, mode="same")
            ax.plot(x, np.maximum(ys, 1e-8), label=k, lw=1)
    phases = history["phase"]
    start = 0
    for j in range(1, len(phases) + 1):
        if j == len(phases) or phases[j] != phases[start]:
            ax.axvspan(start, j, alpha=0.08, color={"background": "C0", "objects": "C1", "joint": "C2"}[phases[start]])
            ax.text((start + j) / 2, 1.0, phases[start], transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=8)
            start = j
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

