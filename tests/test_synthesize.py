"""The synthetic training set (stages/memorization/: crops, rendering, viewpoints, backgrounds,
synthetic_set): crop geometry against OpenCV, the renderer against analytic projections, the
sampled viewpoints, and a small set written in the BOP layout and read back."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from stages.memorization import bop
from stages.memorization.backgrounds import Backgrounds, folder_images, inpaint_objects
from stages.memorization.crops import (Crop, crop_affine, crop_around_box, crop_image, crop_intrinsics, object_box,
                                       project, uncrop_points)
from stages.memorization.rendering import DirectionalLight, MeshRenderer
from stages.memorization.synthesis_params import SynthesizeParams
from stages.memorization.synthetic_set import build_synthetic_set, load_meshes, synthesize
from stages.memorization.viewpoints import hemisphere_radii, sample_views

K_FULL = np.array([[320.0, 0.0, 159.5], [0.0, 320.0, 119.5], [0.0, 0.0, 1.0]])
WH = (320, 240)


def _pose(R=np.eye(3), t=(0.0, 0.0, 0.5)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _rotation(rotvec) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64))[0]


def _box(extents, colour=None, seed=0) -> trimesh.Trimesh:
    """A box mesh (m) with vertex colours (one colour, or random per vertex)."""
    mesh = trimesh.creation.box(extents).subdivide().subdivide()
    rng = np.random.default_rng(seed)
    n = len(mesh.vertices)
    rgb = np.tile(colour, (n, 1)) if colour is not None else rng.integers(0, 256, (n, 3))
    mesh.visual.vertex_colors = np.c_[rgb, np.full(len(rgb), 255)].astype(np.uint8)
    return mesh


def _analytic_mask(K, T, mesh, size) -> np.ndarray:
    """Pixel centres inside the convex hull of a convex mesh's projected vertices."""
    uv = project(K, T, mesh.vertices)
    v, u = np.mgrid[0:size, 0:size]
    return (Delaunay(uv).find_simplex(np.stack([u.ravel(), v.ravel()], 1)) >= 0).reshape(size, size)


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


# -------------------------------------------------------------------------------------- crops


def test_crop_intrinsics_agree_with_the_crop_affine_and_uncrop_inverts_it():
    rng = np.random.default_rng(0)
    K = np.array([[612.3, 0.0, 318.7], [0.0, 608.9, 243.1], [0.0, 0.0, 1.0]])
    points = rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 1.5], (50, 3))
    for crop in (Crop(100.3, 57.9, 211.4, 128), Crop(-20.0, 300.5, 64.0, 96), Crop(0.0, 0.0, 480.0, 240)):
        uv = project(K, np.eye(4), points)
        A = crop_affine(crop)
        mapped = uv @ A[:, :2].T + A[:, 2]
        assert np.allclose(mapped, project(crop_intrinsics(K, crop), np.eye(4), points), atol=1e-9)
        assert np.allclose(uncrop_points(mapped, crop), uv, atol=1e-9)


def test_a_crop_of_the_whole_image_is_opencvs_resize():
    """crop_image's pixel grid is cv2.resize's: the window [0, W) maps onto [0, size)."""
    img = np.random.default_rng(1).integers(0, 256, (96, 96, 3), dtype=np.uint8)
    crop = Crop(0.0, 0.0, 96.0, 48)
    ours = crop_image(img, crop, cv2.INTER_LINEAR).astype(int)
    theirs = cv2.resize(img, (48, 48), interpolation=cv2.INTER_LINEAR).astype(int)
    assert np.abs(ours - theirs).max() <= 1


