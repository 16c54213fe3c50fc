"""The synthetic set's preview: a grid of images, one row per object, the visible part of the
target outlined in green and of its occluder in red."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_COLOURS = ((0, 255, 0), (255, 0, 0))  # target, occluders (RGB)


def outlined(image) -> np.ndarray:
    """A SyntheticImage's rgb (S, S, 3) uint8 with its visible masks' outlines drawn."""
    import cv2

    rgb = np.ascontiguousarray(image.rgb.copy())
    for k, visible in enumerate(image.visible):
        contours, _ = cv2.findContours(visible.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(rgb, contours, -1, _COLOURS[min(k, 1)], 1)
    return rgb


def write_preview(previews: dict[int, list], path: Path, gap: int = 2) -> None:
    """``path``: a PNG grid of ``previews`` ({object id: [SyntheticImage]}), a row per object."""
    import imageio.v3 as iio

    rows = [[outlined(im) for im in images] for _, images in sorted(previews.items()) if images]
    if not rows:
        iio.imwrite(path, np.zeros((8, 8, 3), np.uint8))
        return
    s = rows[0][0].shape[0]
    cols = max(len(r) for r in rows)
    grid = np.full((len(rows) * (s + gap) - gap, cols * (s + gap) - gap, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        for j, im in enumerate(row):
            grid[i * (s + gap):i * (s + gap) + s, j * (s + gap):j * (s + gap) + s] = im
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, grid)
