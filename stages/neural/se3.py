"""se(3) exponential and logarithm in torch, for pose parameters that gradients flow through.

A twist ``xi`` is (..., 6) = (rho, phi): translation part rho (metres) first, rotation
vector phi (radians) second. ``se3_exp`` gives the (..., 4, 4) rigid transform.
"""

from __future__ import annotations

import torch


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def _coefficients(theta: torch.Tensor):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, Taylor-expanded near 0."""
    small = theta < 1e-3
    t = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    A = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(t) / t)
    B = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(t)) / (t * t))
    C = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (t - torch.sin(t)) / (t * t * t))
    return A, B, C


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors ``phi`` (..., 3) radians (Rodrigues)."""
    theta = phi.norm(dim=-1)[..., None, None]
    A, B, _ = _coefficients(theta)
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(K.shape)
    return eye + A * K + B * (K @ K)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Rigid transforms (..., 4, 4) of twists ``xi`` (..., 6) = (rho metres, phi radians)."""
    rho, phi = xi[..., :3], xi[..., 3:]
    theta = phi.norm(dim=-1)[..., None, None]
    A, B, C = _coefficients(theta)
    K = skew(phi)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(K.shape)
    R = eye + A * K + B * (K @ K)
    V = eye + B * K + C * (K @ K)
    T = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = (V @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); angles in [0, pi)."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    theta = torch.acos(cos)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(theta)
    scale = torch.where(theta < 1e-4, 0.5 + theta * theta / 12, theta / (2 * sin.clamp_min(1e-12)))
    return w * scale[..., None]


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Twists (..., 6) of rigid transforms (..., 4, 4); inverse of ``se3_exp``."""
    phi = so3_log(T[..., :3, :3])
    theta = phi.norm(dim=-1)[..., None, None]
    A, B, _ = _coefficients(theta)
    K = skew(phi)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(K.shape)
    small = theta < 1e-3
    th = torch.where(small, torch.ones_like(theta), theta)
    D = torch.where(small, torch.full_like(theta, 1.0 / 12), (1 - A / (2 * B)) / (th * th))
    V_inv = eye - 0.5 * K + D * (K @ K)
    rho = (V_inv @ T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, phi], dim=-1)
