"""Scoring estimated poses against BOP ground truth: estimates in another model frame are
carried into the true one, and ADD, 5 cm 5° and the 2D projection judge them as BOP does."""

from __future__ import annotations

import json

import numpy as np
import trimesh


def _T(rotvec, t) -> np.ndarray:
    from stages.geometry.transforms import rotvec_to_matrix

    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(np.asarray(rotvec, float))
    T[:3, 3] = t
    return T


def _ground_truth(folder, T_cam_true: np.ndarray) -> None:
    from stages.memorization import bop
    from stages.memorization.models_info import model_info

    box = trimesh.creation.box((0.15, 0.09, 0.06))
    bop.write_model_ply(folder / "models" / "obj_000003.ply", box)
    bop.write_models_info(folder / "models" / "models_info.json",
                          {3: model_info(np.asarray(box.vertices) * 1000.0)})
    (folder / "objects.json").write_text(json.dumps({"objects": [{"obj_id": 3, "name": "box", "fixed": False}]}))
    scene = folder / "test" / "000000"
    K = np.array([[560.0, 0, 335.5], [0, 560.0, 161.5], [0, 0, 1]])
    bop.write_scene_camera(scene / "scene_camera.json", {0: {"cam_K": K, "depth_scale": 1.0}})
    bop.write_scene_gt(scene / "scene_gt.json", {0: [{"obj_id": 3, "cam_R_m2c": T_cam_true[:3, :3],
                                                      "cam_t_m2c": T_cam_true[:3, 3] * 1000.0}]})
    mask = np.zeros((324, 672), bool)
    mask[100:200, 300:400] = True
    bop.write_scene_gt_info(scene / "scene_gt_info.json", {0: [bop.gt_info(mask, mask)]})


def _score(tmp_path, T_cam_recon: np.ndarray, T_recon_true: np.ndarray) -> dict:
    from stages.evaluation.memorization_scores import MemorizationEvalParams, ObjectMapping, score_estimates

    poses = {"images": [{"frame": 0, "scene_id": 0, "im_id": 0, "objects": [
        {"obj_id": 1, "score": 0.9, "seconds": 0.1, "T_cam_object_rgb": T_cam_recon.tolist(),
         "T_cam_object_icp": T_cam_recon.tolist()}]}]}
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    mapping = {1: ObjectMapping(1, "box", 3, T_recon_true, symmetric=False)}
    shares, mapped = score_estimates(tmp_path / "poses.json", tmp_path, mapping, MemorizationEvalParams())
    return shares["box"], mapped


def test_an_estimate_in_the_reconstructions_frame_is_carried_into_the_true_one(tmp_path):
    T_cam_true = _T([0.3, -0.5, 1.1], [0.05, -0.02, 0.7])
    T_recon_true = _T([0.0, 0.0, 0.4], [0.01, 0.02, -0.03])  # the reconstruction's frame differs
    _ground_truth(tmp_path, T_cam_true)
    row, mapped = _score(tmp_path, T_cam_true @ np.linalg.inv(T_recon_true), T_recon_true)
    assert row == {"add_rgb": 1.0, "add_icp": 1.0, "cm5deg_rgb": 1.0, "cm5deg_icp": 1.0, "proj5px_rgb": 1.0,
                   "proj5px_icp": 1.0, "found": 1.0, "targets": 1, "false_alarms": 0, "absent_images": 0}
    assert np.allclose(mapped[0]["T"], T_cam_true, atol=1e-9) and mapped[0]["obj_id"] == 3
    # without the mapping the same estimate is wrong
    row, _ = _score(tmp_path, T_cam_true @ np.linalg.inv(T_recon_true), np.eye(4))
    assert row["add_rgb"] == 0.0


def test_a_three_centimetre_shift_fails_add_but_passes_five_cm_five_degrees(tmp_path):
    T_cam_true = _T([0.3, -0.5, 1.1], [0.05, -0.02, 0.7])
    _ground_truth(tmp_path, T_cam_true)
    shifted = T_cam_true.copy()
    shifted[:3, 3] += [0.0, 0.0, 0.03]  # 3 cm along the optical axis: 10 % of the diameter is 1.9 cm
    row, _ = _score(tmp_path, shifted, np.eye(4))
    assert row["add_rgb"] == 0.0 and row["cm5deg_rgb"] == 1.0
    assert row["proj5px_rgb"] == 1.0  # 4 % deeper: the box shrinks by under 5 px on average
    sideways = T_cam_true.copy()
    sideways[:3, 3] += [0.01, 0.0, 0.0]  # 1 cm sideways at 0.7 m: 8 px in the image
    row, _ = _score(tmp_path, sideways, np.eye(4))
    assert row["proj5px_rgb"] == 0.0 and row["add_rgb"] == 1.0


def test_a_target_without_an_estimate_counts_as_missed(tmp_path):
    from stages.evaluation.memorization_scores import MemorizationEvalParams, ObjectMapping, score_estimates

    _ground_truth(tmp_path, _T([0.3, -0.5, 1.1], [0.05, -0.02, 0.7]))
    (tmp_path / "poses.json").write_text(json.dumps({"images": [{"frame": 0, "scene_id": 0, "im_id": 0,
                                                                 "objects": []}]}))
    mapping = {1: ObjectMapping(1, "box", 3, np.eye(4), symmetric=False)}
    shares, mapped = score_estimates(tmp_path / "poses.json", tmp_path, mapping, MemorizationEvalParams())
    assert shares["box"]["found"] == 0.0 and shares["box"]["add_icp"] == 0.0 and mapped == []


def test_an_estimate_of_an_object_that_is_not_in_the_image_is_a_false_alarm(tmp_path):
    from stages.evaluation.memorization_scores import MemorizationEvalParams, ObjectMapping, score_estimates

    T = _T([0.3, -0.5, 1.1], [0.05, -0.02, 0.7])
    _ground_truth(tmp_path, T)
    estimate = {"score": 0.5, "seconds": 0.1, "T_cam_object_rgb": T.tolist(), "T_cam_object_icp": T.tolist()}
    (tmp_path / "poses.json").write_text(json.dumps({"images": [{"frame": 0, "scene_id": 0, "im_id": 0, "objects": [
        {"obj_id": 1, **estimate}, {"obj_id": 2, **estimate}]}]}))
    mapping = {1: ObjectMapping(1, "box", 3, np.eye(4), symmetric=False),
               2: ObjectMapping(2, "duck", 5, np.eye(4), symmetric=False)}  # the duck is not in the image
    shares, _ = score_estimates(tmp_path / "poses.json", tmp_path, mapping, MemorizationEvalParams())
    assert shares["box"]["false_alarms"] == 0 and shares["box"]["add_icp"] == 1.0
    assert "duck" not in shares  # no target of it anywhere