def test_crop_around_box_centres_the_box_and_object_box_bounds_the_projection():
    box = np.array([40.0, 60.0, 30.0, 50.0])  # BOP bbox: columns 40..69, rows 60..109
    crop = crop_around_box(box, 1.5, 64)
    assert crop.side == pytest.approx(75.0)
    centre_px = np.array([[40 + 29 / 2, 60 + 49 / 2]])  # the box's centre in OpenCV pixel coordinates
    assert np.allclose(centre_px @ crop_affine(crop)[:, :2].T + crop_affine(crop)[:, 2], [[31.5, 31.5]])
    moved = crop_around_box(box, 1.5, 64, offset=(0.1, -0.2))
    assert moved.x0 - crop.x0 == pytest.approx(7.5) and moved.y0 - crop.y0 == pytest.approx(-15.0)
    pts = np.array([[-0.05, -0.02, 0.0], [0.05, 0.03, 0.0], [0.0, 0.0, 0.04]])
    T = _pose(t=(0.01, 0.02, 0.6))
    x, y, w, h = object_box(K_FULL, T, pts)
    uv = project(K_FULL, T, pts)
    assert x == pytest.approx(uv[:, 0].min() + 0.5) and w == pytest.approx(np.ptp(uv[:, 0]))
    assert y == pytest.approx(uv[:, 1].min() + 0.5) and h == pytest.approx(np.ptp(uv[:, 1]))


# ----------------------------------------------------------------------------------- renderer


def test_renderer_depth_mask_and_colour_match_the_analytic_box():
    size, K = 128, np.array([[150.0, 0.0, 60.3], [0.0, 150.0, 66.8], [0.0, 0.0, 1.0]])
    box = _box((0.1, 0.08, 0.06), colour=(200, 120, 50))
    with MeshRenderer({1: box}, size) as r:
        T = _pose(t=(0.0, 0.0, 0.5))
        res = r.render(K, {1: T})
        u, v = int(round(K[0, 2])), int(round(K[1, 2]))
        assert res.depth[v, u] == pytest.approx(0.5 - 0.03, abs=1e-3)  # the front face, mm-level
        assert tuple(res.colour[v, u]) == (200, 120, 50) and res.alpha[v, u] == 1.0
        assert res.depth[0, 0] == 0 and res.labels[0, 0] == -1 and res.labels[v, u] == 1
        T = _pose(_rotation([0.4, -0.7, 0.3]), (0.01, -0.02, 0.45))
        res = r.render(K, {1: T})
        assert _iou(res.masks[1], _analytic_mask(K, T, box, size)) > 0.95
        assert np.array_equal(res.masks[1], res.depth > 0)
        assert _iou(res.masks[1], res.alpha > 0.5) > 0.95


