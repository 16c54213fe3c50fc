"""Photometric variation of the synthetic images: a smooth multiplicative shading over the
rendered objects (their vertex colours are the radiance under the recording's light; real
light varies over a surface and from scene to scene) and a colour jitter of the whole image
(brightness, contrast, saturation, hue, sensor noise, slight blur), as PVNet's training
augments its images."""

from __future__ import annotations

import numpy as np


def smooth_shading(rng: np.random.Generator, size: int, amplitude: float) -> np.ndarray:
    """(size, size) float32 factor 1 + amplitude * f, f in [-1, 1] a random mix of a linear
    ramp in a random direction and a smooth noise of a few cells across."""
    import cv2

    if amplitude <= 0:
        return np.ones((size, size), np.float32)
    v, u = (np.mgrid[0:size, 0:size].astype(np.float32) / max(size - 1, 1)) * 2 - 1
    angle = rng.uniform(0, 2 * np.pi)
    ramp = (np.cos(angle) * u + np.sin(angle) * v) / np.sqrt(2)
    cells = int(rng.integers(2, 5))
    noise = cv2.resize(rng.uniform(-1, 1, (cells, cells)).astype(np.float32), (size, size),
                       interpolation=cv2.INTER_CUBIC)
    w = float(rng.uniform(0, 1))
    field = np.clip(w * ramp + (1 - w) * noise, -1, 1)
    return (1.0 + amplitude * rng.uniform(0.3, 1.0) * field).astype(np.float32)


def colour_jitter(image: np.ndarray, rng: np.random.Generator, params) -> np.ndarray:
    """``image`` (S, S, 3) uint8 RGB with brightness, contrast and saturation scaled by
    1 +- ``params.brightness`` / ``contrast`` / ``saturation``, hue turned by +-
    ``params.hue_deg``, Gaussian noise of ``params.noise_std`` grey levels and, with
    probability ``params.blur_probability``, a Gaussian blur of sigma 0.5-1 px."""
    import cv2

    img = image.astype(np.float32)
    img *= 1.0 + rng.uniform(-params.brightness, params.brightness)
    mean = img.mean()
    img = (img - mean) * (1.0 + rng.uniform(-params.contrast, params.contrast)) + mean
    grey = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = grey[..., None] + (img - grey[..., None]) * (1.0 + rng.uniform(-params.saturation, params.saturation))
    out = np.clip(img, 0, 255).astype(np.uint8)
    if params.hue_deg > 0:
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
        shift = int(round(rng.uniform(-params.hue_deg, params.hue_deg) / 2.0))  # OpenCV hue: 2 deg per unit
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if params.noise_std > 0:
        noisy = out.astype(np.float32) + rng.normal(0, params.noise_std, out.shape).astype(np.float32)
        out = np.clip(noisy, 0, 255).astype(np.uint8)
    if rng.random() < params.blur_probability:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.5, 1.0)))
    return out
