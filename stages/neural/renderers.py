"""Volume rendering of several density fields along the same rays (paper Sec. III-B).

Densities at a sample are summed over the fields, sigma_bar = sigma_b + sum_k sigma_k; the
opacity alpha = 1 - exp(-sigma_bar delta) is shared among the fields in proportion to their
densities, alpha_k = sigma_k / sigma_bar alpha, and the colour is sum_i T_i sum_k alpha_k c_k.

Rays are ``origins + t * dirs`` with ``dirs`` scaled so that t is the camera z-depth (metres);
``dir_norms`` converts steps in t to metres. ``render_rays_chunked`` renders a trained scene's
rays in chunks, without gradients.
"""

from __future__ import annotations

import torch


def ray_box_intersection(origins: torch.Tensor, dirs: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                         t_min: float = 1e-3):
    """Slab test of rays (R, 3) against the box [lo, hi]: (t_near (R,), t_far (R,), hit (R,) bool)."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0, t1 = (lo - origins) * inv, (hi - origins) * inv
    t_near = torch.minimum(t0, t1).amax(-1).clamp_min(t_min)
    t_far = torch.maximum(t0, t1).amin(-1)
    return t_near, t_far, t_far > t_near


def stratified_samples(t_near: torch.Tensor, t_far: torch.Tensor, count: int, generator: torch.Generator | None,
                       jitter: bool = True) -> torch.Tensor:
    """(R, count) sample depths in [t_near, t_far], one per equal bin (random within it when
    ``jitter``, bin centres otherwise)."""
    bins = torch.arange(count, dtype=t_near.dtype, device=t_near.device)
    if jitter:
        u = torch.rand(t_near.shape[0], count, generator=generator, dtype=t_near.dtype).to(t_near.device)
    else:
        u = torch.full((t_near.shape[0], count), 0.5, dtype=t_near.dtype, device=t_near.device)
    frac = (bins + u) / count
    return t_near[:, None] + (t_far - t_near)[:, None] * frac


def composite(t: torch.Tensor, dir_norms: torch.Tensor, sigmas: torch.Tensor, colours: torch.Tensor | None,
              last_delta_m: float = 1e-3) -> dict:
    """Render fields sampled at sorted depths ``t`` (R, S).

    sigmas: (F, R, S) densities (1/m) of F fields; colours: (F, R, S, 3), or None (then rgb
    is None). Returns rgb (R, 3), depth (R,) (the expected t), opacity (R,), field_opacity (F, R),
    weights (R, S) (T_i alpha_i), transmittance (R, S) (T_i: the share of the ray reaching
    sample i)."""
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], last_delta_m)], -1) * dir_norms[:, None]
    sigma_bar = sigmas.sum(0)
    alpha = 1 - torch.exp(-sigma_bar * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1] + 1e-10], -1), -1)
    weights = trans * alpha
    share = sigmas / sigma_bar.clamp_min(1e-10)  # sigma_k / sigma_bar
    field_weights = weights[None] * share  # (F, R, S)
    rgb = None if colours is None else (field_weights[..., None] * colours).sum((0, 2))
    return {"rgb": rgb, "depth": (weights * t).sum(-1), "opacity": weights.sum(-1),
            "field_opacity": field_weights.sum(-1), "weights": weights, "transmittance": trans}


@torch.no_grad()
def render_rays_chunked(scene, origins, dirs, frames, counts, chunk=32768, depth_hint=None, **kw) -> dict:
    """``scene.render`` of rays (origins, dirs (R, 3), frames (R,)) without gradients and without
    jitter, ``chunk`` rays at a time; ``depth_hint`` (R,) metres or None. Returns rgb (R, 3),
    depth (R,), opacity (R,) and field_opacity (fields, R), those the render gave."""
    outs = []
    for s in range(0, len(dirs), chunk):
        hint = None if depth_hint is None else depth_hint[s:s + chunk]
        o = scene.render(origins[s:s + chunk], dirs[s:s + chunk], frames[s:s + chunk], counts, jitter=False,
                         depth_hint=hint, **kw)
        outs.append({k: v for k, v in o.items() if k in ("rgb", "depth", "opacity", "field_opacity") and v is not None})
    return {k: torch.cat([o[k] for o in outs], dim=-1 if k == "field_opacity" else 0) for k in outs[0]}
