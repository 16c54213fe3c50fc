"""Recognising the memorized objects in every image of a test recording (``estimate_pose``'s
work): detection, keypoint voting, PnP and ICP per object and image; the poses before and
after ICP as JSON and as BOP results CSVs; a picture per image with the estimated 3D boxes."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stages.memorization.pose_estimation import EstimateParams


@dataclass
class MemorizedObject:
    """What estimation knows of one object: its BOP ``obj_id``, the network's class, keypoints
    (P, 3) m and surface samples (N, 3) m for ICP (object frame), its box corners (8, 3) m."""

    obj_id: int
    cls: int
    keypoints: np.ndarray
    surface: np.ndarray
    corners: np.ndarray


def load_memorized_objects(model_info: dict, models_dir: Path, surface_points: int) -> dict[int, MemorizedObject]:
    """{class: MemorizedObject} from the network's ``model.json`` description and the BOP
    ``models_dir`` (obj_%06d.ply, mm) the synthetic set was rendered from."""
    import trimesh

    from stages.memorization.bop import load_model_ply
    from stages.memorization.keypoints import box_corners

    out = {}
    for c, obj_id in enumerate(model_info["classes"], start=1):
        path = Path(models_dir) / f"obj_{obj_id:06d}.ply"
        mesh = load_model_ply(path)
        if len(mesh.faces) == 0:
            raise ValueError(f"object obj_id {obj_id}: the model {path} has no faces")
        mesh.apply_scale(0.001)
        surface = np.asarray(trimesh.sample.sample_surface_even(mesh, surface_points, seed=0)[0])
        out[c] = MemorizedObject(obj_id, c, np.asarray(model_info["keypoints_m"][str(obj_id)]), surface,
                                 box_corners(np.asarray(mesh.vertices)))
    return out


def estimate_image(model, objects: dict[int, MemorizedObject], rgb: np.ndarray, depth: np.ndarray | None,
                   K: np.ndarray, size: int, p: EstimateParams, device) -> list[dict]:
    """Every memorized object found in one image: dicts with ``obj_id``, ``score``,
    ``T_cam_object_rgb`` (PnP) and ``T_cam_object_icp`` (after ICP; the PnP pose when ICP was
    skipped), ``icp`` (the ICP report), ``keypoint_inliers`` and ``seconds``. ``depth`` (H, W)
    m or None (no ICP)."""
    from stages.memorization.crops import uncrop_points
    from stages.memorization.pose_estimation import (detect_objects, look_closer, mask_in_image, refine_by_icp,
                                                     solve_pnp)
    from stages.memorization.voting import vote_keypoints

    t0 = time.perf_counter()
    boxes = detect_objects(model, rgb, p, device)
    t_detect = time.perf_counter() - t0
    found = []
    for c, box in sorted(boxes.items()):
        t1 = time.perf_counter()
        closer = look_closer(model, rgb, c, box, size, p, device)
        if closer is None or c not in objects:
            continue
        det, pixels, vectors = closer
        votes = vote_keypoints(pixels, vectors, p.voting)
        uv = uncrop_points(np.array([v.point for v in votes]), det.crop)
        T = solve_pnp(objects[c].keypoints, uv, K)
        if T is None:
            continue
        T_icp, report = T, {"used": False, "reason": "no depth in the recording"}
        if p.icp and depth is not None:
            T_icp, report = refine_by_icp(T, objects[c].surface, depth, mask_in_image(det, depth.shape), K, p)
        found.append({"obj_id": objects[c].obj_id, "score": round(det.score, 4), "T_cam_object_rgb": T.tolist(),
                      "T_cam_object_icp": T_icp.tolist(), "icp": report,
                      "keypoint_inliers": [round(v.inlier_share, 3) for v in votes],
                      "seconds": round(time.perf_counter() - t1 + t_detect / max(len(boxes), 1), 4)})
    return found


def bop_image_ids(events: list[dict], n_frames: int) -> list[tuple[int, int]]:
    """(scene_id, im_id) of each frame from the recording's ``test_image`` events (in frame
    order); a recording without them (a user's own bag) is one scene, im_id = frame index."""
    ids = [(int(e["scene_id"]), int(e["im_id"])) for e in events if e.get("event") == "test_image"]
    return ids if len(ids) == n_frames else [(0, i) for i in range(n_frames)]


def draw_boxes(rgb: np.ndarray, K: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray, tuple]],
               labels: list[str] = ()) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 with 3D boxes drawn over it: each (corners (8, 3) m, T_cam_obj,
    colour (r, g, b)), like the paper's Fig. 9; ``labels`` written at the top left."""
    import cv2

    from stages.memorization.keypoints import BOX_EDGES, project_points

    out = np.ascontiguousarray(rgb.copy())
    for corners, T, colour in boxes:
        if T[2, 3] <= 0:
            continue
        uv = np.round(project_points(np.asarray(K), np.asarray(T), corners)).astype(int)
        for a, b in BOX_EDGES:
            cv2.line(out, tuple(map(int, uv[a])), tuple(map(int, uv[b])), colour, 1, cv2.LINE_AA)
    for i, text in enumerate(labels):
        cv2.putText(out, text, (4, 14 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def estimate_recording(weights_dir: Path, models_dir: Path, recording: Path, p: EstimateParams,
                       out_dir: Path, progress: Callable[..., Any], log: logging.Logger) -> dict:
    """Estimate every memorized object's pose in every frame of ``recording``; writes
    ``out_dir/poses.json``, ``out_dir/bop/results_rgb.csv`` and ``results_icp.csv`` (the
    frames of the models in ``models_dir``) and ``out_dir/previews/<scene>_<im>.png``.
    Returns the metrics: images, objects found per image, seconds per image."""
    import imageio.v3 as iio
    import torch

    from stages.memorization.bop import PoseResult, write_results_csv
    from stages.memorization.training import load_model
    from stages.recording.reader import Recording

    if p.threads > 0:
        torch.set_num_threads(p.threads)
    model, info = load_model(weights_dir, p.device)
    objects = load_memorized_objects(info, models_dir, p.model_points)
    rec = Recording(recording)
    ids = bop_image_ids(rec.poke_events(), len(rec))
    (out_dir / "previews").mkdir(parents=True, exist_ok=True)
    images, rows_rgb, rows_icp, seconds = [], [], [], []
    for frame in progress(rec.frames(), total=len(rec), desc="estimate poses", unit="img"):
        t0 = time.perf_counter()
        found = estimate_image(model, objects, frame.rgb, frame.depth, frame.K, info["image_size"], p, p.device)
        seconds.append(time.perf_counter() - t0)
        scene_id, im_id = ids[frame.index]
        images.append({"frame": frame.index, "scene_id": scene_id, "im_id": im_id, "objects": found})
        for f in found:
            for rows, key in ((rows_rgb, "T_cam_object_rgb"), (rows_icp, "T_cam_object_icp")):
                T = np.asarray(f[key])
                rows.append(PoseResult(scene_id, im_id, f["obj_id"], f["score"], T[:3, :3], T[:3, 3] * 1000.0,
                                       f["seconds"]))
        by_obj = {o.obj_id: o for o in objects.values()}
        boxes = [(by_obj[f["obj_id"]].corners, np.asarray(f["T_cam_object_icp"]), (0, 255, 0)) for f in found]
        iio.imwrite(out_dir / "previews" / f"{scene_id:06d}_{im_id:06d}.png",
                    draw_boxes(frame.rgb, frame.K, boxes, [f"estimated (after ICP): {len(found)} objects"]))
    (out_dir / "bop").mkdir(exist_ok=True)
    write_results_csv(out_dir / "bop" / "results_rgb.csv", rows_rgb)
    write_results_csv(out_dir / "bop" / "results_icp.csv", rows_icp)
    (out_dir / "poses.json").write_text(json.dumps({
        "frame": "T_cam_object: object (the models/ of the synthetic set, metres) -> camera (OpenCV)",
        "images": images}, indent=1))
    seen = {f["obj_id"] for im in images for f in im["objects"]}
    for o in objects.values():
        if o.obj_id not in seen:
            log.warning("object obj_id %d was found in none of the %d images (too small or hidden in every "
                        "view, or not in them)", o.obj_id, len(images))
    icp_used = [f["icp"]["used"] for im in images for f in im["objects"]]
    log.info("%d images, %d estimates, ICP used in %d", len(images), len(icp_used), sum(icp_used))
    return {"images": len(images), "estimates": len(icp_used), "icp_used": int(sum(icp_used)),
            "seconds_per_image": round(float(np.mean(seconds)), 4) if seconds else None}