def test_renderer_uses_opencv_camera_axes():
    size, K = 96, np.array([[100.0, 0.0, 47.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
    with MeshRenderer({1: _box((0.04, 0.04, 0.04), colour=(255, 0, 0))}, size) as r:
        right = r.render(K, {1: _pose(t=(0.08, 0.0, 0.5))}).masks[1]
        down = r.render(K, {1: _pose(t=(0.0, 0.08, 0.5))}).masks[1]
    v, u = np.nonzero(right)
    assert u.min() > size / 2 and abs(v.mean() - 47.5) < 1
    v, u = np.nonzero(down)
    assert v.min() > size / 2 and abs(u.mean() - 47.5) < 1


def test_renderer_occlusion_visible_parts_and_light():
    size, K = 96, np.array([[100.0, 0.0, 47.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
    meshes = {1: _box((0.1, 0.1, 0.1), colour=(0, 0, 255)), 2: _box((0.05, 0.05, 0.05), colour=(0, 255, 0))}
    with MeshRenderer(meshes, size) as r:
        poses = {1: _pose(t=(0.0, 0.0, 0.6)), 2: _pose(t=(0.03, 0.0, 0.4))}
        res = r.render(K, poses)
        alone = r.render(K, {1: poses[1]})
        labels, depth = r.segment(K, poses)
        lit = r.render(K, poses, light=DirectionalLight(np.array([1.0, 0.0, 1.0]), ambient=0.5))
    assert np.array_equal(res.masks[1], alone.masks[1])
    assert (res.visible[1] & ~res.masks[1]).sum() == 0 and 0 < res.visible[1].sum() < res.masks[1].sum()
    assert np.array_equal(res.visible[2], res.masks[2]) and np.array_equal(labels, res.labels)
    assert np.array_equal(depth, res.depth)
    front = res.visible[2]
    inner = cv2.erode(front.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # edges blend (multisampling)
    assert np.all(res.colour[inner] == [0, 255, 0])
    assert np.allclose(res.depth[front], 0.4 - 0.025, atol=2e-3)
    # the light shades the flat colours (brighter on the side facing it) and keeps their hue
    lit_green = lit.colour[inner].astype(float)
    assert np.all(lit_green[:, [0, 2]] == 0) and np.ptp(lit_green[:, 1]) > 40
    assert 0.6 < lit_green[:, 1].mean() / 255 < 1.2


# --------------------------------------------------------------------------------- viewpoints


@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.1, -0.2, 0.97)])
def test_views_lie_on_the_hemispheres_and_look_at_the_centre(up):
    p = SynthesizeParams()
    centre = np.array([0.01, -0.02, 0.03])
    views = sample_views(300, centre, p, np.random.default_rng(3), up=np.array(up))
    radii = hemisphere_radii(p.radius_m, p.hemispheres)
    axis = np.asarray(up) / np.linalg.norm(up)
    seen_radii, elevations, rolls = set(), [], []
    for T in views:
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
        position = -T[:3, :3].T @ T[:3, 3]
        d = np.linalg.norm(position - centre)
        k = int(np.argmin(np.abs(radii - d)))
        assert abs(radii[k] - d) < 1e-9
        seen_radii.add(k)
        elevations.append(np.degrees(np.arcsin(np.dot(position - centre, axis) / d)))
        c = T[:3, :3] @ centre + T[:3, 3]
        assert np.allclose(c[:2], 0, atol=1e-9) and c[2] > 0
        up_cam = T[:3, :3] @ axis  # the world's up seen in the image: -y turned by the in-plane angle
        rolls.append(np.degrees(np.arctan2(up_cam[0], -up_cam[1])))
    assert min(elevations) >= 8 - 1e-9 and max(elevations) <= 85 + 1e-9
    assert len(seen_radii) > 25
    assert min(rolls) >= -30 - 1e-6 and max(rolls) <= 30 + 1e-6 and np.ptp(rolls) > 50
    again = sample_views(300, centre, p, np.random.default_rng(3), up=np.array(up))
    assert all(np.array_equal(a, b) for a, b in zip(views, again))


# -------------------------------------------------------------------------------- backgrounds


def test_inpainting_removes_the_objects_and_the_mix_renormalises(tmp_path):
    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.integers(60, 120, (120, 160, 3)).astype(np.uint8), (0, 0), 2)
    frame[40:70, 50:90] = (255, 0, 0)
    labels = np.zeros((120, 160), np.uint8)
    labels[41:69, 51:89] = 1  # a rendered mask a pixel short of the object
    clean = inpaint_objects(frame, labels, dilation_px=3)
    assert clean[40:70, 50:90, 0].max() < 160 and np.array_equal(clean[:20], frame[:20])
    assert folder_images("") == []
    with pytest.raises(ValueError, match="not a folder"):
        folder_images(tmp_path / "nowhere")
    cv2.imwrite(str(tmp_path / "a.png"), np.full((50, 70, 3), (0, 0, 255), np.uint8))
    files = folder_images(tmp_path)
    only_folder = Backgrounds(32, [], files, (0.5, 0.0, 0.5))
    assert np.allclose(only_folder.shares, [0, 0, 1])
    bg, source = only_folder.sample(rng)
    assert source == "folder" and bg.shape == (32, 32, 3) and np.all(bg == (255, 0, 0))
    mixed = Backgrounds(32, [clean], [], (0.5, 0.4, 0.1))
    assert np.allclose(mixed.shares, [0.5 / 0.9, 0.4 / 0.9, 0])
    sources = {mixed.sample(rng)[1] for _ in range(30)}
    assert sources == {"recorded", "procedural"}


# ------------------------------------------------------------------------------ synthetic set


def _tiny_params(**kw) -> SynthesizeParams:
    base = dict(images_per_object=6, image_size=64, occluder_probability=0.5, background_frames=3,
                preview_images=3)
    base.update(kw)
    return SynthesizeParams(**base)


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    meshes = {0: _box((0.12, 0.08, 0.06), seed=1), 3: _box((0.06, 0.06, 0.1), seed=2)}
    bg = Backgrounds(64, [], [], (0.5, 0.4, 0.1))
    out = tmp_path_factory.mktemp("synt") / "synthetic"
    metrics, previews = build_synthetic_set(meshes, K_FULL, WH, bg, _tiny_params(occluder_probability=1.0), out)
    return meshes, out, metrics, previews


def test_the_tiny_set_is_a_bop_dataset_that_reads_back(tiny_set):
    meshes, out, metrics, _ = tiny_set
    desc = json.loads((out / "objects.json").read_text())
    assert [(o["obj_id"], o["object"]) for o in desc["objects"]] == [(1, 0), (4, 3)]
    assert desc["image_size"] == 64 and np.allclose(desc["camera"]["K"], K_FULL) and desc["camera"]["width"] == 320
    infos = bop.read_models_info(out / "models" / "models_info.json")
    for o in desc["objects"]:
        model = bop.load_model_ply(out / o["mesh"])
        assert np.allclose(model.vertices, meshes[o["object"]].vertices * 1000.0, atol=1e-3)
        assert infos[o["obj_id"]]["diameter"] == pytest.approx(
            1000 * np.linalg.norm(meshes[o["object"]].extents), rel=1e-3)
    assert metrics["images"] == 12 and set(metrics["objects"]) == {"0", "3"}
    for o in desc["objects"]:
        scene = out / "train_synt" / f"{o['obj_id']:06d}"
        cams, gts = bop.read_scene_camera(scene / "scene_camera.json"), bop.read_scene_gt(scene / "scene_gt.json")
        gt_infos = bop.read_scene_gt_info(scene / "scene_gt_info.json")
        assert sorted(cams) == sorted(gts) == sorted(gt_infos) == list(range(6))
        models_mm = {d["obj_id"]: bop.load_model_ply(out / d["mesh"]).vertices for d in desc["objects"]}
        for im_id, objects in gts.items():
            assert objects[0]["obj_id"] == o["obj_id"] and cams[im_id]["depth_scale"] == 0.1
            rgb = cv2.imread(str(bop.image_file(scene, "rgb", im_id)))
            depth = bop.read_depth(bop.image_file(scene, "depth", im_id), 0.1)
            assert rgb.shape == (64, 64, 3) and depth.shape == (64, 64)
            for k, (gt, info) in enumerate(zip(objects, gt_infos[im_id])):
                mask = bop.read_mask(bop.image_file(scene, "mask", im_id, k))
                visib = bop.read_mask(bop.image_file(scene, "mask_visib", im_id, k))
                assert not (visib & ~mask).any() and info["px_count_all"] == mask.sum()
                assert np.all(np.isfinite(depth[visib]))
                # the pose in mm projects the model into its silhouette
                T = _pose(gt["cam_R_m2c"], gt["cam_t_m2c"] / 1000.0)
                model_m = models_mm[gt["obj_id"]] / 1000.0
                uv = project(cams[im_id]["cam_K"], T, model_m)
                x, y, w, h = info["bbox_obj"]
                cu, cv_ = uv.mean(axis=0)
                assert k > 0 or (x - 1 <= cu <= x + w and y - 1 <= cv_ <= y + h)  # an occluder may leave the crop
                px = np.round(uv).astype(int)
                inside = (px >= 0).all(1) & (px < 64).all(1)
                grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
                assert grown[px[inside, 1], px[inside, 0]].mean() > 0.98
                # the depth of the visible part is the model's distance there
                z = model_m @ T[:3, :3].T + T[:3, 3]
                assert np.all((depth[visib] > z[:, 2].min() - 2e-3) & (depth[visib] < z[:, 2].max() + 2e-3))
            if len(objects) > 1:
                assert gt_infos[im_id][0]["visib_fract"] < 1.0
                assert gt_infos[im_id][0]["visib_fract"] >= 0.3


def test_occluders_hide_part_of_the_target_and_the_preview_shows_it(tiny_set, tmp_path):
    from stages.memorization.synthetic_preview import write_preview

    _, out, metrics, previews = tiny_set
    for m in metrics["objects"].values():
        assert m["occluded_share"] > 0.5 and 0.3 <= m["visib_fract_mean"] < 1.0
    write_preview(previews, tmp_path / "preview.png")
    grid = cv2.imread(str(tmp_path / "preview.png"))
    assert grid.shape == (2 * 64 + 2, 3 * 64 + 4, 3)


def test_the_set_is_the_same_for_the_same_params(tmp_path):
    meshes = {0: _box((0.1, 0.07, 0.05), seed=4), 1: _box((0.05, 0.05, 0.08), seed=5)}
    p = _tiny_params(images_per_object=3)
    runs = []
    for name in ("a", "b"):
        build_synthetic_set(meshes, K_FULL, WH, Backgrounds(64, [], [], p.background_mix, seed=p.seed), p,
                            tmp_path / name)
        runs.append(sorted((f.relative_to(tmp_path / name), f.read_bytes())
                           for f in (tmp_path / name).rglob("*") if f.is_file()))
    assert runs[0] == runs[1]
    build_synthetic_set(meshes, K_FULL, WH, Backgrounds(64, [], [], p.background_mix), dataclasses.replace(p, seed=1),
                        tmp_path / "c")
    assert (tmp_path / "c/train_synt/000001/rgb/000000.png").read_bytes() != \
        (tmp_path / "a/train_synt/000001/rgb/000000.png").read_bytes()


def test_bad_meshes_are_refused_with_the_object_and_file(tmp_path):
    with pytest.raises(ValueError, match="no object meshes"):
        load_meshes(tmp_path)
    _box((0.1, 0.1, 0.1)).export(tmp_path / "object_0.ply")
    with pytest.raises(ValueError, match=r"object 2: .*object_2\.ply is missing"):
        load_meshes(tmp_path, expected=[0, 2])
    (tmp_path / "object_1.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nend_header\n")
    with pytest.raises(ValueError, match=r"object 1: .*object_1\.ply"):
        load_meshes(tmp_path)
    (tmp_path / "object_1.ply").unlink()
    _box((0.004, 0.004, 0.004)).export(tmp_path / "object_5.ply")
    with pytest.raises(ValueError, match=r"object 5: .*object_5\.ply is 0\.69 cm across, below 1 cm"):
        load_meshes(tmp_path)
    (tmp_path / "object_5.ply").unlink()
    assert list(load_meshes(tmp_path, expected=[0])) == [0]


# ------------------------------------------------------------------- the stage's work, on files


def _write_inputs(root: Path) -> dict:
    """A recording of 4 frames (a red block on a textured table), the block's rendered masks for
    frames 1 and 3, poses.json and the block's mesh: the synthesize stage's inputs."""
    from stages.recording.messages import CAMERA_FRAME
    from stages.recording.writer import RecordingWriter

    rng = np.random.default_rng(0)
    table = cv2.GaussianBlur(rng.integers(40, 200, (240, 320, 3)).astype(np.uint8), (0, 0), 3)
    (root / "masks").mkdir(parents=True)
    (root / "meshes").mkdir()
    (root / "poses").mkdir()
    with RecordingWriter(root / "recording.mcap") as w:
        w.write_static_transforms(1_000, [("world", CAMERA_FRAME, np.eye(4))])
        for i in range(4):
            rgb = table.copy()
            rgb[100:140, 120 + 10 * i:180 + 10 * i] = (255, 0, 0)
            w.write_frame(2_000 + i * 100_000_000, rgb, np.full((240, 320), 600, np.uint16), K_FULL)
            if i in (1, 3):
                labels = np.zeros((240, 320), np.uint8)
                labels[100:140, 120 + 10 * i:180 + 10 * i] = 1
                cv2.imwrite(str(root / "masks" / f"{i:06d}.png"), labels)
    _box((0.1, 0.06, 0.05), colour=(255, 0, 0)).export(root / "meshes" / "object_0.ply")
    poses = {"frame": "world", "objects": {"0": [{"index": i, "stamp_ns": 0, "T_world_object": np.eye(4).tolist()}
                                                 for i in range(4)]}}
    (root / "poses" / "poses.json").write_text(json.dumps(poses))
    return {"meshes_dir": root / "meshes", "recording_path": root / "recording.mcap", "masks_dir": root / "masks",
            "poses_dir": root / "poses"}


def test_synthesize_on_files_uses_the_recorded_frames_without_their_objects(tmp_path):
    inputs = _write_inputs(tmp_path / "in")
    p = _tiny_params(images_per_object=8, background_mix=[1.0, 0.0, 0.0], background_window=[0.9, 1.0],
                     shading=0.0, brightness=0.0, contrast=0.0, saturation=0.0, hue_deg=0.0, noise_std=0.0,
                     blur_probability=0.0, directional_light_probability=0.0)
    metrics = synthesize(**inputs, params=p, out_dir=tmp_path / "synthetic", preview_path=tmp_path / "preview.png")
    assert metrics["objects"]["0"]["backgrounds"] == {"recorded": 8}
    assert metrics["objects"]["0"]["occluded_share"] == 0.0  # one object: nothing to hide it
    assert cv2.imread(str(tmp_path / "preview.png")).shape == (64, 3 * 64 + 4, 3)
    scene = tmp_path / "synthetic" / "train_synt" / "000001"
    for im_id in range(8):
        rgb = cv2.imread(str(bop.image_file(scene, "rgb", im_id)))[..., ::-1].astype(int)
        mask = bop.read_mask(bop.image_file(scene, "mask", im_id, 0))
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        red = (rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
        assert red[inner].mean() > 0.95  # the rendered block ...
        assert red[~grown].mean() < 0.01  # ... and no recorded block behind it


@pytest.mark.slow
def test_a_larger_set_hits_the_occlusion_targets():
    """Two objects, 150 images each, the default params but the size: occluded share and the
    occluded targets' visible shares as asked."""
    import tempfile

    meshes = {0: _box((0.12, 0.08, 0.06), seed=1), 1: _box((0.05, 0.05, 0.15), seed=2)}
    p = dataclasses.replace(SynthesizeParams(), images_per_object=150, image_size=96)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "synthetic"
        metrics, _ = build_synthetic_set(meshes, K_FULL, WH, Backgrounds(96, [], [], p.background_mix), p, out)
        for o in (1, 2):
            infos = bop.read_scene_gt_info(out / "train_synt" / f"{o:06d}" / "scene_gt_info.json")
            occluded = [v[0]["visib_fract"] for v in infos.values() if len(v) > 1]
            free = [v[0]["visib_fract"] for v in infos.values() if len(v) == 1]
            assert 0.18 <= len(occluded) / len(infos) <= 0.4
            assert min(occluded) >= 0.3 and 0.4 <= np.median(occluded) <= 0.9
            assert np.median(free) > 0.97
    assert metrics["images"] == 300


def test_simplified_meshes_keep_their_shape_and_colours():
    from stages.memorization.rendering import simplified

    sphere = trimesh.creation.icosphere(5, 0.05)
    rgb = (np.clip(sphere.vertices * 10 + 0.5, 0, 1) * 255).astype(np.uint8)  # colour = position
    sphere.visual.vertex_colors = np.c_[rgb, np.full(len(rgb), 255, np.uint8)]
    small = simplified(sphere, 2000)
    assert len(small.faces) <= 2000 and simplified(small, 2000) is small
    expected = np.clip(small.vertices * 10 + 0.5, 0, 1) * 255
    assert np.abs(small.visual.vertex_colors[:, :3] - expected).mean() < 4
    K = np.array([[150.0, 0.0, 47.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]])
    with MeshRenderer({1: sphere, 2: small}, 96) as r:
        full, light = r.render(K, {1: _pose(t=(0, 0, 0.4))}), r.render(K, {2: _pose(t=(0, 0, 0.4))})
    assert _iou(full.masks[1], light.masks[2]) > 0.98


def test_a_range_param_of_the_wrong_length_is_refused_by_name(tmp_path):
    meshes = {0: _box((0.1, 0.07, 0.05))}
    with pytest.raises(ValueError, match=r"synthesize\.crop_margin must be two numbers"):
        build_synthetic_set(meshes, K_FULL, WH, Backgrounds(64, [], [], (0, 1, 0)), _tiny_params(crop_margin=[1.2]),
                            tmp_path)
