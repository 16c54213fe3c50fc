"""PVNet's RANSAC voting for keypoints, vectorised with numpy: hypotheses from pairs of
pixels (where their predicted directions cross), inliers by angle, the best hypothesis refined
by (angle-weighted) least squares over its inliers, and the mean and covariance of the hypotheses with at least
half the best one's inliers, weighted by their inlier counts (PVNet's uncertainty)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.params import non_negative, param, positive


@dataclass
class VotingParams:
    hypotheses: int = positive(256)  # pixel pairs drawn per keypoint (PVNet: 128 per round)
    inlier_cos: float = param(0.99, gt=0, lt=1)  # a pixel votes for a hypothesis within acos(x) of its vector
    max_pixels: int = positive(2000)  # pixels used (a random subset of larger masks)
    seed: int = non_negative(0)


@dataclass
class Vote:
    """One keypoint's vote: ``point`` (2,) pixels, ``inlier_share`` of the pixels behind it, and
    ``mean`` (2,) / ``cov`` (2, 2) of the hypotheses weighted by their inliers."""

    point: np.ndarray
    inlier_share: float
    mean: np.ndarray
    cov: np.ndarray


def _intersections(x: np.ndarray, v: np.ndarray, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the lines (x[i], v[i]) and (x[j], v[j]) cross: (H, 2) points and (H,) validity."""
    a, b = v[i], -v[j]
    det = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    rhs = x[j] - x[i]
    ok = np.abs(det) > 1e-6
    s = (rhs[:, 0] * b[:, 1] - rhs[:, 1] * b[:, 0]) / np.where(ok, det, 1.0)
    return x[i] + s[:, None] * a, ok


def _inliers(h: np.ndarray, x: np.ndarray, v: np.ndarray, cos: float) -> np.ndarray:
    """(H, N) bool: pixel n's vector points at hypothesis h within the angle acos(cos)."""
    d = h[:, None, :] - x[None, :, :]
    norm = np.linalg.norm(d, axis=2)
    dot = (d * v[None]).sum(axis=2)
    return dot > cos * np.maximum(norm, 1e-9)


def _least_squares_point(x: np.ndarray, v: np.ndarray, start: np.ndarray, rounds: int = 3) -> np.ndarray:
    """The point whose directions from the lines' origins deviate least, in the sum of squared
    angles, from the lines (x_n, v_n) (N, 2): distances to the lines weighted by 1 / range^2
    (the range at the previous estimate, from ``start``), which unweighted least squares would
    let the farthest pixels dominate."""
    P = np.eye(2)[None] - v[:, :, None] * v[:, None, :]
    point = np.asarray(start, np.float64)
    for _ in range(rounds):
        w = 1.0 / np.maximum(((point - x) ** 2).sum(axis=1), 1.0)
        A = (w[:, None, None] * P).sum(axis=0)
        b = (w[:, None, None] * (P @ x[:, :, None])).sum(axis=0)[:, 0]
        if abs(np.linalg.det(A)) < 1e-12:
            break
        point = np.linalg.solve(A, b)
    return point


def vote_keypoints(pixels: np.ndarray, vectors: np.ndarray, p: VotingParams) -> list[Vote]:
    """Each keypoint from the pixels of one object: ``pixels`` (N, 2) (u, v) coordinates,
    ``vectors`` (N, P, 2) the predicted directions (not necessarily unit) to P keypoints.
    Returns P votes; raises ValueError with fewer than 2 pixels."""
    rng = np.random.default_rng(p.seed)
    pixels = np.asarray(pixels, np.float64)
    vectors = np.asarray(vectors, np.float64)
    if len(pixels) < 2:
        raise ValueError(f"voting needs at least 2 pixels, got {len(pixels)}")
    if len(pixels) > p.max_pixels:
        keep = np.sort(rng.choice(len(pixels), p.max_pixels, replace=False))
        pixels, vectors = pixels[keep], vectors[keep]
    vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=2, keepdims=True), 1e-9)
    votes = []
    for k in range(vectors.shape[1]):
        v = vectors[:, k]
        i = rng.integers(0, len(pixels), p.hypotheses)
        j = rng.integers(0, len(pixels), p.hypotheses)
        h, ok = _intersections(pixels, v, i, j)
        ok &= i != j
        if not ok.any():
            votes.append(Vote(pixels.mean(0), 0.0, pixels.mean(0), np.eye(2) * 1e6))
            continue
        h = h[ok]
        inl = _inliers(h, pixels, v, p.inlier_cos)
        counts = inl.sum(axis=1).astype(np.float64)
        best = int(np.argmax(counts))
        sel = inl[best]
        point = _least_squares_point(pixels[sel], v[sel], h[best]) if sel.sum() >= 2 else h[best]
        good = counts >= 0.5 * counts[best]  # the hypotheses near the consensus
        w = counts[good] / counts[good].sum()
        mean = (w[:, None] * h[good]).sum(axis=0)
        d = h[good] - mean
        cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0)
        votes.append(Vote(point, float(counts[best] / len(pixels)), mean, cov))
    return votes
