"""PVNet's training samples: object-centred crops with a label image and the keypoints'
projections, from the synthetic set (BOP layout) and from the recorded frames; PVNet's
augmentations (rotation, scale and shift, blur, colour jitter) and its per-pixel targets.

A sample is a crop of size S x S: ``rgb`` (S, S, 3) uint8, ``label`` (S, S) uint8 (0 = no
object, c = the network's class c, i.e. ``classes[c - 1]``) and ``keypoints`` {class: (P, 2)
crop pixels}. Pixel coordinates follow OpenCV: pixel (row i, column j) is centred on (j, i).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.params import non_negative, param, share


@dataclass
class Sample:
    rgb: np.ndarray  # (S, S, 3) uint8
    label: np.ndarray  # (S, S) uint8 class ids
    keypoints: dict[int, np.ndarray]  # class -> (P, 2) crop pixels


@dataclass
class AugmentParams:
    """PVNet's augmentations, drawn per sample and iteration."""

    rotation_deg: float = non_negative(30.0)  # in-plane rotation up to this either way (PVNet: 30)
    scale: list[float] = param(factory=lambda: [0.8, 1.2], gt=0)  # zoom range about the crop centre
    shift: float = share(0.1)  # shift up to this share of the crop side
    blur_probability: float = share(0.3)  # Gaussian blur, sigma in [0.5, 1.5] px
    brightness: float = share(0.25)  # colour jitter: each factor in [1 - x, 1 + x]
    contrast: float = share(0.25)
    saturation: float = share(0.25)
    hue: float = share(0.05)  # hue shift up to this share of the circle


def label_from_masks(masks: list[np.ndarray], classes: list[int]) -> np.ndarray:
    """(H, W) uint8 label image: ``classes[k]`` where ``masks[k]`` (H, W) bool holds; later masks
    are drawn first, so the first mask wins where two overlap (BOP's visible masks do not)."""
    label = np.zeros(masks[0].shape, np.uint8)
    for mask, c in reversed(list(zip(masks, classes))):
        label[mask] = c
    return label


def load_synthetic_samples(folder: Path, class_of_obj: dict[int, int], keypoints_m: dict[int, np.ndarray],
                           progress: Callable[..., Any]) -> list[Sample]:
    """Every image of the synthetic set ``folder`` (``train_synt/<scene>/``, BOP layout, poses
    in mm): its crop, label image from the visible masks of every listed object whose obj_id is
    in ``class_of_obj``, and each such object's keypoints (``keypoints_m`` {obj_id: (P, 3)}
    metres, object frame) projected with the image's ``cam_K``."""
    import imageio.v3 as iio

    from stages.memorization import bop
    from stages.memorization.keypoints import project_points

    samples = []
    scenes = sorted(p for p in (Path(folder) / "train_synt").iterdir() if p.is_dir())
    for scene in progress(scenes, desc="synthetic scenes", unit="scene"):
        cams = bop.read_scene_camera(scene / "scene_camera.json")
        gts = bop.read_scene_gt(scene / "scene_gt.json")
        for im_id in sorted(gts):
            rgb = iio.imread(bop.image_file(scene, "rgb", im_id))
            masks, classes, kps = [], [], {}
            for k, gt in enumerate(gts[im_id]):
                c = class_of_obj.get(int(gt["obj_id"]))
                if c is None:
                    continue
                masks.append(bop.read_mask(bop.image_file(scene, "mask_visib", im_id, k)))
                classes.append(c)
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = gt["cam_R_m2c"], np.asarray(gt["cam_t_m2c"]) / 1000.0
                kps[c] = project_points(cams[im_id]["cam_K"], T, keypoints_m[int(gt["obj_id"])])
            if masks:
                samples.append(Sample(rgb[..., :3], label_from_masks(masks, classes), kps))
    return samples


def load_recorded_samples(recording: Path, masks_dir: Path, poses_json: Path, class_of_object: dict[int, int],
                          keypoints_m: dict[int, np.ndarray], size: int, margin: float, min_pixels: int,
                          log: logging.Logger, frames: list[int] | None = None) -> list[Sample]:
    """Crops of the recorded frames around each object's rendered mask (``reconstruct``'s
    ``masks/``, label k + 1 = object k; or only the ``frames`` given) with the poses of
    ``poses_json`` (``reconstruct``'s refined ones, same layout): one sample per
    object and frame whose mask holds at least ``min_pixels`` pixels, the crop ``margin`` times
    the mask's box, resized to ``size``. ``class_of_object``: object id -> class;
    ``keypoints_m``: object id -> (P, 3) metres (object frame)."""
    import imageio.v3 as iio

    from stages.geometry.transforms import invert
    from stages.memorization.crops import crop_around_box, crop_image, crop_intrinsics
    from stages.memorization.keypoints import project_points
    from stages.recording.reader import Recording

    rec = Recording(recording)
    poses = json.loads(Path(poses_json).read_text())["objects"]
    files = sorted(Path(masks_dir).glob("*.png"))
    if frames is not None:
        files = [f for f in files if int(f.stem) in set(frames)]
    samples = []
    for frame in rec.frames([int(f.stem) for f in files]):
        labels = iio.imread(Path(masks_dir) / f"{frame.index:06d}.png")
        full = np.zeros_like(labels)
        for obj, c in class_of_object.items():
            full[labels == obj + 1] = c
        for obj, c in class_of_object.items():
            ys, xs = np.nonzero(labels == obj + 1)
            if len(xs) < min_pixels:
                continue
            box = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float)
            crop = crop_around_box(box, margin, size)
            T_cam_obj = invert(frame.T_world_cam) @ np.asarray(poses[str(obj)][frame.index]["T_world_object"])
            kps = {c: project_points(crop_intrinsics(frame.K, crop), T_cam_obj, keypoints_m[obj])}
            rgb = crop_image(frame.rgb, crop, _LINEAR)
            label = crop_image(full, crop, _NEAREST)
            samples.append(Sample(rgb, label, kps))
    log.info("recorded frames: %d samples from %d rendered masks", len(samples), len(files))
    return samples


