"""Scoring the memorized objects' poses in the test scenes (``evaluate_memorization``'s work).

The estimates are in the reconstructed models' frames. Each discovered object is matched to a
true object as ``evaluate`` matches them (its initial masks against the poking session's true
segmentation), and its estimates are carried into the true model's frame through the poking
session's first kept frame, where both the reconstruction's refined pose and the true pose
are known: ``T_cam_true = T_cam_recon @ inv(T_world_recon(t0)) @ T_world_true(t0)``. Then, per
true object and test image where it is at least ``min_visib_fract`` visible (BOP's targets):
ADD (ADD-S for an object whose reconstructed model has a detected symmetry) under 10 % of the
true model's diameter, 5 cm 5 deg, and the 2D projection error under 5 px, each with the BOP
toolkit's definitions (``bop_pose_error``), before and after ICP; a target without an
estimate counts as wrong. ``found``: the share of targets with an estimate.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.params import non_negative, positive, share


@dataclass
class MemorizationEvalParams:
    min_visib_fract: float = share(0.1)  # a true object counts as a target when this much is visible (BOP: 0.1)
    add_fraction: float = share(0.1)  # ADD(-S) is correct under this share of the diameter (paper: 0.1)
    cm: float = positive(5.0)  # the "5 cm 5 deg" thresholds
    deg: float = positive(5.0)
    proj_px: float = positive(5.0)  # 2D projection threshold (paper: 5 px)
    min_match_overlap: float = share(0.3)  # as evaluate's: share of a discovered object's mask on its match
    pictures: int = non_negative(12)  # test images drawn with estimated and true boxes (the first ones)


@dataclass
class ObjectMapping:
    """For one discovered object: its synthetic-set ``recon_obj_id``, the matched true
    object's ``name`` and test-scene ``obj_id``, ``T_recon_true`` (4, 4) (true model frame ->
    reconstructed model frame, metres) and whether ADD-S applies."""

    recon_obj_id: int
    name: str
    obj_id: int
    T_recon_true: np.ndarray
    symmetric: bool


def map_objects(synthetic: Path, test_gt: Path, poke_gt: Path, masks: Path, frames_json: Path,
                recon_poses: Path, min_overlap: float, log: logging.Logger) -> dict[int, ObjectMapping]:
    """{recon obj_id: ObjectMapping} for every reconstructed object matched to a true one."""
    from stages.evaluation.scoring import GroundTruth, match_objects, read_labels
    from stages.geometry.transforms import invert
    from stages.memorization.bop import read_models_info
    from stages.tracking.pose_tracks import read_pose_tracks

    kept = json.loads(Path(frames_json).read_text())["kept"]
    truth = GroundTruth.load(Path(poke_gt), kept)
    ours = read_labels(Path(masks), kept)
    tracks = read_pose_tracks(recon_poses)
    names = match_objects(ours, truth.seg, truth.label_of_name, sorted(tracks), min_overlap, log)
    test_objects = json.loads((Path(test_gt) / "objects.json").read_text())["objects"]
    test_ids = {o["name"]: int(o["obj_id"]) for o in test_objects}
    infos = read_models_info(Path(synthetic) / "models" / "models_info.json")
    out = {}
    for entry in json.loads((Path(synthetic) / "objects.json").read_text())["objects"]:
        obj, recon_id = int(entry["object"]), int(entry["obj_id"])
        name = names.get(obj)
        if name is None or name not in test_ids:
            log.warning("reconstructed object %s matches no true object of the test scenes", obj)
            continue
        t0 = kept[0]
        T_world_true = np.asarray(truth.poses[t0]["T_world_object"][name])
        info = infos.get(recon_id, {})
        symmetric = bool(len(info.get("symmetries_discrete", [])) or len(info.get("symmetries_continuous", [])))
        out[recon_id] = ObjectMapping(recon_id, name, test_ids[name], invert(tracks[obj][t0]) @ T_world_true,
                                      symmetric)
    return out


def _errors(T_est: np.ndarray | None, T_gt: np.ndarray, K: np.ndarray, pts_mm: np.ndarray, diameter_mm: float,
            symmetric: bool, p: MemorizationEvalParams) -> dict:
    from stages.evaluation.bop_pose_error import add, add_correct, adi, cm_deg_correct, proj

    if T_est is None:
        return {"add": False, "cm_deg": False, "proj": False}
    R_e, t_e = T_est[:3, :3], T_est[:3, 3] * 1000.0
    R_g, t_g = T_gt[:3, :3], T_gt[:3, 3] * 1000.0
    e_add = (adi if symmetric else add)(R_e, t_e, R_g, t_g, pts_mm)
    return {"add": bool(add_correct(e_add, diameter_mm, p.add_fraction)),
            "cm_deg": bool(cm_deg_correct(R_e, t_e, R_g, t_g, cm=p.cm, deg=p.deg)),
            "proj": bool(proj(R_e, t_e, R_g, t_g, K, pts_mm) < p.proj_px),
            "add_mm": round(float(e_add), 2)}


def _true_models(test_gt: Path, points: int = 3000) -> dict[int, tuple[np.ndarray, float]]:
    """{obj_id: (points (N, 3) mm, diameter mm)} of the test scenes' true models: ``points``
    samples spread evenly over each surface (the BOP toolkit uses a dense model's vertices; a
    box's model has only its corners), and the diameter from ``models_info.json``."""
    import trimesh

    from stages.memorization.bop import load_model_ply, read_models_info

    infos = read_models_info(Path(test_gt) / "models" / "models_info.json")
    out = {}
    for obj_id, info in infos.items():
        mesh = load_model_ply(Path(test_gt) / "models" / f"obj_{obj_id:06d}.ply")
        out[obj_id] = (np.asarray(trimesh.sample.sample_surface_even(mesh, points, seed=0)[0]), float(info["diameter"]))
    return out


def score_estimates(poses_json: Path, test_gt: Path, mapping: dict[int, ObjectMapping],
                    p: MemorizationEvalParams) -> tuple[dict, list[dict]]:
    """(per true object name: shares {add_rgb, add_icp, cm5deg_rgb, cm5deg_icp, proj5px_rgb,
    proj5px_icp, found} in [0, 1], ``targets``, and ``false_alarms``: estimates in the
    ``absent_images``, the test images the object is not in; the mapped estimates, one dict per image
    and estimate with the test scenes' obj_id and T_cam_object in the true model's frame)."""
    from stages.memorization.bop import read_scene_camera, read_scene_gt, read_scene_gt_info

    images = json.loads(Path(poses_json).read_text())["images"]
    by_image = {(im["scene_id"], im["im_id"]): im["objects"] for im in images}
    models = _true_models(test_gt)
    by_test_id = {m.obj_id: m for m in mapping.values()}
    tallies: dict[str, dict[str, list[bool]]] = {}
    alarms = {m.name: [0, 0] for m in mapping.values()}
    mapped = []
    for scene in sorted(d for d in (Path(test_gt) / "test").iterdir() if d.is_dir()):
        scene_id = int(scene.name)
        cams, gts, infos = (f(scene / n) for f, n in ((read_scene_camera, "scene_camera.json"),
                                                      (read_scene_gt, "scene_gt.json"),
                                                      (read_scene_gt_info, "scene_gt_info.json")))
        for im_id, gt_list in sorted(gts.items()):
            ests = {e["obj_id"]: e for e in by_image.get((scene_id, im_id), [])}
            _count_false_alarms(ests, {int(g["obj_id"]) for g in gt_list}, mapping, alarms)
            for gt, info in zip(gt_list, infos[im_id]):
                m = by_test_id.get(int(gt["obj_id"]))
                if m is None or info["visib_fract"] < p.min_visib_fract:
                    continue
                T_gt = np.eye(4)
                T_gt[:3, :3], T_gt[:3, 3] = gt["cam_R_m2c"], np.asarray(gt["cam_t_m2c"]) / 1000.0
                est = ests.get(m.recon_obj_id)
                row = tallies.setdefault(m.name, {k: [] for k in ("add_rgb", "add_icp", "cm5deg_rgb", "cm5deg_icp",
                                                                   "proj5px_rgb", "proj5px_icp", "found")})
                row["found"].append(est is not None)
                for stage in ("rgb", "icp"):
                    T_est = None if est is None else np.asarray(est[f"T_cam_object_{stage}"]) @ m.T_recon_true
                    err = _errors(T_est, T_gt, cams[im_id]["cam_K"], *models[m.obj_id], m.symmetric, p)
                    row[f"add_{stage}"].append(err["add"])
                    row[f"cm5deg_{stage}"].append(err["cm_deg"])
                    row[f"proj5px_{stage}"].append(err["proj"])
                    if T_est is not None:
                        mapped.append({"scene_id": scene_id, "im_id": im_id, "obj_id": m.obj_id, "stage": stage,
                                       "score": est["score"], "T": T_est, "time": est["seconds"]})
    shares = {name: {**{k: round(float(np.mean(v)), 4) for k, v in row.items()}, "targets": len(row["found"]),
                     "false_alarms": alarms[name][0], "absent_images": alarms[name][1]}
              for name, row in sorted(tallies.items())}
    return shares, mapped


def _count_false_alarms(ests: dict, present: set[int], mapping: dict[int, ObjectMapping], alarms: dict) -> None:
    """Per object name, add [estimates in an image the object is not in, images it is not in]."""
    for m in mapping.values():
        if m.obj_id not in present:
            alarms[m.name][1] += 1
            alarms[m.name][0] += int(m.recon_obj_id in ests)


def write_mapped_results(mapped: list[dict], folder: Path) -> None:
    """``folder/results_rgb.csv`` and ``results_icp.csv``: the estimates in the true models'
    frames with the test scenes' obj_ids (BOP results format), so BOP tools score them."""
    from stages.memorization.bop import PoseResult, write_results_csv

    folder.mkdir(parents=True, exist_ok=True)
    for stage in ("rgb", "icp"):
        rows = [PoseResult(r["scene_id"], r["im_id"], r["obj_id"], r["score"], r["T"][:3, :3], r["T"][:3, 3] * 1000.0,
                           r["time"]) for r in mapped if r["stage"] == stage]
        write_results_csv(folder / f"results_{stage}.csv", rows)


def memorization_table(shares: dict, oracle: dict | None = None) -> str:
    """A Markdown table: per object, the shares (in %) before and after ICP, the oracle's beside."""
    cols = [("ADD(-S) RGB", "add_rgb"), ("ADD(-S) ICP", "add_icp"), ("5cm5° RGB", "cm5deg_rgb"),
            ("5cm5° ICP", "cm5deg_icp"), ("2D proj RGB", "proj5px_rgb"), ("2D proj ICP", "proj5px_icp"),
            ("found", "found")]
    lines = ["| object | method | " + " | ".join(c for c, _ in cols) + " | targets | false alarms / absent |",
             "|---|---|" + "---|" * (len(cols) + 2)]
    for name, row in shares.items():
        runs = [("ours", row)] + ([("oracle", oracle[name])] if oracle and name in oracle else [])
        for method, r in runs:
            lines.append(f"| {name} | {method} | " + " | ".join(f"{100 * r[k]:.1f}" for _, k in cols)
                         + f" | {r['targets']} | {r.get('false_alarms', 0)} / {r.get('absent_images', 0)} |")
    return "\n".join(lines) + "\n"


def draw_test_images(recording: Path, test_gt: Path, mapped: list[dict], count: int, folder: Path) -> list[Path]:
    """The first ``count`` test images with, per true object, its true 3D box (blue) and the
    estimate's box after ICP (green) and before (yellow), in the true model's frame, like the
    paper's Fig. 9: ``folder/<scene>_<im>.png``."""
    import imageio.v3 as iio

    from stages.memorization.bop import load_model_ply, read_scene_camera, read_scene_gt
    from stages.memorization.keypoints import box_corners
    from stages.memorization.recognition import bop_image_ids, draw_boxes
    from stages.recording.reader import Recording

    rec = Recording(recording)
    ids = bop_image_ids(rec.poke_events(), len(rec))
    corners: dict[int, np.ndarray] = {}
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for frame in rec.frames(range(min(count, len(rec)))):
        scene_id, im_id = ids[frame.index]
        scene = Path(test_gt) / "test" / f"{scene_id:06d}"
        K = read_scene_camera(scene / "scene_camera.json")[im_id]["cam_K"]
        boxes = []
        for gt in read_scene_gt(scene / "scene_gt.json")[im_id]:
            obj_id = int(gt["obj_id"])
            if obj_id not in corners:
                mesh = load_model_ply(Path(test_gt) / "models" / f"obj_{obj_id:06d}.ply")
                corners[obj_id] = box_corners(np.asarray(mesh.vertices) / 1000.0)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = gt["cam_R_m2c"], np.asarray(gt["cam_t_m2c"]) / 1000.0
            boxes.append((corners[obj_id], T, (60, 120, 255)))
        for r in mapped:
            if (r["scene_id"], r["im_id"]) == (scene_id, im_id) and r["obj_id"] in corners:
                colour = (0, 255, 0) if r["stage"] == "icp" else (255, 220, 0)
                boxes.append((corners[r["obj_id"]], r["T"], colour))
        path = folder / f"{scene_id:06d}_{im_id:06d}.png"
        iio.imwrite(path, draw_boxes(frame.rgb, K, boxes, ["blue: true", "yellow: PVNet + PnP", "green: + ICP"]))
        written.append(path)
    return written
