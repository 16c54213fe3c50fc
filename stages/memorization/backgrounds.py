"""Random backgrounds for the synthetic images, S x S uint8 RGB, from three sources:

- ``recorded``: windows of the recorded colour frames with the objects cut out: the pixels
  under ``reconstruct``'s rendered masks of that frame, grown a little, are filled by
  ``cv2.inpaint`` (Telea), so no object of the set appears behind another. Only frames with a
  rendered mask are used. These look like the test scenes: the same table, light and camera.
- ``procedural``: smooth colour noise over the blobs and stripes of the simulator's
  procedural textures, for variety the recording cannot give.
- ``folder``: windows of the images (jpg / png) of a user folder.

Each background draws its source by ``mix`` (shares renormalised over the sources there are).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

SOURCES = ("recorded", "procedural", "folder")
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_FOLDER_CACHE = 256  # decoded folder images kept in memory
_PROCEDURAL_POOL = 48  # procedural textures made once, then turned, mirrored, recoloured and overlaid


def inpaint_objects(rgb: np.ndarray, labels: np.ndarray, dilation_px: int) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 with the pixels where ``labels`` (H, W) > 0, grown by
    ``dilation_px`` px, filled by Telea's inpainting."""
    import cv2

    mask = (np.asarray(labels) > 0).astype(np.uint8)
    if not mask.any():
        return np.array(rgb, dtype=np.uint8)
    if dilation_px > 0:
        k = 2 * int(dilation_px) + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return cv2.inpaint(np.ascontiguousarray(rgb, dtype=np.uint8), mask, 5, cv2.INPAINT_TELEA)


def masked_frame_indices(masks_dir: Path) -> list[int]:
    """Frame indices of the label PNGs ``masks_dir/%06d.png``, ascending."""
    return sorted(int(p.stem) for p in Path(masks_dir).glob("*.png") if p.stem.isdigit())


def recorded_backgrounds(recording_path: Path, masks_dir: Path, count: int, dilation_px: int,
                         progress: Callable = lambda it, **kw: it) -> list[np.ndarray]:
    """Up to ``count`` recorded colour frames (H, W, 3) uint8, evenly picked among those with a
    label PNG in ``masks_dir``, each with its objects inpainted away (:func:`inpaint_objects`)."""
    import imageio.v3 as iio

    from stages.recording.reader import Recording

    indices = masked_frame_indices(masks_dir)
    if not indices:
        return []
    picks = np.unique(np.linspace(0, len(indices) - 1, min(int(count), len(indices))).round().astype(int))
    chosen = [indices[i] for i in picks]
    recording = Recording(recording_path)
    chosen = [i for i in chosen if i < len(recording)]
    out = []
    frames = recording.frames(chosen)
    for index in progress(chosen, desc="backgrounds", unit="frame", total=len(chosen)):
        frame = next(frames)
        labels = iio.imread(Path(masks_dir) / f"{index:06d}.png")
        if labels.shape[:2] != frame.rgb.shape[:2]:
            raise ValueError(f"{masks_dir}/{index:06d}.png is {labels.shape[1]}x{labels.shape[0]}, "
                             f"frame {index} {frame.rgb.shape[1]}x{frame.rgb.shape[0]}")
        out.append(inpaint_objects(frame.rgb, labels if labels.ndim == 2 else labels[..., 0], dilation_px))
    return out


def folder_images(folder: str | Path) -> list[Path]:
    """The jpg / png files of ``folder`` (sorted; empty string = none). ValueError if the
    folder does not exist or a file there is not an image OpenCV can read."""
    import cv2

    if not str(folder):
        return []
    root = Path(folder).expanduser()
    if not root.is_dir():
        raise ValueError(f"background_dir {str(folder)!r} is not a folder")
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file())
    bad = [p.name for p in files if not cv2.haveImageReader(str(p))]
    if bad:
        raise ValueError(f"background_dir {str(folder)!r}: not readable as images: {bad[:5]}")
    return files


