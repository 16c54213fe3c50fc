"""A Kinect-like depth noise model for simulated depth images.

Structured-light/ToF sensors of the Kinect family show: axial noise growing with the square
of the distance, disparity quantisation (steps that also grow with z^2), missing pixels at
depth discontinuities (edges seen by only one of the projector and the camera), a few random
dropouts, and a valid range. Values after Nguyen, Izadi and Lovell (3DIMPVT 2012).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.params import non_negative, positive, share


@dataclass
class DepthNoiseParams:
    enabled: bool = True
    axial_sigma_m: float = non_negative(0.0012)  # sigma(z) = a + b (z - 0.4)^2, metres
    axial_sigma_quadratic: float = non_negative(0.0019)
    quantisation_per_m2: float = non_negative(0.0015)  # disparity step: c * z^2 metres
    edge_jump_m: float = non_negative(0.02)  # a neighbour this much farther or nearer is an edge
    edge_dropout: float = share(0.7)  # probability an edge pixel has no measurement
    random_dropout: float = share(0.002)  # probability any pixel has no measurement
    min_range_m: float = non_negative(0.3)
    max_range_m: float = positive(4.0)


def apply_depth_noise(depth: np.ndarray, params: DepthNoiseParams, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of metric ``depth`` (H, W) float metres; NaN marks pixels without a
    measurement (also wherever ``depth`` is not finite). With ``enabled=False`` only the
    range limits apply."""
    z = np.asarray(depth, dtype=np.float64).copy()
    invalid = ~np.isfinite(z) | (z <= 0)
    z[invalid] = 0.0
    if params.enabled:
        sigma = params.axial_sigma_m + params.axial_sigma_quadratic * (z - 0.4) ** 2
        z = z + rng.standard_normal(z.shape) * sigma
        step = np.maximum(params.quantisation_per_m2 * z**2, 1e-4)
        z = np.round(z / step) * step
        edges = _depth_edges(np.where(invalid, np.nan, depth), params.edge_jump_m)
        drop = (edges & (rng.random(z.shape) < params.edge_dropout)) | (rng.random(z.shape) < params.random_dropout)
        invalid |= drop
    invalid |= (z < params.min_range_m) | (z > params.max_range_m)
    z[invalid] = np.nan
    return z


def _depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """Pixels (H, W) bool whose 4-neighbourhood holds a depth jump above ``jump`` metres."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0)
    edges = np.zeros(d.shape, dtype=bool)
    dx = np.abs(np.diff(d, axis=1)) > jump
    dy = np.abs(np.diff(d, axis=0)) > jump
    edges[:, 1:] |= dx
    edges[:, :-1] |= dx
    edges[1:, :] |= dy
    edges[:-1, :] |= dy
    return edges


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """uint16 millimetres (H, W), 0 where ``depth`` is NaN/invalid (the 16UC1 convention)."""
    mm = np.nan_to_num(np.asarray(depth, dtype=np.float64) * 1000.0, nan=0.0, posinf=0.0)
    return np.clip(np.round(mm), 0, 65535).astype(np.uint16)
