"""The decomposed scene: a background radiance field and one VolSDF per object (paper Sec. III-B).

Two encodings of a point, selectable per field:
- ``grid``: multi-resolution dense feature grids over the field's box, trilinearly
  interpolated (DVGO / instant-NGP style, without hashing: the boxes are small), with a tiny
  MLP head. Fast on a CPU.
- ``frequency``: the positional encoding of NeRF / VolSDF with a deep MLP, the paper's model.

Every field lives in an axis-aligned box (metres): the background in the world frame, each
object in its own frame. Outside its box an object has no density.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import torch
from torch import nn
from torch.nn import functional as F


def laplace_cdf(s: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """Psi_beta(s): CDF of the zero-mean Laplace distribution with scale ``beta``."""
    e = 0.5 * torch.exp(-s.abs() / beta)
    return torch.where(s <= 0, e, 1 - e)


def volsdf_density(sdf: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """VolSDF density sigma = (1 / beta) Psi_beta(-d), in 1/metre for ``sdf`` d in metres."""
    return laplace_cdf(-sdf, beta) / beta


class GridEncoding(nn.Module):
    """Multi-resolution dense grids over a box: (N, 3) points -> (N, levels * features)."""

    def __init__(self, lo, hi, levels: int, base_resolution: int, finest_voxel_m: float,
                 max_resolution: int, features: int):
        super().__init__()
        lo, hi = torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32)
        self.register_buffer("lo", lo)
        self.register_buffer("hi", hi)
        extent = hi - lo
        finest = min(max_resolution, max(base_resolution, int(math.ceil(float(extent.max()) / finest_voxel_m))))
        growth = (finest / base_resolution) ** (1.0 / max(levels - 1, 1))
        self.grids = nn.ParameterList()
        self.resolutions = []
        for level in range(levels):
            r = base_resolution * growth ** level
            res = [max(2, int(round(r * float(e) / float(extent.max())))) + 1 for e in extent]  # x, y, z
            self.resolutions.append(res)
            g = torch.empty(1, features, res[2], res[1], res[0]).uniform_(-1e-4, 1e-4)
            self.grids.append(nn.Parameter(g))
        self.out_dim = levels * features

    @property
    def finest_voxel_m(self) -> float:
        res = self.resolutions[-1]
        return float(((self.hi - self.lo) / torch.tensor([r - 1 for r in res])).min())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = 2 * (x - self.lo) / (self.hi - self.lo) - 1
        return torch.cat([grid_lookup(g, u) for g in self.grids], dim=1)


def grid_lookup(grid: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of ``grid`` (1, C, D, H, W) at points ``u`` (N, 3) in [-1, 1]
    (x, y, z; corners aligned, the border value outside) -> (N, C).

    PyTorch's CPU 3D sampler runs one thread per batch item, so with many points per grid
    cell the points are split into as many batch items as there are threads, over views of
    one grid (the gradient adds up). With few points per cell the split's per-item gradient
    buffers would cost more than it saves, so then (and on a GPU) it is one call."""
    n = u.shape[0]
    k = torch.get_num_threads() if u.device.type == "cpu" else 1
    if k < 2 or n * _SPLIT_POINTS_PER_CELL < grid.numel():
        out = F.grid_sample(grid, u.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border", align_corners=True)
        return out.view(grid.shape[1], n).t()
    m = -(-n // k)
    parts = F.pad(u, (0, 0, 0, m * k - n)).view(k, m, 1, 1, 3)
    out = F.grid_sample(grid.expand(k, -1, -1, -1, -1), parts, mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.view(k, grid.shape[1], m).permute(0, 2, 1).reshape(k * m, grid.shape[1])[:n]


# split when points * this >= the grid's values: with fewer points, zeroing the per-item
# gradient buffers costs more than the split saves
_SPLIT_POINTS_PER_CELL = 40


class FrequencyEncoding(nn.Module):
    """NeRF's positional encoding of points normalised to the box: (N, 3) -> (N, 3 + 6 L)."""

    def __init__(self, lo, hi, frequencies: int):
        super().__init__()
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32))
        self.register_buffer("bands", (2.0 ** torch.arange(frequencies)) * math.pi)
        self.out_dim = 3 + 6 * frequencies

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = 2 * (x - self.lo) / (self.hi - self.lo) - 1
        s = (u[..., None] * self.bands).flatten(-2)
        return torch.cat([u, torch.sin(s), torch.cos(s)], dim=-1)


def make_encoding(kind: str, lo, hi, p) -> nn.Module:
    if kind == "grid":
        return GridEncoding(lo, hi, p.grid_levels, p.grid_base_resolution, p.grid_finest_voxel_m,
                            p.grid_max_resolution, p.grid_features)
    if kind == "frequency":
        return FrequencyEncoding(lo, hi, p.frequencies)
    raise ValueError(f"unknown field encoding {kind!r} (expected 'grid' or 'frequency')")


def mlp(inp: int, hidden: int, layers: int, out: int, activation: str = "softplus") -> nn.Sequential:
    """``layers`` hidden layers of ``hidden`` units; "softplus" (beta 100, VolSDF's) or "relu"."""
    if activation not in ("softplus", "relu"):
        raise ValueError(f"unknown activation {activation!r} (expected 'softplus' or 'relu')")
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.Softplus(beta=100) if activation == "softplus" else nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


class ObjectSDF(nn.Module):
    """One object's VolSDF in its own frame: signed distance (metres), radiance, learnable beta.

    The SDF is a sphere prior (the geometric initialisation of VolSDF) plus the network's
    output, whose last layer starts at zero."""

    GEO_FEATURES = 15

    def __init__(self, lo, hi, p):
        super().__init__()
        self.encoding = make_encoding(p.encoding, lo, hi, p)
        self.sdf_net = mlp(self.encoding.out_dim + 3, p.hidden, p.layers, 1 + self.GEO_FEATURES, p.activation)
        nn.init.zeros_(self.sdf_net[-1].weight)
        nn.init.zeros_(self.sdf_net[-1].bias)
        self.colour_net = mlp(self.GEO_FEATURES + self.encoding.out_dim + 3, p.hidden, max(1, p.colour_layers), 3,
                              p.activation)
        lo_t, hi_t = torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32)
        self.register_buffer("lo", lo_t)
        self.register_buffer("hi", hi_t)
        self.register_buffer("centre", torch.as_tensor(p.sphere_centre, dtype=torch.float32)
                             if p.sphere_centre is not None else (lo_t + hi_t) / 2)
        self.register_buffer("radius", torch.tensor(float(p.sphere_radius_fraction) * float((hi_t - lo_t).min()) / 2))
        self.log_beta = nn.Parameter(torch.tensor(math.log(p.beta_init_m)))
        self.beta_min = p.beta_min_m
        self.beta_override: float | None = None  # set by `fixed_beta` while rendering

    def beta(self) -> torch.Tensor:
        if self.beta_override is not None:
            return torch.tensor(self.beta_override, device=self.log_beta.device)
        return self.log_beta.exp().clamp_min(self.beta_min)

    def inside(self, x: torch.Tensor) -> torch.Tensor:
        return ((x >= self.lo) & (x <= self.hi)).all(-1)

    def _features(self, x):
        enc = self.encoding(x)
        out = self.sdf_net(torch.cat([enc, (x - self.centre) / (self.hi - self.lo).max()], -1))
        prior = (x - self.centre).norm(dim=-1) - self.radius
        return out[:, 0] + prior, out[:, 1:], enc

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) signed distances (metres) at object-frame points (N, 3)."""
        return self._features(x)[0]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) VolSDF density (1/m) at object-frame points (N, 3), without the radiance."""
        return volsdf_density(self.sdf(x), self.beta())

    def forward(self, x: torch.Tensor, view_dirs: torch.Tensor):
        """Object-frame points (N, 3) and unit viewing directions (N, 3) in the object frame ->
        (sdf (N,), density (N,) 1/m, rgb (N, 3) in [0, 1])."""
        d, geo, enc = self._features(x)
        rgb = torch.sigmoid(self.colour_net(torch.cat([geo, enc, view_dirs], -1)))
        return d, volsdf_density(d, self.beta()), rgb

    def sdf_gradient(self, x: torch.Tensor, h: float) -> torch.Tensor:
        """(N, 3) central-difference gradient of the SDF (the Eikonal term's numerical gradient)."""
        return self.sdf_gradient_and_laplacian(x, h, laplacian=False)[0]

    def sdf_gradient_and_laplacian(self, x: torch.Tensor, h: float, laplacian: bool = True):
        """Central differences at object-frame points (N, 3) with step ``h`` (m): the SDF's
        gradient (N, 3) and, if ``laplacian``, its Laplacian (N,) in 1/m from the same six
        neighbours and the centre (None otherwise). A true SDF's Laplacian is the sum of the
        surface's principal curvatures: 2 / r on a sphere of radius r."""
        offsets = torch.eye(3, dtype=x.dtype, device=x.device) * h
        pts = torch.cat([x + o for o in offsets] + [x - o for o in offsets] + ([x] if laplacian else []), 0)
        d = self.sdf(pts).view(7 if laplacian else 6, -1)
        grad = ((d[:3] - d[3:6]) / (2 * h)).t()
        lap = (d[:6].sum(0) - 6 * d[6]) / h ** 2 if laplacian else None
        return grad, lap


