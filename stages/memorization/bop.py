"""The BOP dataset layout (Hodan et al., "BOP: Benchmark for 6D Object Pose Estimation", and
the format page of the BOP toolkit, github.com/thodan/bop_toolkit): per-scene JSON files,
masks, depth PNGs, object models, models_info.json and the BOP19 results CSV.

BOP's units, not this project's: translations and model coordinates in millimetres, depth PNGs
as uint16 values that give millimetres when multiplied by the image's ``depth_scale``. JSON keys
are image (or object) ids written as strings of ints; rotations are 3x3 matrices written
row-major as 9 numbers. Everything read back comes as numpy float64 arrays; any malformed entry
raises a ValueError that names the file and the key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

_MASK_KINDS = ("mask", "mask_visib")


def image_file(scene_dir: Path, kind: str, im_id: int, gt_index: int | None = None, ext: str = "png") -> Path:
    """``scene_dir/kind/000012.png``; for ``mask``/``mask_visib`` with ``gt_index`` (the
    object's index in the image's scene_gt list) ``scene_dir/kind/000012_000003.png``."""
    if gt_index is not None:
        if kind not in _MASK_KINDS:
            raise ValueError(f"a gt_index names an object's mask, not a {kind!r} image")
        return Path(scene_dir) / kind / f"{int(im_id):06d}_{int(gt_index):06d}.{ext}"
    return Path(scene_dir) / kind / f"{int(im_id):06d}.{ext}"


# ---------------------------------------------------------------------------- JSON plumbing


def _plain(value: Any) -> Any:
    """``value`` with numpy arrays and scalars turned into JSON's lists and numbers (arrays
    flattened row-major, as BOP writes matrices)."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.reshape(-1).tolist()]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return value


