"""The ``test_scenes`` stage on the tiny scene: the recording reads back with ``Recording``
(frames, K, depth, one ``test_image`` event per image), the BOP ground truth parses and agrees
with itself and with the recording (poses, masks, depth), the objects rest on the table, a
forced rerun gives the same bytes; clear errors on bad params and an impossible region."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import POKE_CMD, REPO
from stages.sim import test_scenes as ts
from stages.sim.test_views import preview_grid, view_poses

TINY = ["-c", "configs/tiny.yaml", "-s", "test_scenes.scenes=2", "-s", "test_scenes.views=2"]


def _poke(store: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([*POKE_CMD, *args, "--store", str(store)], cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"poke {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _show(store: Path, stage: str, *args: str) -> dict:
    return json.loads(_poke(store, "show", stage, *args, "--json").stdout)


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    store = tmp_path_factory.mktemp("store")
    _poke(store, "run", "test_scenes", *TINY)
    out = Path(_show(store, "test_scenes", *TINY)["path"])
    world = Path(_show(store, "scene", *TINY)["path"]) / "world"
    return {"store": store, "out": out, "world": world, "desc": json.loads((world / "world.json").read_text()),
            "show": _show(store, "test_scenes", *TINY)}


def _check_recording(out: Path, desc: dict, scenes: list[dict]) -> None:
    from stages.memorization.bop import read_depth
    from stages.recording.reader import Recording

    rec = Recording(out / "recording.mcap")
    assert len(rec) == 4
    assert np.allclose(rec.K, np.array(desc["camera"]["K"]))
    assert rec.image_size == (desc["camera"]["width"], desc["camera"]["height"])
    assert np.allclose(rec.T_world_cam, np.array(desc["camera"]["T_world_cam"]))  # view 0's camera
    events = [e for e in rec.poke_events() if e["event"] == "test_image"]
    assert [(e["scene_id"], e["im_id"]) for e in events] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    stamps = rec.stamps_ns()
    assert [e["stamp_ns"] for e in events] == stamps.tolist()
    assert np.all(np.diff(stamps) == 1_000_000_000)
    images = {(s["scene_id"], im["im_id"]): im for s in scenes for im in s["images"]}
    for frame, e in zip(rec.frames(), events):
        im = images[(e["scene_id"], e["im_id"])]
        assert im["frame"] == frame.index
        assert np.allclose(e["T_world_cam"], im["T_world_cam"])
        if e["im_id"] == 0:
            assert np.allclose(e["T_world_cam"], desc["camera"]["T_world_cam"])
        else:  # the other views look at the table from elsewhere
            assert np.linalg.norm(np.array(e["T_world_cam"])[:3, 3] - np.array(desc["camera"]["T_world_cam"])[:3, 3]) \
                > 0.01
        # depth in metres, the same as the ground truth's depth PNG (BOP: depth_scale 1, mm)
        gt_depth = read_depth(out / "gt" / "test" / f"{e['scene_id']:06d}" / "depth" / f"{e['im_id']:06d}.png", 1.0)
        assert frame.depth.dtype == np.float32 and frame.depth.shape == frame.rgb.shape[:2]
        assert np.array_equal(np.isnan(frame.depth), np.isnan(gt_depth))
        assert np.allclose(frame.depth, gt_depth, equal_nan=True, atol=1e-6)
        valid = frame.depth[np.isfinite(frame.depth)]
        assert 0.3 < np.median(valid) < 3.0  # metres, not millimetres


@pytest.mark.slow
def test_tiny_test_scenes_record_and_ground_truth(tiny):
    import trimesh

    from stages.geometry.transforms import invert
    from stages.memorization.bop import (load_model_ply, read_mask, read_models_info, read_scene_camera, read_scene_gt,
                                         read_scene_gt_info)

    out, desc, world = tiny["out"], tiny["desc"], tiny["world"]
    gt = out / "gt"
    objects = json.loads((gt / "objects.json").read_text())
    assert "evaluation" in objects["note"]
    assert [(o["obj_id"], o["name"], o["fixed"]) for o in objects["objects"]] == \
        [(k + 1, o["name"], o["fixed"]) for k, o in enumerate(desc["objects"])]
    infos = read_models_info(gt / "models" / "models_info.json")
    assert sorted(infos) == [o["obj_id"] for o in objects["objects"]]
    models = {o["obj_id"]: load_model_ply(gt / o["model"]) for o in objects["objects"]}  # mm
    for obj_id, mesh in models.items():  # the true models, in their object frames, in mm
        true = trimesh.load(world / desc["objects"][obj_id - 1]["model"], force="mesh", process=False)
        assert np.allclose(mesh.bounds, true.bounds * 1000.0, atol=1e-3)
        assert infos[obj_id]["diameter"] > np.ptp(mesh.vertices, axis=0).max() - 1e-6
    scenes = json.loads((gt / "scenes.json").read_text())["scenes"]
    assert [s["scene_id"] for s in scenes] == [0, 1] and sorted(p.name for p in (gt / "test").iterdir()) == \
        ["000000", "000001"]
    _check_recording(out, desc, scenes)
    visib = []
    for s in scenes:
        sd = gt / "test" / f"{s['scene_id']:06d}"
        cams, gts, gt_infos = read_scene_camera(sd / "scene_camera.json"), read_scene_gt(sd / "scene_gt.json"), \
            read_scene_gt_info(sd / "scene_gt_info.json")
        assert sorted(cams) == sorted(gts) == sorted(gt_infos) == [0, 1]
        in_scene = {o["obj_id"]: np.array(o["T_world_object"]) for o in s["objects"]}
        for o in s["objects"]:  # the objects rest on the table: their lowest true-model point at z = 0
            if not o["fixed"]:
                T = in_scene[o["obj_id"]]
                z = (models[o["obj_id"]].vertices / 1000.0) @ T[2, :3] + T[2, 3]
                assert abs(z.min()) < 0.004, (s["scene_id"], o["name"], z.min())
        for im in s["images"]:
            v = im["im_id"]
            cam = cams[v]
            assert cam["depth_scale"] == 1.0 and np.allclose(cam["cam_K"], desc["camera"]["K"])
            T_cam_world = invert(np.array(im["T_world_cam"]))
            assert np.allclose(cam["cam_R_w2c"], T_cam_world[:3, :3]) and np.allclose(cam["cam_t_w2c"],
                                                                                      T_cam_world[:3, 3] * 1000)
            assert [g["obj_id"] for g in gts[v]] == sorted(in_scene)
            for j, (g, info) in enumerate(zip(gts[v], gt_infos[v])):
                R, t = g["cam_R_m2c"], g["cam_t_m2c"]
                assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
                T = T_cam_world @ in_scene[g["obj_id"]]
                assert np.allclose(R, T[:3, :3]) and np.allclose(t, T[:3, 3] * 1000)
                full = read_mask(sd / "mask" / f"{v:06d}_{j:06d}.png")
                vis = read_mask(sd / "mask_visib" / f"{v:06d}_{j:06d}.png")
                assert not np.any(vis & ~full)
                assert info["px_count_all"] == full.sum() and info["px_count_visib"] == vis.sum()
                visib.append(info["visib_fract"])
                if info["visib_fract"] > 0:
                    uvw = cam["cam_K"] @ (R @ models[g["obj_id"]].vertices.mean(axis=0) + t)
                    u, w = uvw[:2] / uvw[2], info["bbox_obj"]
                    assert w[0] <= u[0] <= w[0] + w[2] and w[1] <= u[1] <= w[1] + w[3], (u, w)
    metrics = tiny["show"]["metrics"]
    assert metrics["images"] == 4 and metrics["scenes"] == 2 and metrics["objects_per_scene_mean"] == 1.0
    assert np.isclose(metrics["mean_visib_fract"], np.mean(visib))
    assert metrics["mean_visib_fract"] > 0.5  # the box lies in view
    assert (out / "preview.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_forced_rerun_gives_the_same_bytes(tiny):
    first = {"recording.mcap": (tiny["out"] / "recording.mcap").read_bytes(), **_tree(tiny["out"] / "gt")}
    _poke(tiny["store"], "run", "test_scenes", *TINY, "--force")
    again = {"recording.mcap": (tiny["out"] / "recording.mcap").read_bytes(), **_tree(tiny["out"] / "gt")}
    assert sorted(first) == sorted(again)
    assert [k for k in first if first[k] != again[k]] == []


@pytest.mark.slow
def test_objects_dropped_off_the_table_name_the_scene_and_the_region(tiny):
    proc = _poke(tiny["store"], "run", "test_scenes", *TINY, "-s", "test_scenes.region_min=[2.0, 2.0]",
                 "-s", "test_scenes.region_max=[2.1, 2.1]", "-s", "test_scenes.scene_tries=2", check=False)
    assert proc.returncode != 0
    assert "test scene 0" in proc.stderr and "test_scenes.region_min [2.0, 2.0]" in proc.stderr, proc.stderr


CLUTTER = """
scene:
  objects:
    - {name: box, shape: box, size: [0.12, 0.08, 0.06], texture: procedural, texture_seed: 23, mass_kg: 0.2}
    - {name: tin, shape: cylinder, size: [0.06, 0.06, 0.09], texture: procedural, texture_seed: 41, mass_kg: 0.15}
    - {name: post, shape: cylinder, size: [0.05, 0.05, 0.12], texture: procedural, texture_seed: 31, fixed: true}
  placement: {region_min: [0.4, -0.15], region_max: [0.65, 0.15], min_gap_m: 0.03}