def procedural_textures(seed: int, count: int, size: int) -> list[np.ndarray]:
    """``count`` textures (size, size, 3) uint8 of the simulator's procedural kind (blobs,
    stripes, speckle), seeded by ``seed``: a pool that :func:`procedural_background` varies."""
    from stages.sim.object_models import procedural_texture

    seeds = np.random.default_rng([int(seed), 7]).integers(2**31, size=int(count))
    return [procedural_texture(int(s), int(size)) for s in seeds]


def procedural_background(rng: np.random.Generator, pool: list[np.ndarray]) -> np.ndarray:
    """(S, S, 3) uint8: a texture of ``pool`` turned by a multiple of 90 degrees, maybe
    mirrored, its channels shuffled, under smooth colour noise of a random scale."""
    import cv2

    texture = pool[int(rng.integers(len(pool)))]
    size = texture.shape[0]
    texture = np.rot90(texture, int(rng.integers(4)))
    if rng.random() < 0.5:
        texture = texture[:, ::-1]
    texture = texture[..., rng.permutation(3)].astype(np.float32)
    cells = int(rng.integers(2, 9))
    noise = rng.uniform(0, 255, (cells, cells, 3)).astype(np.float32)
    noise = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    w = float(rng.uniform(0.2, 0.7))
    return np.clip((1 - w) * texture + w * noise, 0, 255).astype(np.uint8)


def random_window(image: np.ndarray, rng: np.random.Generator, size: int, window: tuple[float, float]) -> np.ndarray:
    """A random square window of ``image`` (H, W, 3), its side a share in ``window`` of the
    shorter side, resized to (size, size, 3) and flipped left-right half of the time."""
    import cv2

    h, w = image.shape[:2]
    lo, hi = sorted(window)
    side = max(1, min(h, w, int(round(rng.uniform(lo, hi) * min(h, w)))))
    x0, y0 = int(rng.integers(0, w - side + 1)), int(rng.integers(0, h - side + 1))
    patch = image[y0:y0 + side, x0:x0 + side]
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    patch = cv2.resize(patch, (size, size), interpolation=interp)
    return patch[:, ::-1].copy() if rng.random() < 0.5 else np.ascontiguousarray(patch)


class Backgrounds:
    """Draws S x S backgrounds from the recorded frames (prepared, objects inpainted), the
    procedural textures and the ``folder`` image files, by the shares ``mix`` (3,) of
    :data:`SOURCES`, renormalised over the sources there are (procedural alone if none of the
    available ones has a share); ``seed`` seeds the pool of procedural textures."""

    def __init__(self, size: int, recorded: list[np.ndarray], folder: list[Path], mix: tuple[float, float, float],
                 window: tuple[float, float] = (0.15, 0.8), seed: int = 0):
        self.size = int(size)
        self.recorded = list(recorded)
        self.folder = list(folder)
        self.window = tuple(window)
        shares = np.asarray(mix, dtype=np.float64).reshape(3).copy()
        shares[0] *= bool(self.recorded)
        shares[2] *= bool(self.folder)
        if shares.sum() <= 0:
            shares = np.array([0.0, 1.0, 0.0])
        self.shares = shares / shares.sum()
        self._cache: dict[Path, np.ndarray] = {}
        self._seed = int(seed)
        self._pool: list[np.ndarray] = []

    def _folder_image(self, path: Path) -> np.ndarray:
        import cv2

        if path not in self._cache:
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"background image {path} could not be read")
            if len(self._cache) >= _FOLDER_CACHE:
                self._cache.pop(next(iter(self._cache)))
            self._cache[path] = bgr[..., ::-1].copy()
        return self._cache[path]

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        """A background (S, S, 3) uint8 RGB and the name of its source."""
        source = SOURCES[int(rng.choice(3, p=self.shares))]
        if source == "recorded":
            image = self.recorded[int(rng.integers(len(self.recorded)))]
            return random_window(image, rng, self.size, self.window), source
        if source == "folder":
            image = self._folder_image(self.folder[int(rng.integers(len(self.folder)))])
            return random_window(image, rng, self.size, self.window), source
        if not self._pool:
            self._pool = procedural_textures(self._seed, _PROCEDURAL_POOL, self.size)
        return procedural_background(rng, self._pool), source