def _write_json(path: Path, data: dict[int, Any]) -> None:
    """One line per id, ids ascending: small diffs, and Python's float repr round-trips exactly."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    items = sorted((int(k), v) for k, v in data.items())
    lines = [f"  {json.dumps(str(k))}: {json.dumps(_plain(v), allow_nan=False)}" for k, v in items]
    path.write_text("{\n" + ",\n".join(lines) + ("\n}\n" if lines else "}\n"))


def _read_json(path: Path) -> dict[int, Any]:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object keyed by id, got {type(data).__name__}")
    out = {}
    for key, value in data.items():
        try:
            out[int(key)] = value
        except ValueError:
            raise ValueError(f"{path}: key {key!r} is not an integer id") from None
    return out


def _array(path: Path, where: str, entry: Any, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """``entry[key]`` as a float64 array of ``shape``, or a ValueError naming the file and key."""
    if not isinstance(entry, dict) or key not in entry:
        raise ValueError(f"{path}: {where} has no {key!r}")
    try:
        arr = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {where}: {key!r} is not a list of numbers") from None
    if arr.size != int(np.prod(shape)):
        raise ValueError(f"{path}: {where}: {key!r} has {arr.size} numbers, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: {where}: {key!r} is not finite")
    return arr.reshape(shape)


def _number(path: Path, where: str, entry: Any, key: str, kind: type = float) -> Any:
    if not isinstance(entry, dict) or key not in entry:
        raise ValueError(f"{path}: {where} has no {key!r}")
    value = entry[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and value != int(value)):
        expected = "an integer" if kind is int else "a number"
        raise ValueError(f"{path}: {where}: {key!r} is {value!r}, expected {expected}")
    return kind(value)


def _checked(what: str, key: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    if value is None:
        raise ValueError(f"{what}: no {key!r}")
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != int(np.prod(shape)) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: {key!r} must be {shape} finite numbers, got shape {arr.shape}")
    return arr.reshape(shape)


# ---------------------------------------------------------------------------- scene files


def write_scene_camera(path: Path, cameras: dict[int, dict]) -> None:
    """scene_camera.json: per image id, ``cam_K`` (3, 3) px, ``depth_scale`` (depth in mm =
    stored value * depth_scale), optionally ``cam_R_w2c`` (3, 3) and ``cam_t_w2c`` (3,) mm.
    Other keys (BOP's ``view_level``, ...) are written as they are."""
    out = {}
    for im_id, cam in cameras.items():
        what = f"{path}: camera of image {im_id}"
        if "cam_K" not in cam or "depth_scale" not in cam:
            raise ValueError(f"{what}: needs 'cam_K' and 'depth_scale'")
        entry = dict(cam)
        entry["cam_K"] = _checked(what, "cam_K", cam["cam_K"], (3, 3))
        entry["depth_scale"] = float(cam["depth_scale"])
        if "cam_R_w2c" in cam:
            entry["cam_R_w2c"] = _checked(what, "cam_R_w2c", cam["cam_R_w2c"], (3, 3))
        if "cam_t_w2c" in cam:
            entry["cam_t_w2c"] = _checked(what, "cam_t_w2c", cam["cam_t_w2c"], (3,))
        out[int(im_id)] = entry
    _write_json(path, out)


def read_scene_camera(path: Path) -> dict[int, dict]:
    """scene_camera.json -> {im_id: {"cam_K": (3, 3), "depth_scale": float, and where present
    "cam_R_w2c": (3, 3), "cam_t_w2c": (3,) mm, other keys as stored}}."""
    out = {}
    for im_id, entry in _read_json(path).items():
        where = f"image {im_id}"
        cam = dict(entry) if isinstance(entry, dict) else {}
        cam["cam_K"] = _array(path, where, entry, "cam_K", (3, 3))
        cam["depth_scale"] = _number(path, where, entry, "depth_scale")
        if "cam_R_w2c" in cam:
            cam["cam_R_w2c"] = _array(path, where, entry, "cam_R_w2c", (3, 3))
        if "cam_t_w2c" in cam:
            cam["cam_t_w2c"] = _array(path, where, entry, "cam_t_w2c", (3,))
        out[im_id] = cam
    return out


def write_scene_gt(path: Path, gts: dict[int, list[dict]]) -> None:
    """scene_gt.json: per image id, a list of ``{"obj_id": int, "cam_R_m2c": (3, 3),
    "cam_t_m2c": (3,) mm}`` (the model-to-camera pose of each annotated object)."""
    out = {}
    for im_id, objects in gts.items():
        entries = []
        for i, gt in enumerate(objects):
            what = f"{path}: image {im_id}, object {i}"
            if "obj_id" not in gt:
                raise ValueError(f"{what}: no 'obj_id'")
            entries.append({"cam_R_m2c": _checked(what, "cam_R_m2c", gt.get("cam_R_m2c"), (3, 3)),
                            "cam_t_m2c": _checked(what, "cam_t_m2c", gt.get("cam_t_m2c"), (3,)),
                            "obj_id": int(gt["obj_id"])})
        out[int(im_id)] = entries
    _write_json(path, out)


def read_scene_gt(path: Path) -> dict[int, list[dict]]:
    """scene_gt.json -> {im_id: [{"obj_id": int, "cam_R_m2c": (3, 3), "cam_t_m2c": (3,) mm}]}."""
    out = {}
    for im_id, entries in _read_json(path).items():
        if not isinstance(entries, list):
            raise ValueError(f"{path}: image {im_id} is not a list of objects")
        out[im_id] = [{"obj_id": _number(path, f"image {im_id}, object {i}", e, "obj_id", int),
                       "cam_R_m2c": _array(path, f"image {im_id}, object {i}", e, "cam_R_m2c", (3, 3)),
                       "cam_t_m2c": _array(path, f"image {im_id}, object {i}", e, "cam_t_m2c", (3,))}
                      for i, e in enumerate(entries)]
    return out


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1]


def gt_info(mask_all: np.ndarray, mask_visib: np.ndarray, depth_valid: np.ndarray | None = None) -> dict:
    """A scene_gt_info entry from an object's full silhouette ``mask_all`` (H, W) bool and its
    visible part ``mask_visib`` (H, W) bool: ``bbox_obj`` and ``bbox_visib`` ([x, y, w, h] px,
    [-1, -1, -1, -1] when empty), ``px_count_all``, ``px_count_valid``, ``px_count_visib`` and
    ``visib_fract`` (visib / all, 0 when nothing of the object is in the image).

    ``px_count_valid`` follows BOP: silhouette pixels with a valid depth measurement
    (``depth_valid`` (H, W) bool, e.g. depth > 0); without ``depth_valid`` every pixel counts
    as valid, so it equals ``px_count_all``. BOP's silhouette may reach beyond the image; here
    it is cut to the image."""
    mask_all = np.asarray(mask_all, dtype=bool)
    mask_visib = np.asarray(mask_visib, dtype=bool)
    if mask_all.ndim != 2 or mask_all.shape != mask_visib.shape:
        raise ValueError(f"mask_all {mask_all.shape} and mask_visib {mask_visib.shape} must be the same (H, W)")
    if depth_valid is not None:
        depth_valid = np.asarray(depth_valid, dtype=bool)
        if depth_valid.shape != mask_all.shape:
            raise ValueError(f"depth_valid {depth_valid.shape} must be {mask_all.shape}")
    n_all, n_visib = int(mask_all.sum()), int(mask_visib.sum())
    n_valid = n_all if depth_valid is None else int((mask_all & depth_valid).sum())
    return {"bbox_obj": _bbox(mask_all), "bbox_visib": _bbox(mask_visib), "px_count_all": n_all,
            "px_count_valid": n_valid, "px_count_visib": n_visib,
            "visib_fract": float(n_visib / n_all) if n_all > 0 else 0.0}