test_scenes:
  scenes: 3
  views: 2
  objects_min: 2
  fixed_object_probability: 1.0
  region_min: [0.47, -0.07]
  region_max: [0.57, 0.07]
"""


@pytest.mark.slow
def test_cluttered_scenes_occlude_and_keep_the_fixed_object(tmp_path):
    """Two movable objects dropped close together and a fixed one: the hidden part of an
    object's full mask is what the other objects cover, and the fixed object stays put."""
    from stages.memorization.bop import read_mask, read_scene_gt_info

    (tmp_path / "clutter.yaml").write_text(CLUTTER)
    args = ["-c", "configs/tiny.yaml", "-c", str(tmp_path / "clutter.yaml")]
    store = tmp_path / "store"
    _poke(store, "run", "test_scenes", *args)
    gt = Path(_show(store, "test_scenes", *args)["path"]) / "gt"
    desc = json.loads((Path(_show(store, "scene", *args)["path"]) / "world" / "world.json").read_text())
    post = next(o for o in desc["objects"] if o["fixed"])
    occluded = 0
    for s in json.loads((gt / "scenes.json").read_text())["scenes"]:
        assert [o["name"] for o in s["objects"]] == ["box", "tin", "post"]
        T_post = np.array(s["objects"][2]["T_world_object"])
        assert np.allclose(T_post[:3, 3], post["position"], atol=1e-6)
        sd = gt / "test" / f"{s['scene_id']:06d}"
        infos = read_scene_gt_info(sd / "scene_gt_info.json")
        for v in range(2):
            full = [read_mask(sd / "mask" / f"{v:06d}_{j:06d}.png") for j in range(3)]
            vis = [read_mask(sd / "mask_visib" / f"{v:06d}_{j:06d}.png") for j in range(3)]
            for j in range(3):
                assert not np.any(vis[j] & ~full[j])
                hidden = full[j] & ~vis[j]
                others = np.logical_or.reduce([vis[i] for i in range(3) if i != j])
                if hidden.sum() > 20:
                    occluded += 1
                    assert (hidden & others).sum() >= 0.9 * hidden.sum()
                    assert infos[v][j]["visib_fract"] < 1.0
    assert occluded > 0