class BackgroundField(nn.Module):
    """The background NeRF in the world frame: density (1/m) and radiance at points (N, 3)."""

    def __init__(self, lo, hi, p):
        super().__init__()
        self.encoding = make_encoding(p.encoding, lo, hi, p)
        self.net = mlp(self.encoding.out_dim, p.hidden, p.layers, 4, p.activation)
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32))
        self.density_shift = p.density_shift

    def inside(self, x: torch.Tensor) -> torch.Tensor:
        return ((x >= self.lo) & (x <= self.hi)).all(-1)

    def forward(self, x: torch.Tensor):
        out = self.net(self.encoding(x))
        sigma = F.softplus(out[:, 0] + self.density_shift) * 100.0
        return sigma, torch.sigmoid(out[:, 1:])


@contextmanager
def fixed_beta(objects, beta_m: float):
    """Within the block, every ObjectSDF of ``objects`` renders with beta = ``beta_m`` metres
    instead of its learned one (0: leave the learned beta). A small beta makes the density a
    step at the zero level set, so a rendered opacity is that of the surface itself rather
    than of the Laplace tail around it."""
    if beta_m <= 0:
        yield
        return
    for obj in objects:
        obj.beta_override = float(beta_m)
    try:
        yield
    finally:
        for obj in objects:
            obj.beta_override = None