_GT_INFO_COUNTS = ("px_count_all", "px_count_valid", "px_count_visib")


def write_scene_gt_info(path: Path, infos: dict[int, list[dict]]) -> None:
    """scene_gt_info.json: per image id, one ``gt_info`` entry per object, in scene_gt's order."""
    _write_json(path, {int(k): list(v) for k, v in infos.items()})


def read_scene_gt_info(path: Path) -> dict[int, list[dict]]:
    """scene_gt_info.json -> {im_id: [{"bbox_obj": [x, y, w, h], "bbox_visib": [...],
    "px_count_*": int, "visib_fract": float}]} (ints and floats, as gt_info gives them)."""
    out = {}
    for im_id, entries in _read_json(path).items():
        if not isinstance(entries, list):
            raise ValueError(f"{path}: image {im_id} is not a list of objects")
        infos = []
        for i, e in enumerate(entries):
            where = f"image {im_id}, object {i}"
            info = {key: [int(v) for v in _array(path, where, e, key, (4,))] for key in ("bbox_obj", "bbox_visib")}
            info.update({key: _number(path, where, e, key, int) for key in _GT_INFO_COUNTS})
            info["visib_fract"] = _number(path, where, e, "visib_fract")
            infos.append(info)
        out[im_id] = infos
    return out


# ---------------------------------------------------------------------------- images


def write_mask(path: Path, mask: np.ndarray) -> None:
    """A (H, W) bool mask as a uint8 PNG of 0 and 255 (OpenCV's PNG writer: the fastest here)."""
    import cv2

    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"{path}: a mask is (H, W), got {mask.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.where(mask.astype(bool), 255, 0).astype(np.uint8)):
        raise OSError(f"{path}: the mask could not be written")


def read_mask(path: Path) -> np.ndarray:
    """A mask PNG -> (H, W) bool (any non-zero value is inside)."""
    import imageio.v3 as iio

    img = iio.imread(path)
    if img.ndim == 3:  # a mask saved with colour channels
        img = img[..., :3].max(axis=2)
    return img > 0


def write_depth(path: Path, depth_m: np.ndarray, depth_scale: float) -> None:
    """A (H, W) depth map in metres as BOP's uint16 PNG: round(depth_mm / depth_scale), 0 (no
    depth) where the depth is NaN, infinite, not positive or beyond what uint16 holds."""
    import cv2

    if not depth_scale > 0:
        raise ValueError(f"{path}: depth_scale must be positive, got {depth_scale}")
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"{path}: a depth map is (H, W), got {depth.shape}")
    with np.errstate(invalid="ignore"):
        stored = np.round(depth * 1000.0 / depth_scale)
        ok = np.isfinite(stored) & (depth > 0) & (stored <= np.iinfo(np.uint16).max)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.where(ok, stored, 0).astype(np.uint16)):
        raise OSError(f"{path}: the depth could not be written")


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """BOP's uint16 depth PNG -> (H, W) float32 metres, NaN where the stored value is 0."""
    import imageio.v3 as iio

    stored = iio.imread(path)
    if stored.ndim != 2:
        raise ValueError(f"{path}: a depth PNG has one channel, got shape {stored.shape}")
    depth = stored.astype(np.float64) * (float(depth_scale) / 1000.0)
    return np.where(stored > 0, depth, np.nan).astype(np.float32)


# ---------------------------------------------------------------------------- models


def write_model_ply(path: Path, mesh) -> None:
    """An object model (a trimesh.Trimesh in metres, in its object frame) as BOP's binary PLY
    in millimetres, with vertex normals and, where the mesh has them, vertex colours (a
    texture is baked into vertex colours)."""
    model = mesh.copy()
    if model.visual is not None and model.visual.kind == "texture":
        model.visual = model.visual.to_color()
    model.apply_scale(1000.0)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(model.export(file_type="ply", encoding="binary", vertex_normal=True))


