"""Object-centred crops: a square window of the camera's image around an object, resized to
``size`` x ``size``, and the intrinsics of a camera that sees exactly that crop.

The synthetic training images are rendered with such a crop camera, and at test time the same
window is cut out of a real image around a detected object, so a network sees objects at the
same scale in both.

Pixel convention: OpenCV's, pixel (i, j) has its centre at (u, v) = (i, j), so the image's
pixels cover [-0.5, W - 0.5) x [-0.5, H - 0.5). A :class:`Crop`'s window and the boxes here
are given on the pixel grid instead, where pixel (i, j) covers [i, i + 1) x [j, j + 1) (BOP's
``bbox`` of a mask: ``x`` = its first column, ``w`` = its number of columns); a grid
coordinate is a pixel coordinate + 0.5. The window [x0, x0 + side) is mapped onto the crop's
grid [0, size), which is what ``cv2.resize`` does for a whole image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Crop:
    """A square window of ``side`` pixels of the full image, its top-left corner at grid
    coordinates (``x0``, ``y0``) (see the module docstring), resized to ``size`` x ``size``."""

    x0: float
    y0: float
    side: float
    size: int

    @property
    def scale(self) -> float:
        """Crop pixels per full-image pixel."""
        return self.size / self.side


def crop_affine(crop: Crop) -> np.ndarray:
    """(2, 3) affine map from full-image pixel coordinates to crop pixel coordinates (OpenCV
    convention both): u' = (u + 0.5 - x0) * s - 0.5 with s = size / side; likewise v'."""
    s = crop.scale
    return np.array([[s, 0.0, (0.5 - crop.x0) * s - 0.5],
                     [0.0, s, (0.5 - crop.y0) * s - 0.5]])


def crop_intrinsics(K: np.ndarray, crop: Crop) -> np.ndarray:
    """K' (3, 3) of the crop image from the full image's K (3, 3) px: a camera-frame point
    projected with K and mapped by :func:`crop_affine` lands where K' projects it;
    fx' = fx * s, fy' = fy * s, cx' = (cx + 0.5 - x0) * s - 0.5, cy' likewise (skew scaled)."""
    A = np.vstack([crop_affine(crop), [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def crop_image(image: np.ndarray, crop: Crop, interpolation: int) -> np.ndarray:
    """The crop (size, size[, C]) of ``image`` (H, W[, C]) by ``cv2.warpAffine`` with
    ``interpolation`` (a ``cv2.INTER_*`` flag); outside the image is 0."""
    import cv2

    return cv2.warpAffine(image, crop_affine(crop), (crop.size, crop.size), flags=interpolation,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def uncrop_points(uv_crop: np.ndarray, crop: Crop) -> np.ndarray:
    """Crop pixel coordinates (N, 2) -> full-image pixel coordinates (N, 2), the inverse of
    :func:`crop_affine`."""
    uv = np.asarray(uv_crop, dtype=np.float64).reshape(-1, 2)
    s = crop.scale
    return (uv + 0.5) / s + np.array([crop.x0, crop.y0]) - 0.5


def crop_around_box(box_xywh: np.ndarray, margin: float, size: int, offset: np.ndarray = (0.0, 0.0)) -> Crop:
    """A square crop centred on the box's centre, moved by ``offset`` (2,) (a fraction of the
    side, x and y), of side ``margin * max(w, h)``. ``box_xywh`` (4,): x, y, w, h on the pixel
    grid (a BOP bbox, or :func:`object_box`). ValueError for an empty box or margin <= 0."""
    x, y, w, h = (float(v) for v in np.asarray(box_xywh, dtype=np.float64).reshape(4))
    side = float(margin) * max(w, h)
    if not side > 0:
        raise ValueError(f"crop of box {[x, y, w, h]} with margin {margin}: the side must be > 0")
    dx, dy = (float(v) for v in np.asarray(offset, dtype=np.float64).reshape(2))
    cx, cy = x + w / 2 + dx * side, y + h / 2 + dy * side
    return Crop(x0=cx - side / 2, y0=cy - side / 2, side=side, size=int(size))


def project(K: np.ndarray, T_cam_obj: np.ndarray, points_obj: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of object-frame points (N, 3) m seen at pose ``T_cam_obj``
    (4, 4) through ``K`` (3, 3) (OpenCV convention; points in front of the camera)."""
    p = np.asarray(points_obj, dtype=np.float64) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def object_box(K: np.ndarray, T_cam_obj: np.ndarray, points_obj: np.ndarray) -> np.ndarray:
    """(4,) x, y, w, h (full-image pixel grid, see the module docstring) of the bounding box of
    ``points_obj`` (N, 3) m (e.g. a model's vertices) projected at ``T_cam_obj`` (4, 4) with
    ``K`` (3, 3); the points must lie in front of the camera (ValueError otherwise)."""
    p = np.asarray(points_obj, dtype=np.float64) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    if len(p) == 0 or not np.all(p[:, 2] > 0):
        raise ValueError("object_box needs points, all in front of the camera (z > 0)")
    uv = project(K, T_cam_obj, points_obj) + 0.5
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])
