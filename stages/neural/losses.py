"""The reconstruction's loss terms (paper Sec. III-B): L1 colour and depth, Eikonal and the
depth-weighted sparsity loss, plus those not in the paper (curvature, surface, solid core,
pose smoothness, the rest-pose prior). Their weights: ``stages.neural.params.LossWeights``.

Units: metres inside; the depth, surface and solid-core terms are reported in the paper's
units (``paper_units_per_metre``).
"""

from __future__ import annotations

import torch

from stages.neural.fields import GridEncoding
from stages.neural.scene import DecomposedScene


def sparsity_weight(z_max: torch.Tensor, z: torch.Tensor, decay_per_m: float) -> torch.Tensor:
    """The paper's w_sp = exp(-w max(z_m - z_i, 0)) at sample depths z (metres): 1 on and
    behind the ray's background depth z_m, decaying in front of it (``decay_per_m`` per metre);
    1 where z_m is 0 (the ray never measured depth)."""
    return torch.where(z_max > 0, torch.exp(-decay_per_m * (z_max - z).clamp_min(0)), torch.ones_like(z))


SPARSITY_DEPTHS = ("support_plane", "all_frames")


def training_losses(scene: DecomposedScene, out: dict, batch: dict, p, phase: str, generator) -> dict:
    """The loss terms of one batch of R rays and their weighted sum ``total`` (0-d tensors).

    ``out``: ``scene.render``'s output for the batch; ``batch``: the rays' data
    (``TrainingData.batch``); ``p``: ``ReconstructParams`` (its ``losses`` weights);
    ``phase``: "background", "objects" or "joint" (the object terms count outside the
    background phase, the pose terms in the joint phase while the poses train); ``generator``
    draws the Eikonal points. Colour: L1 of RGB in [0, 1]; depth, surface and solid core in
    paper units; curvature in 1 / paper unit; the pose terms in rad^2 and m^2."""
    w = p.losses
    units = w.paper_units_per_metre
    n_rays = batch["rgb"].shape[0]
    losses = {"colour": (out["rgb"] - batch["rgb"]).abs().mean()}
    valid = batch["depth"] > 0
    losses["depth"] = ((out["depth"] - batch["depth"]).abs()[valid].mean() * units if valid.any()
                       else out["depth"].sum() * 0)
    eik = sparsity = curv = solid = out["rgb"].new_zeros(())
    if w.sparsity_depth not in SPARSITY_DEPTHS:
        raise ValueError(f"reconstruct.losses.sparsity_depth must be one of {SPARSITY_DEPTHS}, "
                         f"got {w.sparsity_depth!r}")
    if phase != "background":
        # z_m stands for the background surface behind the ray. "all_frames": the paper's, the
        # largest depth over all frames (where an object never leaves a pixel, that is the
        # object's own far side); "support_plane": no nearer than where the ray meets the table
        z_key = "z_max" if w.sparsity_depth == "all_frames" else "z_support"
        for k, samples in enumerate(out["object_samples"]):
            if samples is None:
                continue
            sparsity = sparsity + sparsity_loss(samples, batch[z_key], out["transmittance"], w, n_rays)
            eik_k, curv_k, solid_k = eikonal_terms(scene, k, samples[3], p, generator)
            eik = eik + eik_k
            if solid_k is not None:
                solid = solid + solid_k
            if curv_k is not None:
                curv = curv + curv_k
    losses["eikonal"] = eik
    losses["curvature"] = curv
    losses["solid_core"] = solid
    losses["sparsity"] = sparsity
    losses["surface"] = (surface_loss(scene, batch, w.surface_truncation_m) * units
                         if w.surface > 0 and phase != "background" else eik.new_zeros(()))
    losses["pose_smoothness"], losses["rest_pose_prior"] = pose_terms(scene, w, phase, out["rgb"].new_zeros(()))
    losses["total"] = (w.colour * losses["colour"] + w.depth * losses["depth"] + w.eikonal * losses["eikonal"]
                       + w.sparsity * losses["sparsity"] + w.pose_smoothness * losses["pose_smoothness"]
                       + w.surface * losses["surface"] + w.curvature * losses["curvature"]
                       + w.solid_core * losses["solid_core"] + losses["rest_pose_prior"])
    return losses


def sparsity_loss(samples: tuple, z_m_rays: torch.Tensor, transmittance: torch.Tensor, w, n_rays: int) -> torch.Tensor:
    """One object's sparsity term: sum over its samples (``render``'s ``object_samples`` entry)
    of w_sp (1 - exp(-sigma / paper unit)), scaled to a batch of 1024 rays. ``z_m_rays`` (R,)
    metres: each ray's background depth z_m; ``transmittance`` (R, S) the rays'; ``w``:
    ``LossWeights``."""
    units = w.paper_units_per_metre
    ray_i, t, sigma, xo, samp_i, interval = samples
    z_m = z_m_rays[ray_i]
    w_sp = sparsity_weight(z_m, t, w.sparsity_decay * units)  # the decay per metre
    if w.sparsity_visible_only:
        # in front of the background surface only what the ray can see counts: an
        # object's inside, occluded by its own front surface, is not "empty"
        seen = transmittance[ray_i, samp_i].detach()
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
    return (w_sp * (1 - torch.exp(-sigma / units))).sum() * (1024.0 / n_rays)


def eikonal_terms(scene: DecomposedScene, k: int, xo: torch.Tensor, p, generator):
    """Object k's terms at its Eikonal points: ``p.eikonal_points`` / 2 drawn among its ray
    samples ``xo`` (M, 3) (object frame, metres) and as many uniform in its box. Returns the
    Eikonal term, the curvature term (1 / paper unit; None unless ``losses.curvature`` > 0)
    and the solid-core term (paper units; None without a weight or carved cores)."""
    w = p.losses
    units = w.paper_units_per_metre
    obj = scene.objects[k]
    n = p.eikonal_points // 2
    pick = torch.randint(0, len(xo), (min(n, len(xo)),), generator=generator).to(xo.device)
    u = torch.rand(n, 3, generator=generator).to(xo.device)
    pts = torch.cat([xo[pick].detach(), obj.lo + u * (obj.hi - obj.lo)])
    h = obj.encoding.finest_voxel_m if isinstance(obj.encoding, GridEncoding) else 1e-3
    g, lap = obj.sdf_gradient_and_laplacian(pts, h, laplacian=w.curvature > 0)
    eik = ((g.norm(dim=-1) - 1) ** 2).mean()
    solid = None
    if w.solid_core > 0 and scene.solid_cores is not None:
        solid = solid_core_loss(obj, scene.solid_cores[k], pts[len(pts) - n:]) * units
    curv = None if lap is None else lap.abs().mean() / units  # 1 / paper unit
    return eik, curv, solid


def pose_terms(scene: DecomposedScene, w, phase: str, zero: torch.Tensor):
    """The pose smoothness (L1 between consecutive frames' twists) and the rest-pose prior,
    each ``zero`` outside the joint phase, while the poses are frozen, or without a weight."""
    training = phase == "joint" and scene.pose_twists.requires_grad
    if training and scene.pose_twists.shape[1] > 1:
        xi = scene.frame_twists()
        smoothness = (xi[:, 1:] - xi[:, :-1]).abs().sum(-1).mean()
    else:
        smoothness = zero
    prior = (rest_pose_prior(scene, w.rest_rotation_prior, w.rest_translation_prior)
             if training and (w.rest_rotation_prior > 0 or w.rest_translation_prior > 0) else zero)
    return smoothness, prior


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