def load_model_ply(path: Path):
    """A BOP model PLY -> trimesh.Trimesh in millimetres, as stored (vertex order kept)."""
    import trimesh

    mesh = trimesh.load(Path(path), file_type="ply", process=False, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: not a triangle mesh")
    return mesh


def write_models_info(path: Path, infos: dict[int, dict]) -> None:
    """models_info.json: per obj_id, a ``models_info.model_info`` entry (mm); symmetries may be
    given as (4, 4) arrays (written flattened) or as the flat lists model_info gives."""
    _write_json(path, {int(k): v for k, v in infos.items()})


def read_models_info(path: Path) -> dict[int, dict]:
    """models_info.json -> {obj_id: {"diameter", "min_x", ..., "size_z": float (mm),
    "symmetries_discrete": [(4, 4)] (translation mm), "symmetries_continuous": [{"axis": (3,),
    "offset": (3,) mm}]}} (the symmetry keys only where the file has them)."""
    out = {}
    for obj_id, entry in _read_json(path).items():
        where = f"object {obj_id}"
        info = {key: _number(path, where, entry, key)
                for key in ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")}
        if "symmetries_discrete" in entry:
            info["symmetries_discrete"] = [_array(path, f"{where}, discrete symmetry {i}", {"T": s}, "T", (4, 4))
                                           for i, s in enumerate(entry["symmetries_discrete"])]
        if "symmetries_continuous" in entry:
            info["symmetries_continuous"] = [
                {"axis": _array(path, f"{where}, continuous symmetry {i}", s, "axis", (3,)),
                 "offset": _array(path, f"{where}, continuous symmetry {i}", s, "offset", (3,))}
                for i, s in enumerate(entry["symmetries_continuous"])]
        out[obj_id] = info
    return out


# ---------------------------------------------------------------------------- results CSV

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class PoseResult:
    """One pose estimate in the BOP19 results format: ``R`` (3, 3) model-to-camera rotation,
    ``t_mm`` (3,) translation in mm, ``time_s`` the image's run time in seconds (-1 unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_mm: np.ndarray
    time_s: float = -1.0


def _numbers(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1))


def write_results_csv(path: Path, results: list[PoseResult]) -> None:
    """BOP19 results CSV: the header ``scene_id,im_id,obj_id,score,R,t,time``, then one row per
    estimate with R as 9 space-separated numbers row-major and t as 3 in mm. Numbers are written
    with Python's shortest round-tripping repr, so reading gives back the same floats."""
    rows = [RESULTS_HEADER]
    for i, r in enumerate(results):
        R = _checked(f"{path}: result {i}", "R", r.R, (3, 3))
        t = _checked(f"{path}: result {i}", "t_mm", r.t_mm, (3,))
        rows.append(f"{int(r.scene_id)},{int(r.im_id)},{int(r.obj_id)},{float(r.score)!r},"
                    f"{_numbers(R)},{_numbers(t)},{float(r.time_s)!r}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("\n".join(rows) + "\n")


def read_results_csv(path: Path) -> list[PoseResult]:
    """A BOP19 results CSV -> its PoseResults, in the file's order."""
    lines = [line.strip() for line in Path(path).read_text().splitlines()]
    lines = [line for line in lines if line]
    if not lines or lines[0].replace(" ", "") != RESULTS_HEADER:
        raise ValueError(f"{path}: the first line must be {RESULTS_HEADER!r}")
    out = []
    for n, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        if len(fields) != 7:
            raise ValueError(f"{path}: line {n} has {len(fields)} fields, expected 7 ({RESULTS_HEADER})")
        try:
            scene_id, im_id, obj_id = (int(f) for f in fields[:3])
            score, time_s = float(fields[3]), float(fields[6])
            R = np.array([float(v) for v in fields[4].split()], dtype=np.float64)
            t = np.array([float(v) for v in fields[5].split()], dtype=np.float64)
        except ValueError as err:
            raise ValueError(f"{path}: line {n}: {err}") from None
        if R.size != 9 or t.size != 3:
            raise ValueError(f"{path}: line {n}: 'R' needs 9 numbers and 't' 3, got {R.size} and {t.size}")
        out.append(PoseResult(scene_id, im_id, obj_id, score, R.reshape(3, 3), t, time_s))
    return out