_LINEAR, _NEAREST = 1, 0  # cv2.INTER_LINEAR, cv2.INTER_NEAREST


def augment(sample: Sample, p: AugmentParams, rng: np.random.Generator) -> Sample:
    """PVNet's augmentations of one sample: a random rotation, zoom and shift about the crop
    centre (image, labels and keypoints alike), then blur and colour jitter of the image."""
    import cv2

    s = sample.rgb.shape[0]
    angle = rng.uniform(-p.rotation_deg, p.rotation_deg)
    zoom = rng.uniform(*p.scale)
    M = cv2.getRotationMatrix2D(((s - 1) / 2, (s - 1) / 2), angle, zoom)
    M[:, 2] += rng.uniform(-p.shift, p.shift, 2) * s
    rgb = cv2.warpAffine(sample.rgb, M, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    label = cv2.warpAffine(sample.label, M, (s, s), flags=cv2.INTER_NEAREST, borderValue=0)
    kps = {c: k @ M[:, :2].T + M[:, 2] for c, k in sample.keypoints.items()}
    if rng.random() < p.blur_probability:
        rgb = cv2.GaussianBlur(rgb, (0, 0), rng.uniform(0.5, 1.5))
    return Sample(jitter_colour(rgb, p, rng), label, kps)


def jitter_colour(rgb: np.ndarray, p: AugmentParams, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter of (H, W, 3) uint8 ``rgb``."""
    import cv2

    img = rgb.astype(np.float32) / 255.0
    img = img * rng.uniform(1 - p.brightness, 1 + p.brightness)
    mean = img.mean()
    img = (img - mean) * rng.uniform(1 - p.contrast, 1 + p.contrast) + mean
    grey = img.mean(axis=2, keepdims=True)
    img = np.clip((img - grey) * rng.uniform(1 - p.saturation, 1 + p.saturation) + grey, 0, 1)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + 360.0 * rng.uniform(-p.hue, p.hue)) % 360.0
    return (cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0 + 0.5).clip(0, 255).astype(np.uint8)


def targets(sample: Sample, classes: int, keypoints: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """PVNet's per-cell targets at output ``stride``: the class of each cell (S/stride, S/stride)
    int64 and unit vectors from the cell's centre to each keypoint, (classes * keypoints * 2,
    S/stride, S/stride) float32, filled in the channels of the cell's own class only."""
    s = sample.label.shape[0] // stride
    label = sample.label[::stride, ::stride][:s, :s].astype(np.int64)
    vertex = np.zeros((classes * keypoints * 2, s, s), np.float32)
    centre = (np.arange(s) * stride + (stride - 1) / 2.0).astype(np.float32)
    gx, gy = np.meshgrid(centre, centre)
    for c, kps in sample.keypoints.items():
        inside = label == c
        if not inside.any():
            continue
        d = kps[:, :, None].astype(np.float32) - np.stack([gx[inside], gy[inside]])[None]  # (P, 2, N)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        base = (c - 1) * keypoints * 2
        vertex[base:base + keypoints * 2][:, inside] = d.reshape(keypoints * 2, -1)
    return label, vertex


def build_training_set(synthetic: Path, recording: Path | None, masks_dir: Path | None, poses_json: Path | None,
                       p, progress: Callable[..., Any], log: logging.Logger, frames: list[int] | None = None):
    """The :class:`~stages.memorization.training.TrainingSet` of ``train_pvnet``: classes and
    keypoints from the synthetic set's ``objects.json`` and ``models/`` (mm, converted to
    metres), its images, and (when ``p.sources`` asks for them and the paths are given) the
    recorded frames' crops (of ``frames`` only, when given). ``p``:
    :class:`~stages.memorization.training.PVNetParams`."""
    from stages.memorization.bop import load_model_ply
    from stages.memorization.keypoints import surface_keypoints
    from stages.memorization.training import TrainingSet

    synthetic = Path(synthetic)
    desc = json.loads((synthetic / "objects.json").read_text())
    entries = sorted(desc["objects"], key=lambda o: o["obj_id"])
    classes = [int(o["obj_id"]) for o in entries]
    keypoints = {}
    for o in entries:
        mesh = load_model_ply(synthetic / o["mesh"])
        if len(mesh.vertices) < p.keypoints:
            raise ValueError(f"object {o['object']}: its model {o['mesh']} has {len(mesh.vertices)} vertices")
        keypoints[int(o["obj_id"])] = surface_keypoints(np.asarray(mesh.vertices) / 1000.0, p.keypoints)
    class_of_obj = {obj_id: c for c, obj_id in enumerate(classes, start=1)}
    syn = load_synthetic_samples(synthetic, class_of_obj, keypoints, progress) if p.sources != "recorded" else []
    rec = []
    if p.sources != "synthetic" and recording is not None:
        rec = load_recorded_samples(recording, masks_dir, poses_json,
                                    {int(o["object"]): class_of_obj[int(o["obj_id"])] for o in entries},
                                    {int(o["object"]): keypoints[int(o["obj_id"])] for o in entries},
                                    int(desc["image_size"]), p.recorded_margin, p.recorded_min_pixels, log, frames)
    log.info("training set: %d synthetic and %d recorded samples, classes %s", len(syn), len(rec), classes)
    return TrainingSet(classes, keypoints, syn, rec)
