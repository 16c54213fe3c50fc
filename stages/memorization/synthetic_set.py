"""The synthetic training set (the paper's Sec. III-C: "we render the reconstructed objects at
poses sampled over 30 hemispheres of different radii, with in-plane rotation, on random
backgrounds"), written in the BOP layout.

Per reconstructed object (``mesh``'s ``object_<id>.ply``, BOP obj_id = id + 1),
``images_per_object`` object-centred crops (:mod:`stages.memorization.synthetic_images`), as
one BOP scene ``train_synt/<obj_id>/``: ``rgb/``, ``depth/``, ``mask/`` and ``mask_visib/``
(ground-truth index 0 = the target, then its occluder), ``scene_camera.json`` (each image's
crop intrinsics), ``scene_gt.json`` and ``scene_gt_info.json``. ``models/`` holds the meshes in
mm with ``models_info.json`` (diameter, extents, symmetries found on the coloured mesh), and
``objects.json`` the obj_id of each object, the real camera and the crop size.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from stages.memorization.synthesis_params import SynthesizeParams, check_lengths
from stages.memorization.synthetic_images import ImageMaker, ObjectModel, SyntheticImage

DEPTH_SCALE = 0.1  # BOP depth PNGs: stored value * 0.1 = millimetres
MIN_DIAMETER_M = 0.01  # a smaller mesh is no object to learn (a failed reconstruction)
_BOX_POINTS = 4096  # vertices kept for an object's projected box
_MESH_FILE = re.compile(r"^object_(\d+)\.ply$")

_LOG = logging.getLogger(__name__)


def obj_id_of(object_id: int) -> int:
    """BOP's obj_id (from 1) of the pipeline's object id (from 0)."""
    return int(object_id) + 1


def load_meshes(meshes_dir: Path, expected: list[int] | None = None) -> dict[int, Any]:
    """{object id: trimesh.Trimesh} of ``meshes_dir/object_<id>.ply`` (object frame, metres,
    vertex colours). ValueError naming the object and file for a missing (an ``expected`` id
    without a file), unreadable or empty mesh, or one below 1 cm across."""
    import trimesh

    meshes_dir = Path(meshes_dir)
    found = {int(m.group(1)): meshes_dir / m.group(0) for p in sorted(meshes_dir.glob("object_*.ply"))
             if (m := _MESH_FILE.match(p.name))}
    for object_id in expected or []:
        if object_id not in found:
            raise ValueError(f"object {object_id}: its mesh {meshes_dir / f'object_{object_id}.ply'} is missing")
    if not found:
        raise ValueError(f"no object meshes (object_<id>.ply) in {meshes_dir}")
    meshes = {}
    for object_id, path in sorted(found.items()):
        try:
            mesh = trimesh.load(path, file_type="ply", force="mesh", process=False)
        except Exception as err:  # trimesh raises many kinds on a damaged file
            raise ValueError(f"object {object_id}: its mesh {path} could not be read ({err})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
            raise ValueError(f"object {object_id}: its mesh {path} is empty (no faces)")
        extent = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
        if extent < MIN_DIAMETER_M:
            raise ValueError(f"object {object_id}: its mesh {path} is {extent * 100:.2f} cm across, "
                             f"below {MIN_DIAMETER_M * 100:.0f} cm: no object to render a training set of")
        meshes[object_id] = mesh
    return meshes


def object_ups(poses_json: Path) -> dict[int, np.ndarray]:
    """{object id: (3,) the world's up in the object frame at the first frame} from a
    ``poses.json`` (docs/formats.md): R_world_object^T e_z."""
    data = json.loads(Path(poses_json).read_text())
    out = {}
    for key, entries in data.get("objects", {}).items():
        if entries:
            R = np.asarray(entries[0]["T_world_object"], dtype=np.float64)[:3, :3]
            out[int(key)] = R.T @ np.array([0.0, 0.0, 1.0])
    return out


def object_model(mesh, up: np.ndarray | None = None) -> ObjectModel:
    """The :class:`ObjectModel` of a mesh (metres): its box centre, radius around it, a fixed
    subset of at most 4096 vertices, and ``up`` (3,) (default +z)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    step = max(1, len(v) // _BOX_POINTS)
    return ObjectModel(points=v[::step], centre=centre, radius_m=float(np.linalg.norm(v - centre, axis=1).max()),
                       up=np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64))


def write_image(scene_dir: Path, im_id: int, image: SyntheticImage) -> list[dict]:
    """The image's rgb, depth and masks files; -> its scene_gt_info entries."""
    import cv2

    from stages.memorization import bop

    path = bop.image_file(scene_dir, "rgb", im_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image.rgb[..., ::-1])
    bop.write_depth(bop.image_file(scene_dir, "depth", im_id), image.depth, DEPTH_SCALE)
    infos = []
    for k, (mask, visible) in enumerate(zip(image.masks, image.visible)):
        bop.write_mask(bop.image_file(scene_dir, "mask", im_id, k), mask)
        bop.write_mask(bop.image_file(scene_dir, "mask_visib", im_id, k), visible)
        infos.append(bop.gt_info(mask, visible, image.depth > 0))
    return infos


def synthesize_object(maker: ImageMaker, obj_id: int, n: int, scene_dir: Path, seed: int,
                      progress: Callable = lambda it, **kw: it) -> tuple[dict, list[SyntheticImage]]:
    """``n`` images of ``obj_id`` as the BOP scene ``scene_dir``; -> (its metrics, the first
    ``preview_images`` images)."""
    from stages.memorization import bop
    from stages.memorization.viewpoints import sample_views

    rng = np.random.default_rng([int(seed), int(obj_id)])
    model = maker.models[obj_id]
    views = sample_views(n, model.centre, maker.p, rng, up=model.up)
    cameras, gts, infos, kept = {}, {}, {}, []
    visib, occluded, sources = [], 0, {}
    for im_id in progress(range(n), desc=f"synthesize object {obj_id - 1}", unit="img", total=n):
        image = maker.make(obj_id, views[im_id], rng)
        cameras[im_id] = {"cam_K": image.K, "depth_scale": DEPTH_SCALE}
        gts[im_id] = [{"obj_id": k, "cam_R_m2c": T[:3, :3], "cam_t_m2c": T[:3, 3] * 1000.0}
                      for k, T in zip(image.obj_ids, image.poses)]
        infos[im_id] = write_image(scene_dir, im_id, image)
        visib.append(infos[im_id][0]["visib_fract"])
        occluded += len(image.obj_ids) > 1
        sources[image.background] = sources.get(image.background, 0) + 1
        if len(kept) < maker.p.preview_images:
            kept.append(image)
    bop.write_scene_camera(scene_dir / "scene_camera.json", cameras)
    bop.write_scene_gt(scene_dir / "scene_gt.json", gts)
    bop.write_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
    metrics = {"images": n, "visib_fract_mean": float(np.mean(visib)) if visib else 0.0,
               "occluded_share": occluded / n if n else 0.0, "backgrounds": dict(sorted(sources.items()))}
    return metrics, kept


def write_models(meshes: dict[int, Any], out_dir: Path, log: logging.Logger = _LOG) -> dict[int, dict]:
    """``models/obj_%06d.ply`` (mm) and ``models/models_info.json`` of ``meshes`` ({object id:
    mesh in metres}); -> {object id: {"symmetries_discrete": n, "symmetries_continuous": n}}."""
    from stages.memorization import bop
    from stages.memorization.models_info import detect_symmetries, model_info, symmetries_in_mm

    infos, found = {}, {}
    for object_id, mesh in sorted(meshes.items()):
        obj_id = obj_id_of(object_id)
        bop.write_model_ply(Path(out_dir) / "models" / f"obj_{obj_id:06d}.ply", mesh)
        discrete, continuous = symmetries_in_mm(*detect_symmetries(mesh))
        infos[obj_id] = model_info(np.asarray(mesh.vertices) * 1000.0, discrete, continuous)
        found[object_id] = {"symmetries_discrete": len(discrete), "symmetries_continuous": len(continuous)}
        log.info("object %d (obj_id %d): diameter %.1f mm, %d discrete and %d continuous symmetries", object_id,
                 obj_id, infos[obj_id]["diameter"], len(discrete), len(continuous))
    bop.write_models_info(Path(out_dir) / "models" / "models_info.json", infos)
    return found


def build_synthetic_set(meshes: dict[int, Any], K: np.ndarray, image_wh: tuple[int, int], backgrounds,
                        params: SynthesizeParams, out_dir: Path, ups: dict[int, np.ndarray] | None = None,
                        progress: Callable = lambda it, **kw: it,
                        log: logging.Logger = _LOG) -> tuple[dict, dict[int, list[SyntheticImage]]]:
    """The synthetic set of ``meshes`` ({object id: trimesh.Trimesh, metres, vertex colours})
    for the real camera ``K`` (3, 3) of ``image_wh`` (width, height) px, over ``backgrounds``
    (a :class:`~stages.memorization.backgrounds.Backgrounds` of size ``params.image_size``),
    into ``out_dir`` (created); ``ups``: {object id: (3,) the world's up in its frame}
    (default +z). -> (metrics, {object id: the first images, for a preview})."""
    from stages.memorization.rendering import MeshRenderer, simplified

    check_lengths(params)
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ups = ups or {}
    symmetries = write_models(meshes, out_dir, log)
    models = {obj_id_of(i): object_model(m, ups.get(i)) for i, m in meshes.items()}
    metrics: dict[str, Any] = {"objects": {}}
    previews = {}
    render_meshes = {obj_id_of(i): simplified(m, params.render_faces) for i, m in meshes.items()}
    with MeshRenderer(render_meshes, params.image_size) as renderer:
        maker = ImageMaker(models, renderer, K, image_wh, params, backgrounds)
        for object_id in sorted(meshes):
            obj_id = obj_id_of(object_id)
            scene = out_dir / "train_synt" / f"{obj_id:06d}"
            m, previews[object_id] = synthesize_object(maker, obj_id, params.images_per_object, scene, params.seed,
                                                       progress)
            m.update(symmetries[object_id])
            metrics["objects"][str(object_id)] = m
            log.info("object %d: %d images, mean visible share %.2f, %.0f%% occluded", object_id, m["images"],
                     m["visib_fract_mean"], 100 * m["occluded_share"])
    desc = {"objects": [{"obj_id": obj_id_of(i), "object": int(i), "mesh": f"models/obj_{obj_id_of(i):06d}.ply"}
                        for i in sorted(meshes)],
            "camera": {"K": np.asarray(K, dtype=np.float64).tolist(), "width": int(image_wh[0]),
                       "height": int(image_wh[1])},
            "image_size": int(params.image_size)}
    (out_dir / "objects.json").write_text(json.dumps(desc, indent=2))
    metrics["images"] = sum(m["images"] for m in metrics["objects"].values())
    metrics["seconds"] = round(time.perf_counter() - t0, 2)
    return metrics, previews


def synthesize(meshes_dir: Path, recording_path: Path, masks_dir: Path, poses_dir: Path, params: SynthesizeParams,
               out_dir: Path, preview_path: Path, progress: Callable = lambda it, **kw: it,
               log: logging.Logger = _LOG) -> dict:
    """The stage's work: the meshes of ``meshes_dir``, the camera of the recording, backgrounds
    from its frames (objects cut out by ``masks_dir``'s rendered masks), the hemispheres' axis
    from ``poses_dir/poses.json``; writes the set to ``out_dir`` and a grid of images to
    ``preview_path``. -> metrics."""
    from stages.memorization.backgrounds import Backgrounds, folder_images, recorded_backgrounds
    from stages.memorization.synthetic_preview import write_preview
    from stages.recording.reader import Recording

    check_lengths(params)
    poses_json = Path(poses_dir) / "poses.json"
    ups = object_ups(poses_json)
    meshes = load_meshes(meshes_dir, expected=sorted(ups))
    recording = Recording(recording_path)
    K, image_wh = recording.K, recording.image_size
    recorded = []
    if params.background_mix[0] > 0:
        recorded = recorded_backgrounds(recording_path, masks_dir, params.background_frames,
                                        params.background_dilation_px, progress)
    folder = folder_images(params.background_dir)
    backgrounds = Backgrounds(params.image_size, recorded, folder, params.background_mix, params.background_window,
                              params.seed)
    log.info("backgrounds: %d recorded frames, %d folder images, shares %s", len(recorded), len(folder),
             np.round(backgrounds.shares, 3).tolist())
    metrics, previews = build_synthetic_set(meshes, K, image_wh, backgrounds, params, out_dir, ups, progress, log)
    write_preview(previews, preview_path)
    return metrics
