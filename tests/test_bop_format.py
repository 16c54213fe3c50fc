"""The BOP layout's files (stages/memorization/bop.py) round-trip, in BOP's units and keys, and
models_info's diameter and symmetries (stages/memorization/models_info.py) are right on shapes
whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stages.memorization import bop
from stages.memorization.models_info import detect_symmetries, mesh_model_info, model_info, symmetries_in_mm

RNG = np.random.default_rng(7)


def _rotation(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


def _pose(seed: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation(seed), [0.05, -0.02, 0.1]
    return T


def test_image_file_names_follow_bop(tmp_path):
    assert bop.image_file(tmp_path, "rgb", 12) == tmp_path / "rgb" / "000012.png"
    assert bop.image_file(tmp_path, "depth", 0) == tmp_path / "depth" / "000000.png"
    assert bop.image_file(tmp_path, "mask_visib", 12, 3) == tmp_path / "mask_visib" / "000012_000003.png"
    assert bop.image_file(tmp_path, "rgb", 5, ext="jpg").name == "000005.jpg"
    with pytest.raises(ValueError):
        bop.image_file(tmp_path, "rgb", 1, 2)


def test_scene_camera_and_gt_round_trip_with_string_keys(tmp_path):
    K = np.array([[600.5, 0, 320.25], [0, 601.0, 240.75], [0, 0, 1]])
    cams = {0: {"cam_K": K, "depth_scale": 0.1},
            7: {"cam_K": K, "depth_scale": 1.0, "cam_R_w2c": _rotation(1), "cam_t_w2c": RNG.normal(size=3) * 500}}
    bop.write_scene_camera(tmp_path / "scene_camera.json", cams)
    raw = json.loads((tmp_path / "scene_camera.json").read_text())
    assert list(raw) == ["0", "7"] and len(raw["7"]["cam_R_w2c"]) == 9 and raw["7"]["cam_K"][2] == 320.25
    back = bop.read_scene_camera(tmp_path / "scene_camera.json")
    assert back[0]["depth_scale"] == 0.1 and "cam_R_w2c" not in back[0]
    for key in ("cam_K", "cam_R_w2c", "cam_t_w2c"):
        np.testing.assert_array_equal(back[7][key], cams[7][key])
    assert back[7]["cam_R_w2c"].shape == (3, 3) and back[7]["cam_t_w2c"].shape == (3,)

    gts = {3: [{"obj_id": 1, "cam_R_m2c": _rotation(2), "cam_t_m2c": np.array([10.5, -20.25, 700.125])},
               {"obj_id": 4, "cam_R_m2c": _rotation(3), "cam_t_m2c": RNG.normal(size=3) * 300}], 10: []}
    bop.write_scene_gt(tmp_path / "scene_gt.json", gts)
    raw = json.loads((tmp_path / "scene_gt.json").read_text())
    assert list(raw) == ["3", "10"] and raw["3"][1]["obj_id"] == 4 and raw["3"][0]["cam_R_m2c"][1] == gts[3][0][
        "cam_R_m2c"][0, 1]  # row-major
    back = bop.read_scene_gt(tmp_path / "scene_gt.json")
    assert back[10] == [] and [g["obj_id"] for g in back[3]] == [1, 4]
    for a, b in zip(back[3], gts[3]):
        np.testing.assert_array_equal(a["cam_R_m2c"], b["cam_R_m2c"])
        np.testing.assert_array_equal(a["cam_t_m2c"], b["cam_t_m2c"])


def test_malformed_files_name_the_file_and_the_key(tmp_path):
    path = tmp_path / "scene_gt.json"
    path.write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist()}]}))
    with pytest.raises(ValueError, match=r"scene_gt\.json.*cam_t_m2c"):
        bop.read_scene_gt(path)
    path.write_text(json.dumps({"zero": []}))
    with pytest.raises(ValueError, match=r"scene_gt\.json.*'zero'"):
        bop.read_scene_gt(path)
    path.write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(ValueError, match=r"cam_R_m2c.*3 numbers"):
        bop.read_scene_gt(path)
    cam = tmp_path / "scene_camera.json"
    cam.write_text(json.dumps({"0": {"cam_K": np.eye(3).ravel().tolist()}}))
    with pytest.raises(ValueError, match=r"scene_camera\.json.*depth_scale"):
        bop.read_scene_camera(cam)
    with pytest.raises(ValueError, match="cam_t_m2c"):
        bop.write_scene_gt(tmp_path / "out.json", {0: [{"obj_id": 1, "cam_R_m2c": np.eye(3)}]})
    bad_csv = tmp_path / "results.csv"
    bad_csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0,0 0 1,-1\n")
    with pytest.raises(ValueError, match=r"results\.csv.*line 2"):
        bop.read_results_csv(bad_csv)


def test_gt_info_of_a_known_mask(tmp_path):
    mask_all = np.zeros((20, 30), dtype=bool)
    mask_all[4:10, 5:15] = True  # 6 x 10 = 60 px
    mask_visib = mask_all.copy()
    mask_visib[4:10, 5:10] = False  # the left half is hidden: 30 px
    depth_valid = np.ones_like(mask_all)
    depth_valid[9, :] = False  # the last silhouette row has no depth: 10 px
    info = bop.gt_info(mask_all, mask_visib, depth_valid)
    assert info == {"bbox_obj": [5, 4, 10, 6], "bbox_visib": [10, 4, 5, 6], "px_count_all": 60,
                    "px_count_valid": 50, "px_count_visib": 30, "visib_fract": 0.5}
    assert bop.gt_info(mask_all, mask_visib)["px_count_valid"] == 60
    empty = bop.gt_info(np.zeros((4, 4), bool), np.zeros((4, 4), bool))
    assert empty["bbox_obj"] == [-1, -1, -1, -1] and empty["visib_fract"] == 0.0 and empty["px_count_all"] == 0
    bop.write_scene_gt_info(tmp_path / "scene_gt_info.json", {0: [info, empty]})
    assert bop.read_scene_gt_info(tmp_path / "scene_gt_info.json") == {0: [info, empty]}


def test_masks_and_depth_round_trip_in_bop_units(tmp_path):
    mask = RNG.random((16, 24)) > 0.5
    bop.write_mask(tmp_path / "mask" / "000000_000000.png", mask)
    np.testing.assert_array_equal(bop.read_mask(tmp_path / "mask" / "000000_000000.png"), mask)
    import imageio.v3 as iio

    assert set(np.unique(iio.imread(tmp_path / "mask" / "000000_000000.png"))) <= {0, 255}

    depth = np.array([[0.5, 1.2345, np.nan], [np.inf, -0.1, 0.0], [6.5535, 7.0, 0.00004]])
    bop.write_depth(tmp_path / "depth.png", depth, depth_scale=0.1)
    stored = iio.imread(tmp_path / "depth.png")
    assert stored.dtype == np.uint16
    # 0.5 m = 500 mm = 5000 x 0.1 mm; 6.5535 m is the largest that fits; 7 m does not
    assert stored.tolist() == [[5000, 12345, 0], [0, 0, 0], [65535, 0, 0]]
    back = bop.read_depth(tmp_path / "depth.png", depth_scale=0.1)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back[0, :2], [0.5, 1.2345], atol=1e-6)
    assert np.isnan(back[1]).all() and np.isnan(back[0, 2]) and np.isnan(back[2, 1:]).all()


def test_model_ply_is_in_millimetres_with_colours(tmp_path):
    box = trimesh.creation.box((0.1, 0.05, 0.02))
    colours = RNG.integers(0, 256, size=(len(box.vertices), 4), dtype=np.uint8)
    colours[:, 3] = 255
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=colours)
    bop.write_model_ply(tmp_path / "obj_000001.ply", box)
    assert (tmp_path / "obj_000001.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")
    model = bop.load_model_ply(tmp_path / "obj_000001.ply")
    np.testing.assert_allclose(model.extents, [100.0, 50.0, 20.0], atol=1e-4)
    np.testing.assert_allclose(model.vertices, box.vertices * 1000.0, atol=1e-4)
    np.testing.assert_array_equal(model.visual.vertex_colors, colours)
    np.testing.assert_allclose(box.extents, [0.1, 0.05, 0.02])  # the caller's mesh stays in metres


def test_results_csv_round_trips_exactly(tmp_path):
    results = [bop.PoseResult(1, im, obj, float(RNG.random()), _rotation(im + obj), RNG.normal(size=3) * 400,
                              time_s=0.123456789 if im else -1.0) for im in range(3) for obj in (1, 2)]
    bop.write_results_csv(tmp_path / "results.csv", results)
    lines = (tmp_path / "results.csv").read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 7
    fields = lines[1].split(",")
    assert len(fields) == 7 and len(fields[4].split()) == 9 and len(fields[5].split()) == 3
    back = bop.read_results_csv(tmp_path / "results.csv")
    for a, b in zip(back, results):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time_s) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time_s)
        np.testing.assert_allclose(a.R, b.R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.t_mm, b.t_mm, rtol=0, atol=1e-9)
    bop.write_results_csv(tmp_path / "again.csv", back)
    assert (tmp_path / "again.csv").read_bytes() == (tmp_path / "results.csv").read_bytes()


def test_model_info_of_a_unit_cube_and_its_round_trip(tmp_path):
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    axis = {"axis": np.array([0.0, 0.0, 1.0]), "offset": np.array([0.0, 0.0, 0.0])}
    info = model_info(cube.vertices * 1000.0, [flip], [axis])
    assert abs(info["diameter"] - np.sqrt(3) * 1000.0) < 1e-6
    assert info["min_x"] == -500.0 and info["size_z"] == 1000.0
    assert info["symmetries_discrete"] == [flip.ravel().tolist()]
    bop.write_models_info(tmp_path / "models_info.json", {1: info, 2: model_info(cube.vertices * 50.0)})
    back = bop.read_models_info(tmp_path / "models_info.json")
    assert back[1]["diameter"] == info["diameter"] and "symmetries_discrete" not in back[2]
    np.testing.assert_array_equal(back[1]["symmetries_discrete"][0], flip)
    np.testing.assert_array_equal(back[1]["symmetries_continuous"][0]["axis"], [0, 0, 1])
    # the diameter is exact also where the farthest pair is not along an axis
    pts = RNG.normal(size=(500, 3))
    brute = np.linalg.norm(pts[:, None] - pts[None], axis=2).max()
    assert abs(model_info(pts)["diameter"] - brute) < 1e-9


def _maps_onto_itself(mesh: trimesh.Trimesh, T: np.ndarray, tol: float) -> bool:
    moved = trimesh.transform_points(mesh.vertices, T)
    return bool(cKDTree(mesh.vertices).query(moved)[0].max() < tol)


def _half_turn_axis(T: np.ndarray) -> np.ndarray:
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    assert abs(np.linalg.norm(rotvec) - np.pi) < 1e-6
    return rotvec / np.pi


def test_a_plain_box_has_three_half_turns():
    T = _pose(11)
    for colour in (None, [200, 30, 30, 255]):
        box = trimesh.creation.box((0.1, 0.2, 0.3))
        if colour is not None:
            box.visual.vertex_colors = colour
        box.apply_transform(T)
        discrete, continuous = detect_symmetries(box)
        assert continuous == [] and len(discrete) == 3
        axes = np.abs(np.stack([_half_turn_axis(S) for S in discrete]) @ T[:3, :3])  # in the box's own frame
        np.testing.assert_allclose(np.sort(axes.argmax(axis=1)), [0, 1, 2])
        np.testing.assert_allclose(axes.max(axis=1), 1.0, atol=1e-6)
        assert all(_maps_onto_itself(box, S, 1e-6) for S in discrete)
    assert all(np.array_equal(a, b) for a, b in zip(discrete, detect_symmetries(box)[0]))  # deterministic


def test_a_plain_cylinder_has_a_continuous_axis_and_one_flip():
    T = _pose(12)
    cylinder = trimesh.creation.cylinder(radius=0.04, height=0.15, sections=64)
    cylinder.apply_transform(T)
    discrete, continuous = detect_symmetries(cylinder)
    assert len(continuous) == 1 and len(discrete) == 1
    assert abs(abs(float(continuous[0]["axis"] @ T[:3, 2])) - 1.0) < 1e-6
    np.testing.assert_allclose(continuous[0]["offset"], T[:3, 3], atol=1e-9)
    assert abs(float(_half_turn_axis(discrete[0]) @ T[:3, 2])) < 1e-6  # a flip about an axis across the cylinder
    # the flip keeps each vertex's radius and height (in the cylinder's frame) up to their order
    to_local = np.linalg.inv(T)
    before, after = (trimesh.transform_points(cylinder.vertices, to_local @ S) for S in (np.eye(4), discrete[0]))
    for pts in (before, after):
        pts[:, :2] = np.hypot(pts[:, 0], pts[:, 1])[:, None]
    np.testing.assert_allclose(np.sort(after[:, 1:], axis=0), np.sort(before[:, 1:], axis=0), atol=1e-9)
    info = mesh_model_info(cylinder)
    assert abs(info["diameter"] - 1000.0 * np.hypot(0.08, 0.15)) < 1e-3
    np.testing.assert_allclose(info["symmetries_continuous"][0]["offset"], T[:3, 3] * 1000.0, atol=1e-6)
    np.testing.assert_allclose(np.reshape(info["symmetries_discrete"][0], (4, 4))[:3, 3],
                               discrete[0][:3, 3] * 1000.0, atol=1e-9)


def _face_coloured_box() -> trimesh.Trimesh:
    box = trimesh.creation.box((0.1, 0.2, 0.3)).subdivide()
    box.unmerge_vertices()  # each face its own vertices, so colours change at the edges
    palette = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [0, 255, 255], [255, 0, 255]])
    normals = np.round(box.face_normals).astype(int)
    side = np.argmax(np.abs(normals), axis=1) * 2 + (normals.max(axis=1) > 0)
    colours = np.full((len(box.vertices), 4), 255, dtype=np.uint8)
    for face, s in zip(box.faces, side):
        colours[face, :3] = palette[s]
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=colours)
    return box


def test_coloured_faces_and_asymmetric_shapes_have_no_symmetry():
    coloured = _face_coloured_box()
    assert detect_symmetries(coloured) == ([], [])
    plain = coloured.copy()
    plain.visual = trimesh.visual.ColorVisuals(plain)
    assert len(detect_symmetries(plain)[0]) == 3  # the same shape, uncoloured
    long_arm = trimesh.creation.box((0.2, 0.05, 0.04))
    long_arm.apply_translation([0.1, 0.025, 0.0])
    short_arm = trimesh.creation.box((0.05, 0.08, 0.04))
    short_arm.apply_translation([0.025, 0.09, 0.0])
    assert detect_symmetries(trimesh.util.concatenate([long_arm, short_arm])) == ([], [])
    box, bump = trimesh.creation.box((0.1, 0.2, 0.3)), trimesh.creation.box((0.05, 0.05, 0.05))
    bump.apply_translation([0.075, 0.05, 0.1])
    assert detect_symmetries(trimesh.util.concatenate([box, bump])) == ([], [])


def test_symmetries_in_mm_scale_translations_only():
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation(4), [0.01, 0.02, -0.03]
    discrete, continuous = symmetries_in_mm([T], [{"axis": np.array([0, 0, 1.0]), "offset": np.array([0.1, 0, 0])}])
    np.testing.assert_array_equal(discrete[0][:3, :3], T[:3, :3])
    np.testing.assert_allclose(discrete[0][:3, 3], [10.0, 20.0, -30.0])
    np.testing.assert_allclose(continuous[0]["offset"], [100.0, 0.0, 0.0])
