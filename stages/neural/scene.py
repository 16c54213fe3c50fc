"""The scene of the reconstruction: background field, object VolSDFs and per-frame object poses.

Object k's pose in frame f is T_world_object = T_init(f) exp(xi) with the twist xi (the
correction, in the object frame) a parameter; frame 0's twist is held at zero, so the first
frame defines the object frame, or, for an object marked in ``mean_gauge``, the mean of its
twists over the frames is (its frames' poses on average define it). Frames may share a twist
(``twist_index``): a frame in which the object does not move uses the twist of the frame
before it. A world point x is seen by object k at
x_o = T_world_object^-1 x (the paper's x_o = (xi_t^k)^-1 x).
"""

from __future__ import annotations

import torch
from torch import nn

from stages.neural.fields import BackgroundField, ObjectSDF
from stages.neural.se3 import se3_exp
from stages.neural.renderers import composite, ray_box_intersection, stratified_samples


class DecomposedScene(nn.Module):
    def __init__(self, background: BackgroundField, objects: list[ObjectSDF], T_init: torch.Tensor,
                 twist_index: torch.Tensor | None = None, mean_gauge: torch.Tensor | None = None):
        """``T_init``: (K, F, 4, 4) initial T_world_object of K objects in F frames;
        ``twist_index``: (K, F) which frame's twist each frame uses (default: its own);
        ``mean_gauge``: (K,) bool, the objects whose twists are centred (their mean over the F
        frames held at zero) instead of frame 0's held at zero (default: none)."""
        super().__init__()
        K, F = T_init.shape[:2]
        self.background = background
        self.objects = nn.ModuleList(objects)
        self.register_buffer("T_init", T_init.float())
        self.pose_twists = nn.Parameter(torch.zeros(K, F, 6))
        if mean_gauge is None:
            mean_gauge = torch.zeros(K, dtype=torch.bool)
        self.register_buffer("pose_mean_gauge", mean_gauge.bool().clone())
        self.register_buffer("pose_free", torch.ones(K, F, 1))
        self.pose_free[~self.pose_mean_gauge, 0] = 0.0
        if twist_index is None:
            twist_index = torch.arange(F).expand(K, F)
        self.register_buffer("twist_index", twist_index.long().clone())
        self.occupancy: list[torch.Tensor] | None = None  # set by update_occupancy
        self.solid_cores: list | None = None  # per object a space_carving.SolidCore, or None

    def frame_twists(self) -> torch.Tensor:
        """(K, F, 6) the twist each frame uses. A centred object's mean is subtracted as a
        constant (detached), so a loss on one frame's pose moves that frame's twist only."""
        xi = self.pose_twists * self.pose_free
        xi = torch.gather(xi, 1, self.twist_index[..., None].expand(-1, -1, 6))
        centred = xi - xi.mean(1, keepdim=True).detach()
        return torch.where(self.pose_mean_gauge[:, None, None], centred, xi)

    def field_parameters(self):
        return [p for n, p in self.named_parameters() if n != "pose_twists"]

    def object_poses(self, frames: torch.Tensor | None = None) -> torch.Tensor:
        """(K, R, 4, 4) T_world_object at ``frames`` (R,) (all frames when None)."""
        T = self.T_init @ se3_exp(self.frame_twists())
        return T if frames is None else T[:, frames]

    def object_frame_rays(self, origins: torch.Tensor, dirs: torch.Tensor, frames: torch.Tensor):
        """World rays (R, 3) each of ``frames`` (R,) in every object's frame: (origins, dirs),
        (K, R, 3) each."""
        T = self.object_poses(frames)  # (K, R, 4, 4)
        R_wo, p_wo = T[..., :3, :3], T[..., :3, 3]
        o_obj = torch.einsum("krji,krj->kri", R_wo, origins[None] - p_wo)  # R^T (o - p)
        d_obj = torch.einsum("krji,krj->kri", R_wo, dirs[None].expand_as(o_obj))
        return o_obj, d_obj

    def box_hits(self, origins: torch.Tensor, dirs: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """(K, R) bool: which object boxes each world ray (R, 3) of ``frames`` (R,) meets."""
        o_obj, d_obj = self.object_frame_rays(origins, dirs, frames)
        return torch.stack([ray_box_intersection(o_obj[k], d_obj[k], obj.lo, obj.hi)[2]
                            for k, obj in enumerate(self.objects)])

    @torch.no_grad()
    def update_occupancy(self, resolution: int = 48, band_m: float | None = None) -> None:
        """Cache, per object, a (resolution^3) grid over its box of where its SDF is within the
        surface band (1), inside beyond it (2) or outside beyond it (0). ``render`` then
        evaluates the network only at band samples: outside ones get no density, inside ones
        the interior density 1/beta (space skipping for rendering)."""
        self.occupancy = []
        for obj in self.objects:
            lo, hi = obj.lo, obj.hi
            axes = [torch.linspace(float(lo[i]), float(hi[i]), resolution, device=lo.device) for i in range(3)]
            pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            d = torch.cat([obj.sdf(c) for c in pts.split(65536)]).reshape(resolution, resolution, resolution)
            cell = float(((hi - lo) / (resolution - 1)).max())
            band = band_m if band_m is not None else 2 * cell + 4 * float(obj.beta())
            occ = torch.zeros_like(d, dtype=torch.uint8)
            occ[d.abs() <= band] = 1
            occ[d < -band] = 2
            self.occupancy.append(occ)

    def clear_occupancy(self) -> None:
        self.occupancy = None

    def _occupancy_at(self, k: int, xo: torch.Tensor) -> torch.Tensor:
        occ = self.occupancy[k]
        obj = self.objects[k]
        r = occ.shape[0]
        idx = ((xo - obj.lo) / (obj.hi - obj.lo) * (r - 1)).round().long().clamp(0, r - 1)
        # one flat index: a gather with three index tensors costs several times as much
        return occ.view(-1)[(idx[:, 0] * r + idx[:, 1]) * r + idx[:, 2]]

    def render(self, origins: torch.Tensor, dirs: torch.Tensor, frames: torch.Tensor, counts,
               depth_hint: torch.Tensor | None = None, generator: torch.Generator | None = None,
               jitter: bool = True, with_background: bool = True, with_objects: bool = True,
               with_colour: bool = True) -> dict:
        """Render rays (origins, dirs: (R, 3) world, dirs with camera-z component 1) of frames (R,).
        ``counts`` (a ``stages.neural.params.SampleCounts``) sets the samples per ray; ``depth_hint``
        (R,) metres (0 or non-finite = none) centres the near-depth samples. ``with_colour``
        False: densities only, no radiance is evaluated and ``rgb`` is None (masks and depth
        need no colour, and the (fields, rays, samples, 3) colours are most of the work).

        Returns composite()'s dict plus ``t`` (R, S), the sorted sample depths, and, per object,
        the samples inside its box (for the sparsity and Eikonal losses): ``object_samples`` =
        [(ray index (M,), t (M,), density (M,), object-frame points (M, 3), sample index (M,),
        interval (M,))] or None, the interval being the ray length (m) from the sample to the
        next one or to where the ray leaves the object's box, whichever is nearer."""
        R = origins.shape[0]
        norms = dirs.norm(dim=-1)
        t, spans, o_obj, d_obj = self._sample_depths(origins, dirs, frames, counts, depth_hint, generator, jitter,
                                                      with_objects)
        S = t.shape[1]
        n_fields = 1 + len(self.objects)
        sigmas = torch.zeros(n_fields, R, S, device=t.device)
        colours = torch.zeros(n_fields, R, S, 3, device=t.device) if with_colour else None
        if with_background:
            self._background_densities(origins, dirs, t, sigmas, colours)
        object_samples = []
        for k, span in enumerate(spans):
            if span is None:
                object_samples.append(None)
                continue
            object_samples.append(self._object_densities(k, span, o_obj[k], d_obj[k], t, norms, sigmas, colours))
        out = composite(t, norms, sigmas, colours)
        out["object_samples"] = object_samples
        out["t"] = t
        return out

    def _sample_depths(self, origins, dirs, frames, counts, depth_hint, generator, jitter, with_objects):
        """The rays' sorted sample depths t (R, S): stratified over the background box, around
        ``depth_hint`` and over each object's box (in its frame at the ray's frame; a ray that
        misses a box gets that box's samples at the background's far end). Also returns, per
        object, (t_near, t_far, hit) (R,) each of its box, or None where no ray meets it (one
        per object when ``with_objects``, else none), and the rays in every object's frame
        (origins, dirs) (K, R, 3) each."""
        bg = self.background
        tn_b, tf_b, hit_b = ray_box_intersection(origins, dirs, bg.lo, bg.hi)
        tf_b = torch.where(hit_b, tf_b, tn_b + 1e-3)
        sets = [stratified_samples(tn_b, tf_b, counts.background, generator, jitter)]
        if depth_hint is not None and counts.near_depth > 0:
            valid = torch.isfinite(depth_hint) & (depth_hint > 0)
            centre = torch.where(valid, depth_hint, tf_b)
            near = stratified_samples(centre - counts.near_depth_m, centre + counts.near_depth_m,
                                      counts.near_depth, generator, jitter)
            sets.append(torch.where(valid[:, None], near, tf_b[:, None]).clamp(tn_b[:, None], tf_b[:, None]))
        active = list(self.objects) if with_objects else []
        o_obj, d_obj = self.object_frame_rays(origins, dirs, frames)
        spans = []
        for k, obj in enumerate(active):
            tn, tf, hit = ray_box_intersection(o_obj[k], d_obj[k], obj.lo, obj.hi)
            if not bool(hit.any()):  # no ray of this batch meets the object: no samples for it
                spans.append(None)
                continue
            spans.append((tn, tf, hit))
            tk = stratified_samples(tn, torch.where(hit, tf, tn + 1e-3), counts.object, generator, jitter)
            sets.append(torch.where(hit[:, None], tk, tf_b[:, None]))
        t, _ = torch.sort(torch.cat(sets, -1), -1)
        return t, spans, o_obj, d_obj

    def _background_densities(self, origins, dirs, t, sigmas, colours) -> None:
        """Write the background's densities (and colours, unless ``colours`` is None) at the
        samples ``t`` (R, S) into ``sigmas[0]`` (R, S) and ``colours[0]`` (R, S, 3)."""
        bg = self.background
        x = (origins[:, None] + t[..., None] * dirs[:, None]).reshape(-1, 3)
        # a sample at the depth of the next one has a zero-length interval: whatever its
        # density, its opacity is exactly 0 and no gradient reaches it. A ray that misses an
        # object's box has all of that box's samples at the background's far end (often half
        # of a training batch's samples), so they are skipped
        spaced = torch.cat([t[:, 1:] > t[:, :-1], torch.ones_like(t[:, :1], dtype=torch.bool)], -1)
        inside = bg.inside(x) & spaced.reshape(-1)
        idx = inside.nonzero()[:, 0]
        if len(idx):
            s_b, c_b = bg(x[idx])
            sigmas[0].view(-1)[idx] = s_b
            if colours is not None:
                colours[0].view(-1, 3)[idx] = c_b

    def _object_densities(self, k, span, o_obj, d_obj, t, norms, sigmas, colours):
        """Write object k's densities (and colours) at its samples into ``sigmas[k + 1]`` and
        ``colours[k + 1]``; ``span`` = its box's (t_near, t_far, hit) (R,) each, ``o_obj``,
        ``d_obj`` (R, 3) the rays in its frame. Returns its samples' (ray index, t, density,
        object-frame point, sample index, interval) (see ``render``), or None if none."""
        obj = self.objects[k]
        S = t.shape[1]
        tn, tf, hit = span
        inside = hit[:, None] & (t >= tn[:, None]) & (t <= tf[:, None])
        # the samples are addressed by their flat index ray * S + sample: gathers and
        # scatters with one index tensor cost a fraction of those with two
        flat = inside.view(-1).nonzero()[:, 0]
        if len(flat) == 0:
            return None
        t_i = t.view(-1)[flat]
        ray_i = torch.div(flat, S, rounding_mode="floor")
        xo = o_obj[ray_i] + t_i[:, None] * d_obj[ray_i]
        if self.occupancy is not None:
            state = self._occupancy_at(k, xo)
            interior = state == 2
            sigmas[k + 1].view(-1)[flat[interior]] = 1.0 / obj.beta()
            band = (state == 1).nonzero()[:, 0]
            flat, ray_i, t_i, xo = flat[band], ray_i[band], t_i[band], xo[band]
            if len(flat) == 0:
                return None
        samp_i = flat - ray_i * S
        if colours is not None:
            d_k = d_obj[ray_i]
            _, s_k, c_k = obj(xo, d_k / d_k.norm(dim=-1, keepdim=True))
            colours[k + 1].view(-1, 3)[flat] = c_k
        else:
            s_k = obj.density(xo)
        sigmas[k + 1].view(-1)[flat] = s_k
        t_next = torch.cat([t[:, 1:], t[:, -1:]], -1).view(-1)[flat]
        interval = (torch.minimum(t_next, tf[ray_i]) - t_i).clamp_min(0) * norms[ray_i]
        return ray_i, t_i, s_k, xo, samp_i, interval


def build_scene(p, bg_box, object_boxes, T_init: torch.Tensor, twist_index: torch.Tensor | None = None,
                mean_gauge: torch.Tensor | None = None) -> DecomposedScene:
    """A new scene of the fields ``p.background_field`` over the world box ``bg_box`` (lo, hi
    (3,) metres) and ``p.object_field`` over each object's box ``object_boxes`` [(lo, hi)] in
    its own frame; T_init (K, F, 4, 4), ``twist_index`` and ``mean_gauge`` as DecomposedScene's."""
    background = BackgroundField(bg_box[0], bg_box[1], p.background_field)
    objects = [ObjectSDF(lo, hi, p.object_field) for lo, hi in object_boxes]
    return DecomposedScene(background, objects, T_init, twist_index, mean_gauge)


def pose_gauges(twist_index: torch.Tensor, min_share: float) -> torch.Tensor:
    """(K,) bool: the objects whose frame-0 twist is shared by fewer than ``min_share`` of the
    F frames (``twist_index`` (K, F)). Holding frame 0's pose pins the shape to those frames'
    data only; when they are few (an object pushed from early on), the other frames pull the
    shape off them and every later pose inherits the offset, so such an object is centred on
    the mean of its twists instead (DecomposedScene)."""
    return (twist_index == 0).float().mean(1) < min_share