# ----------------------------------------------------------------------------- params and views
def _desc(*fixed: bool) -> dict:
    return {"objects": [{"name": f"o{k}", "fixed": f} for k, f in enumerate(fixed)]}


def test_a_world_without_movable_objects_is_refused():
    with pytest.raises(ValueError, match="scene.objects"):
        ts.check_params(_desc(True, True), ts.TestScenesParams())


def test_objects_min_above_objects_max_is_refused():
    with pytest.raises(ValueError, match=r"test_scenes.objects_min \(3\) is above test_scenes.objects_max \(2\)"):
        ts.check_params(_desc(False, False, False), ts.TestScenesParams(objects_min=3, objects_max=2))
    with pytest.raises(ValueError, match="objects_min is 2 but the world has only 1 movable"):
        ts.check_params(_desc(False, True), ts.TestScenesParams(objects_min=2))
    with pytest.raises(ValueError, match="region_min"):
        ts.check_params(_desc(False), ts.TestScenesParams(region_min=(0.5, 0.0), region_max=(0.4, 0.1)))
    with pytest.raises(ValueError, match="view_distance_m"):
        ts.check_params(_desc(False), ts.TestScenesParams(view_distance_m=(0.9, 0.5)))
    ts.check_params(_desc(False, True), ts.TestScenesParams())  # more objects_max than objects is fine


def test_views_look_at_the_target_from_the_drawn_distance_elevation_and_azimuth():
    from stages.geometry.camera import look_at

    T0 = look_at(np.array([1.08, 0.0, 0.56]), np.array([0.52, 0.0, 0.0]))
    target = np.array([0.5, 0.05, 0.03])
    poses = view_poses(np.random.default_rng(3), 40, T0, target, (0.55, 0.95), (30.0, 65.0), (-50.0, 50.0))
    assert len(poses) == 40 and np.array_equal(poses[0], T0)
    az0 = np.arctan2(T0[1, 3] - target[1], T0[0, 3] - target[0])
    for T in poses[1:]:
        d = T[:3, 3] - target
        assert 0.55 <= np.linalg.norm(d) <= 0.95
        assert 30 <= np.degrees(np.arcsin(d[2] / np.linalg.norm(d))) <= 65
        az = np.degrees(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - az0))))
        assert -50 <= az <= 50
        assert np.allclose(T[:3, 2], -d / np.linalg.norm(d))  # the optical axis points at the target
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and T[2, 1] < 0  # image y points down the world
    assert len({round(float(T[0, 3]), 6) for T in poses}) == 40


def test_preview_grid_tiles_the_images():
    imgs = [np.full((4, 6, 3), k, dtype=np.uint8) for k in range(5)]
    grid = preview_grid(imgs, columns=3)
    assert grid.shape == (2 * 4 + 2, 3 * 6 + 4, 3)
    assert (grid[:4, :6] == 0).all() and (grid[6:, 8:14] == 4).all() and (grid[6:, 16:] == 255).all()
