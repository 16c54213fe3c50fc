"""The stage-wise optimisation of the decomposed scene (paper Sec. III-B): the background
alone, the objects alone, then everything jointly with the poses. Adam on the fields (grid
features and networks at their own rates), a row-wise Adam on the pose twists, and the
objects' solid cores that the solid-core loss needs.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from stages.neural.data import TrainingData
from stages.neural.fields import GridEncoding
from stages.neural.labels import anchor_labels
from stages.neural.losses import training_losses
from stages.neural.samplers import MODES, RaySampler
from stages.neural.scene import DecomposedScene


def pick_device(name: str) -> torch.device:
    """The torch device for ``ReconstructParams.device``: "auto" (CUDA when torch sees one,
    else the CPU), "cpu" or "cuda" (an error when there is none)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("reconstruct.device is 'cuda' but torch sees no CUDA device")
    return torch.device(name)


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


def _param_groups(modules, sched) -> list[dict]:
    """Adam's parameter groups of ``modules``: the grid features at ``sched.lr_grid``, the rest
    (networks, beta) at ``sched.lr_network``; ``base_lr`` is each group's undecayed rate."""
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


# the loss terms the history records, in this order (losses.json, the loss plot), then "phase"
HISTORY_KEYS = ("total", "colour", "depth", "eikonal", "curvature", "sparsity", "pose_smoothness", "rest_pose_prior",
                "surface", "solid_core", "phase")


def train(scene: DecomposedScene, data: TrainingData, p, device, progress, log) -> dict:
    """The stage-wise optimisation of ``scene`` on ``data`` with ``p`` (``ReconstructParams``):
    the background, the objects, then both with the poses, each phase ``p.schedule``'s number
    of iterations. ``progress`` wraps each phase's iterations (tqdm-like), ``log`` a
    ``logging.Logger``. Every parameter is left frozen. Returns the loss history {term: [per
    iteration]} (``HISTORY_KEYS``; "phase": each iteration's phase)."""
    if p.sampling not in ("foreground", "uniform"):
        raise ValueError(f"reconstruct.sampling must be 'foreground' or 'uniform', got {p.sampling!r} (modes: {MODES})")
    sched = p.schedule
    if sched.object_phase_frames not in ("all", "anchor"):
        raise ValueError("reconstruct.schedule.object_phase_frames must be 'all' or 'anchor', "
                         f"got {sched.object_phase_frames!r}")
    sampler = RaySampler(data.labels.numpy(), data.robot.numpy(), p.object_fraction, p.seed, p.frames_per_batch)
    object_sampler = sampler
    if sched.object_phase_frames == "anchor" and sched.object_iterations > 0:
        object_sampler = RaySampler(anchor_labels(data.labels, scene.twist_index.cpu()).numpy(), data.robot.numpy(),
                                    p.object_fraction, p.seed, p.frames_per_batch)
    gen = torch.Generator().manual_seed(p.seed)
    history: dict[str, list] = {k: [] for k in HISTORY_KEYS}
    phases = [("background", sched.background_iterations, "background"),
              ("objects", sched.object_iterations, "objects"),
              ("joint", sched.joint_iterations, p.sampling)]
    total = sum(n for _, n, _ in phases)
    for phase, n_iter, mode in phases:
        if n_iter <= 0:
            continue
        budget_s = sched.max_train_s * n_iter / total if sched.max_train_s > 0 else math.inf
        rays = object_sampler if phase == "objects" else sampler
        _train_phase(scene, data, p, device, phase, n_iter, rays, mode, budget_s, gen, history, progress, log)
    for prm in scene.parameters():
        prm.requires_grad_(False)
    return history


def _phase_optimisers(scene: DecomposedScene, phase: str, sched, device):
    """Make the phase's modules trainable (and the poses in the joint phase) and return Adam on
    their parameters, the row-wise Adam on the pose twists (None outside the joint phase) and
    the twists' rates (6,) (translation m, rotation rad per step)."""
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
    # fused: one kernel for all parameters, several times faster than PyTorch's default
    # per-tensor loop over millions of grid values
    opt = torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15 if device.type == "cuda" else 1e-12,
                           fused=device.type in ("cpu", "cuda"))
    # twist = (translation rho (m), rotation phi (rad)): Adam moves each component by about
    # its rate per step, so the rotation gets its own (a 1 mm step and a 1 mrad step move an
    # object's surface by very different amounts)
    pose_lr = torch.tensor([sched.lr_poses] * 3 + [sched.lr_pose_rotation] * 3, device=device)
    pose_opt = RowwiseAdam(scene.pose_twists, pose_lr) if poses_on else None
    return opt, pose_opt, pose_lr


def _train_phase(scene: DecomposedScene, data: TrainingData, p, device, phase: str, n_iter: int, rays: RaySampler,
                 mode: str, budget_s: float, gen: torch.Generator, history: dict, progress, log) -> None:
    """``n_iter`` iterations of ``phase`` on batches that ``rays`` draws by ``mode``, or fewer
    when the wall-clock ``budget_s`` (seconds, inf = none) runs out; appends to ``history``."""
    sched = p.schedule
    opt, pose_opt, pose_lr = _phase_optimisers(scene, phase, sched, device)
    poses_on = phase == "joint"
    start = time.monotonic()
    bar = progress(range(n_iter), desc=f"reconstruct: {phase}", unit="it")
    for it in bar:
        # progress through the phase: by iterations, or by time under a wall-clock budget
        elapsed = time.monotonic() - start
        if elapsed >= budget_s:
            log.info("phase %s: wall-clock share %.0f s used up after %d of %d iterations", phase, budget_s, it, n_iter)
            break
        frac = max(it / max(n_iter - 1, 1), elapsed / budget_s)
        if poses_on and frac >= 1 - sched.freeze_poses_last:
            scene.pose_twists.requires_grad_(False)
        decay = sched.lr_decay ** min(frac, 1.0)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * decay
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
