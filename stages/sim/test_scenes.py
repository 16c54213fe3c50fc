"""Test scenes (the paper's Sec. III-C test images): the world's objects on the same table at
new random resting poses, seen from a few cameras, the images the memorized objects are later
recognised in.

Per scene a few of the movable objects are dropped, tilted and turned, onto the table inside
a region in front of the camera and left to settle in pybullet; the world's fixed objects stay
where ``world.json`` puts them, each present with some probability. The views go into a ROS 2
MCAP recording like the poke recording (the boundary: recognition reads only that), and the
simulator's ground truth into a BOP-layout folder for evaluation. World frame: z up, the table
top at z = 0; metres and radians inside, millimetres only in the BOP files.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.params import non_negative, param, positive, share
from stages.geometry.transforms import (invert, make_transform, pose_to_transform, quat_to_matrix, rotation_about_z,
                                        rotvec_to_matrix, transform_to_pose)
from stages.sim.test_views import body_mask, full_masks, outline, preview_grid, render_from, view_poses
from stages.sim.world import SceneParams

#: where an object that is not in a scene waits: far beyond the camera's far clipping plane
_PARKED = np.array([-1000.0, -1000.0, 1000.0])
_PARKED_STEP_M = 10.0
#: an object whose lowest point ends below this height (m) has fallen off or into the table
_LOWEST_Z_M = -0.01
#: visible fraction below which an object instance counts as occluded (metric ``occluded_share``)
_OCCLUDED_BELOW = 0.95
_PREVIEW_IMAGES = 6


@dataclass
class TestScenesParams:
    """Config section ``test_scenes``."""

    __test__ = False  # a params class, not a pytest test class

    scenes: int = positive(20)  # BOP scenes, each a new arrangement of the objects
    views: int = positive(3)  # images per scene: view 0 is the scene's own camera, the others over the table
    seed: int = non_negative(1000)  # scene k draws from seed + k (other seeds than the scene stage's)
    objects_min: int = positive(1)  # movable objects per scene, drawn without replacement
    objects_max: int = positive(3)
    fixed_object_probability: float = share(0.5)  # each fixed object is present with this probability
    # where the objects are dropped (world x, y, metres): in front of the camera, in view
    region_min: tuple[float, float] = param((0.38, -0.18))
    region_max: tuple[float, float] = param((0.66, 0.18))
    min_gap_m: float = non_negative(0.0)  # 0: objects may touch and occlude each other (never interpenetrate)
    # share of the footprint radii (world.json footprint_radius_m) two centres keep apart: below 1
    # objects stand closer than their bounding circles; the collision shapes decide the rest
    footprint_factor: float = param(0.7, gt=0, le=1)
    tilt_max_deg: float = param(25.0, ge=0, le=90)  # random tilt of the drop pose, degrees
    drop_height_m: float = non_negative(0.003)  # the lowest point's height above the table at the drop
    settle_s: float = positive(1.5)  # simulated seconds of physics after the drop
    max_tries: int = positive(200)  # random positions tried per object
    scene_tries: int = positive(20)  # arrangements tried per scene (sub-seeds) before giving up
    view_distance_m: tuple[float, float] = param((0.55, 0.95), gt=0)  # camera to the objects' centroid
    view_elevation_deg: tuple[float, float] = param((30.0, 65.0), gt=0, lt=90)  # above the table plane
    # about world z, from the direction of the centroid to the scene camera
    view_azimuth_deg: tuple[float, float] = param((-50.0, 50.0), ge=-180, le=180)


@dataclass
class _Scene:
    """One settled arrangement: present objects (indices into world.json ``objects``, ascending)
    and their resting poses ``T_world_object`` (4, 4) metres, and the sub-seed that gave it."""

    present: list[int]
    poses: dict[int, np.ndarray]
    attempt: int


def check_params(desc: dict, params: TestScenesParams) -> None:
    """ValueError naming the key when the world or the params cannot give test scenes."""
    movable = [o["name"] for o in desc["objects"] if not o["fixed"]]
    if not movable:
        raise ValueError("the world has no movable objects (scene.objects: every object is fixed); "
                         "test scenes need at least one object that can be placed")
    if params.objects_min > params.objects_max:
        raise ValueError(f"test_scenes.objects_min ({params.objects_min}) is above "
                         f"test_scenes.objects_max ({params.objects_max})")
    if params.objects_min > len(movable):
        raise ValueError(f"test_scenes.objects_min is {params.objects_min} but the world has only "
                         f"{len(movable)} movable object(s) (scene.objects: {movable})")
    lo, hi = np.array(params.region_min), np.array(params.region_max)
    if not np.all(lo < hi):
        raise ValueError(f"test_scenes.region_min {list(params.region_min)} must be below "
                         f"test_scenes.region_max {list(params.region_max)} in x and y")
    for key in ("view_distance_m", "view_elevation_deg", "view_azimuth_deg"):
        a, b = getattr(params, key)
        if a > b:
            raise ValueError(f"test_scenes.{key} is [{a}, {b}]: the first value is the lower bound")


def _reset(world, uid: int, T: np.ndarray) -> None:
    pos, quat = transform_to_pose(T)
    world.p.resetBasePositionAndOrientation(uid, pos.tolist(), quat.tolist(), physicsClientId=world.cid)
    world.p.resetBaseVelocity(uid, [0, 0, 0], [0, 0, 0], physicsClientId=world.cid)


def _park(world, uid: int, k: int) -> None:
    _reset(world, uid, make_transform(None, _PARKED + [k * _PARKED_STEP_M, 0.0, 0.0]))


def _drop_pose(rng: np.random.Generator, R_world: np.ndarray, vertices: np.ndarray, xy: np.ndarray,
               params: TestScenesParams) -> np.ndarray:
    """``T_world_object`` (4, 4): the world.json orientation ``R_world`` (3, 3) turned by a random
    yaw and tilted about a random horizontal axis by up to ``tilt_max_deg``, at ``xy`` (2,) m, its
    lowest model vertex (``vertices`` (N, 3) object frame, m) ``drop_height_m`` above the table."""
    yaw = rng.uniform(-np.pi, np.pi)
    axis_angle = rng.uniform(-np.pi, np.pi)
    tilt = np.deg2rad(rng.uniform(0.0, params.tilt_max_deg))
    R_tilt = rotvec_to_matrix(tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0]))
    R = R_tilt @ rotation_about_z(yaw) @ R_world
    z = -float(np.min(vertices @ R[2])) + params.drop_height_m
    return make_transform(R, [xy[0], xy[1], z])


def _place(world, desc: dict, models: list, i: int, placed: dict[int, np.ndarray], params: TestScenesParams,
           rng: np.random.Generator) -> np.ndarray | None:
    """A drop pose for object ``i`` clear of the ``placed`` ones (index -> pose; their bodies
    stand there), or None after ``max_tries`` positions. Leaves the body at the pose found."""
    objs = desc["objects"]
    uid = world.objects[objs[i]["name"]]
    R_world = quat_to_matrix(np.array(objs[i]["quaternion_xyzw"]))
    lo, hi = np.array(params.region_min), np.array(params.region_max)
    r_i = params.footprint_factor * objs[i]["footprint_radius_m"]
    for _ in range(params.max_tries):
        xy = rng.uniform(lo, hi)
        T = _drop_pose(rng, R_world, models[i].vertices, xy, params)
        if any(np.hypot(*(xy - Tj[:2, 3])) < r_i + params.footprint_factor * objs[j]["footprint_radius_m"]
               + params.min_gap_m for j, Tj in placed.items()):
            continue
        _reset(world, uid, T)
        if not any(pt[8] < params.min_gap_m for j in placed for pt in world.p.getClosestPoints(
                uid, world.objects[objs[j]["name"]], params.min_gap_m, physicsClientId=world.cid)):
            return T
    return None


def _on_table(desc: dict, T: np.ndarray, vertices: np.ndarray) -> bool:
    t = desc["table"]
    half = np.array(t["size_m"][:2]) / 2
    inside = np.all(np.abs(T[:2, 3] - np.array(t["centre_xy"])) <= half)
    return bool(inside and float(np.min(vertices @ T[2, :3]) + T[2, 3]) >= _LOWEST_Z_M)


def _arrange(world, desc: dict, models: list, params: TestScenesParams, rng: np.random.Generator) -> dict | None:
    """Draw which objects are present and drop them; after ``settle_s`` of physics, their
    resting poses (index -> (4, 4)), or None if one could not be placed or left the table."""
    objs = desc["objects"]
    movable = [i for i, o in enumerate(objs) if not o["fixed"]]
    fixed = [i for i, o in enumerate(objs) if o["fixed"]]
    n = int(rng.integers(params.objects_min, min(params.objects_max, len(movable)) + 1))
    chosen = sorted(int(i) for i in rng.choice(movable, size=n, replace=False))
    fixed_present = [i for i in fixed if rng.random() < params.fixed_object_probability]
    for k, o in enumerate(objs):
        _park(world, world.objects[o["name"]], k)
    placed: dict[int, np.ndarray] = {}
    for i in fixed_present:
        placed[i] = pose_to_transform(np.array(objs[i]["position"]), np.array(objs[i]["quaternion_xyzw"]))
        _reset(world, world.objects[objs[i]["name"]], placed[i])
    for i in chosen:
        T = _place(world, desc, models, i, placed, params, rng)
        if T is None:
            return None
        placed[i] = T
    world.settle(params.settle_s)
    poses = {i: world.object_pose(objs[i]["name"]) for i in sorted(placed)}
    if not all(_on_table(desc, poses[i], models[i].vertices) for i in chosen):
        return None
    return poses


def settle_scene(world, desc: dict, models: list, params: TestScenesParams, k: int,
                 initial_state: int) -> tuple[_Scene, np.random.Generator]:
    """Scene ``k``'s arrangement, re-drawn with the next sub-seed (``(seed + k, attempt)``) while
    an object cannot be placed or ends off the table. Every attempt starts from the pybullet
    state ``initial_state`` (``saveState`` of the freshly built world), so a scene does not
    depend on the scenes before it. Returns the generator that drew it too (the views and the
    depth noise draw from it next). ValueError naming the scene and the region after
    ``scene_tries``."""
    for attempt in range(params.scene_tries):
        world.p.restoreState(initial_state, physicsClientId=world.cid)
        rng = np.random.default_rng([params.seed + k, attempt])
        poses = _arrange(world, desc, models, params, rng)
        if poses is not None:
            return _Scene(sorted(poses), poses, attempt), rng
    raise ValueError(
        f"test scene {k}: could not drop the objects inside test_scenes.region_min {list(params.region_min)} .. "
        f"region_max {list(params.region_max)} without overlap and have them rest on the table after "
        f"{params.scene_tries} arrangements ({params.max_tries} positions per object); enlarge the region, "
        f"lower test_scenes.objects_max or test_scenes.min_gap_m")


def open_test_world(world_json: Path, scene: SceneParams):
    """A SimWorld (``scene.depth_noise``) with the arm held at home, the same arm set-up as a
    simulation session."""
    from stages.robot.interface import MotionLimits, Workspace
    from stages.robot.pybullet_arm import PybulletArm
    from stages.sim.session import robot_base_in_world
    from stages.sim.world import SimWorld

    r = scene.robot
    world = SimWorld(world_json, scene.depth_noise, noise_seed=scene.seed)
    try:
        arm = PybulletArm(world, MotionLimits(r.max_linear_speed, r.max_linear_accel, r.max_joint_speed,
                                              r.max_joint_accel),
                          Workspace(r.workspace_min, r.workspace_max), tracking_stop_m=r.tracking_stop_m,
                          T_world_base=robot_base_in_world(scene))
    except Exception:
        world.close()
        raise
    return world, arm


def make_test_scenes(*, world_dir: Path, scene: SceneParams, params: TestScenesParams, recording_path: Path,
                     gt_dir: Path, preview_path: Path, progress: Callable[..., Any], log: logging.Logger) -> dict:
    """Settle ``params.scenes`` test scenes in the world of ``world_dir`` (the ``scene``
    stage's, with ``world.json``) and record ``params.views`` images of each.

    Writes the recording to ``recording_path`` (one frame, joint state and ``test_image`` event
    per image, stamps one second apart), the simulator's ground truth in the BOP layout into
    ``gt_dir`` and a grid of a few images with the visible masks' outlines to ``preview_path``.
    ``progress(iterable, desc=, unit=)`` wraps the loop over scenes. Returns the metrics:
    images, scenes, objects_per_scene_mean, mean_visib_fract, occluded_share."""
    import imageio.v3 as iio

    from stages.recording.writer import RecordingWriter

    world_json = Path(world_dir) / "world.json"
    desc = json.loads(world_json.read_text())
    check_params(desc, params)
    models = write_models(Path(world_dir), desc, Path(gt_dir))
    with RecordingWriter(recording_path) as writer:
        recorder = _Recorder(desc, params, Path(gt_dir), writer, log)
        world, arm = open_test_world(world_json, scene)
        try:
            initial_state = world.p.saveState(physicsClientId=world.cid)
            for k in progress(range(params.scenes), desc="test scenes", unit="scene"):
                settled, rng = settle_scene(world, desc, models, params, k, initial_state)
                recorder.record_scene(world, arm, settled, k, rng)
        finally:
            world.close()
    recorder.write_index()
    iio.imwrite(preview_path, preview_grid(recorder.previews))
    visib = np.array(recorder.visib_fracts)
    return {
        "images": recorder.frames,
        "scenes": params.scenes,
        "objects_per_scene_mean": float(np.mean([len(s["objects"]) for s in recorder.scenes])),
        "mean_visib_fract": float(visib.mean()),  # every scene holds an object: never empty
        "occluded_share": float(np.mean(visib < _OCCLUDED_BELOW)),
    }


def write_models(world_dir: Path, desc: dict, gt_dir: Path) -> list:
    """Each world object's true model (trimesh, object frame, metres) as ``gt_dir/models/
    obj_%06d.ply`` (mm, texture baked into vertex colours) with ``models_info.json`` and
    ``gt_dir/objects.json``; obj_id = 1 + the object's index in world.json ``objects``.
    Returns the models, in metres."""
    import trimesh

    from stages.memorization.bop import write_model_ply, write_models_info
    from stages.memorization.models_info import model_info

    models, infos, entries = [], {}, []
    for k, o in enumerate(desc["objects"]):
        mesh = trimesh.load(world_dir / o["model"], force="mesh", process=False)
        obj_id = k + 1
        rel = f"models/obj_{obj_id:06d}.ply"
        write_model_ply(gt_dir / rel, mesh)
        infos[obj_id] = model_info(np.asarray(mesh.vertices) * 1000.0)
        entries.append({"obj_id": obj_id, "name": o["name"], "fixed": bool(o["fixed"]), "model": rel})
        models.append(mesh)
    write_models_info(gt_dir / "models" / "models_info.json", infos)
    (gt_dir / "objects.json").write_text(json.dumps(
        {"objects": entries, "note": "simulator ground truth: only evaluation stages may read this"}, indent=2))
    return models


class _Recorder:
    """Renders a settled scene's views and writes each image into the recording (``writer``, a
    :class:`~stages.recording.writer.RecordingWriter`; ``/tf_static`` is written at once) and
    the BOP ground truth (``gt_dir/test/%06d/``); keeps the index (``scenes``), the visible
    fractions and the preview images."""

    def __init__(self, desc: dict, params: TestScenesParams, gt_dir: Path, writer, log: logging.Logger):
        self.desc, self.params, self.gt_dir, self.writer, self.log = desc, params, gt_dir, writer, log
        self.frames = 0
        self.scenes: list[dict] = []
        self.visib_fracts: list[float] = []
        self.previews: list[np.ndarray] = []
        total = params.scenes * params.views
        self.preview_frames = set(np.linspace(0, total - 1, min(_PREVIEW_IMAGES, total)).round().astype(int).tolist())
        self.write_static()

    def stamp_ns(self, frame: int) -> int:
        from stages.sim.session import EPOCH_NS

        return EPOCH_NS + frame * 1_000_000_000

    def write_static(self) -> None:
        """``/tf_static``: world -> base_link -> base (the UR controller's frame) and world -> the
        scene camera (view 0), the frames of the poke recording."""
        from stages.robot.ur5_model import T_BASELINK_BASE_YAW

        self.writer.write_static_transforms(self.stamp_ns(0), [
            ("world", "base_link", make_transform(None, self.desc["robot"]["base_xyz"])),
            ("base_link", "base", make_transform(rotation_about_z(T_BASELINK_BASE_YAW), None)),
            ("world", "camera_color_optical_frame", np.array(self.desc["camera"]["T_world_cam"])),
        ])

    def record_scene(self, world, arm, settled: _Scene, k: int, rng: np.random.Generator) -> None:
        """Render, record and write the ground truth of scene ``k``'s views."""
        from stages.memorization.bop import write_scene_camera, write_scene_gt, write_scene_gt_info

        p = self.params
        names = [self.desc["objects"][i]["name"] for i in settled.present]
        target = np.mean([settled.poses[i][:3, 3] for i in settled.present], axis=0)
        cams = view_poses(rng, p.views, world.T_world_cam, target, p.view_distance_m, p.view_elevation_deg,
                          p.view_azimuth_deg)
        scene_dir = self.gt_dir / "test" / f"{k:06d}"
        cameras, gts, infos, images = {}, {}, {}, []
        for v, T_world_cam in enumerate(cams):
            cameras[v], gts[v], infos[v] = self._record_image(world, arm, settled, scene_dir, k, v, T_world_cam, rng)
            images.append({"im_id": v, "frame": self.frames - 1, "stamp_ns": self.stamp_ns(self.frames - 1),
                           "T_world_cam": T_world_cam.tolist()})
        write_scene_camera(scene_dir / "scene_camera.json", cameras)
        write_scene_gt(scene_dir / "scene_gt.json", gts)
        write_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
        self.scenes.append({
            "scene_id": k, "sub_seed": [p.seed + k, settled.attempt],
            "objects": [{"obj_id": i + 1, "name": self.desc["objects"][i]["name"],
                         "fixed": bool(self.desc["objects"][i]["fixed"]),
                         "T_world_object": settled.poses[i].tolist()} for i in settled.present],
            "images": images,
        })
        self.log.info("test scene %d: %s (arrangement %d)", k, ", ".join(names), settled.attempt)

    def _record_image(self, world, arm, settled: _Scene, scene_dir: Path, k: int, v: int, T_world_cam: np.ndarray,
                      rng: np.random.Generator) -> tuple[dict, list[dict], list[dict]]:
        """One image from ``T_world_cam`` (depth noise drawn from ``rng``): recorded (frame, joint
        state, event), its depth and masks written; returns its scene_camera entry, scene_gt list
        and scene_gt_info list."""
        from stages.memorization.bop import gt_info, image_file, write_depth, write_mask
        from stages.sim.depth_noise import apply_depth_noise, depth_to_millimetres

        rgb, depth_true, seg = render_from(world, T_world_cam)
        depth_mm = depth_to_millimetres(apply_depth_noise(depth_true, world.depth_noise, rng))
        stamp = self.stamp_ns(self.frames)
        self.writer.write_frame(stamp, rgb, depth_mm, world.camera.K)
        self.writer.write_joint_state(stamp, arm.joint_names, arm.joint_positions(), arm.joint_velocities())
        self.writer.write_poke_event(stamp, {"event": "test_image", "scene_id": k, "im_id": v,
                                             "T_world_cam": T_world_cam.tolist()})
        write_depth(image_file(scene_dir, "depth", v), depth_mm / 1000.0, 1.0)
        uids = [world.objects[self.desc["objects"][i]["name"]] for i in settled.present]
        full = full_masks(world, T_world_cam, uids)
        T_cam_world = invert(T_world_cam)
        gts, infos, visible = [], [], []
        for j, (i, uid) in enumerate(zip(settled.present, uids)):
            vis = body_mask(seg, uid)
            T = T_cam_world @ settled.poses[i]
            gts.append({"obj_id": i + 1, "cam_R_m2c": T[:3, :3], "cam_t_m2c": T[:3, 3] * 1000.0})
            infos.append(gt_info(full[uid], vis, depth_mm > 0))
            write_mask(image_file(scene_dir, "mask", v, j), full[uid])
            write_mask(image_file(scene_dir, "mask_visib", v, j), vis)
            self.visib_fracts.append(infos[-1]["visib_fract"])
            visible.append(vis)
        if self.frames in self.preview_frames:
            self.previews.append(outline(rgb, visible))
        self.frames += 1
        camera = {"cam_K": world.camera.K, "depth_scale": 1.0, "cam_R_w2c": T_cam_world[:3, :3],
                  "cam_t_w2c": T_cam_world[:3, 3] * 1000.0}
        return camera, gts, infos

    def write_index(self) -> None:
        """``gt_dir/scenes.json``: per scene its objects with ``T_world_object`` (4, 4) metres, and
        per image its recording frame index, stamp and ``T_world_cam``."""
        (self.gt_dir / "scenes.json").write_text(json.dumps({
            "note": "simulator ground truth: only evaluation stages may read this",
            "scenes": self.scenes}, indent=2))
