"""What to grasp in each test scene: the objects ``estimate_pose`` found in one test image,
each at its estimated pose carried into the world by that image's camera pose, with its
grasp set and surface points of its mesh (for the other trials' collision checks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.grasping.execution import GraspTarget
from stages.grasping.object_grasps import load_grasps


def image_cameras(recording: Path) -> dict[tuple[int, int], np.ndarray]:
    """{(scene_id, im_id): T_world_cam (4, 4)} from a test recording's ``test_image`` events."""
    from stages.recording.reader import Recording

    out = {}
    for ev in Recording(recording).poke_events():
        if ev.get("event") == "test_image":
            out[(int(ev["scene_id"]), int(ev["im_id"]))] = np.asarray(ev["T_world_cam"], dtype=np.float64)
    if not out:
        raise ValueError(f"{recording}: no test_image events, so no camera pose per test image")
    return out


def scene_clouds(recording: Path, cameras: dict, view: int, voxel_m: float, min_height_m: float,
                 T_world_cam_view: np.ndarray | None = None) -> dict[int, np.ndarray]:
    """{scene_id: (N, 3) world points}: test image ``view`` of each scene back-projected from its
    depth with its camera pose (``cameras``, or ``T_world_cam_view``), those more than
    ``min_height_m`` above the table (world z = 0), one per ``voxel_m`` cube. Everything the
    camera saw, the objects nobody modelled (a fixed one) included."""
    from stages.geometry.camera import PinholeCamera
    from stages.geometry.transforms import transform_points
    from stages.memorization.recognition import bop_image_ids
    from stages.recording.reader import Recording

    rec = Recording(recording)
    ids = bop_image_ids(rec.poke_events(), len(rec))
    frames = [i for i, (_, im) in enumerate(ids) if im == view]
    out = {}
    for frame in rec.frames(frames):
        k = ids[frame.index][0]
        T = cameras[(k, view)] if T_world_cam_view is None else T_world_cam_view
        depth = frame.depth
        pts, _ = PinholeCamera(frame.K, depth.shape[1], depth.shape[0]).backproject(depth)
        world = transform_points(T, pts)
        world = world[world[:, 2] > min_height_m]
        out[k] = np.unique(np.floor(world / voxel_m), axis=0) * voxel_m + voxel_m / 2
    return out


def object_models(meshes_dir: Path, count: int) -> dict[int, tuple]:
    """{obj_id: (mesh, (count, 3) surface points)} of ``object_<id>.ply`` (object frame, m;
    obj_id = id + 1)."""
    import trimesh

    from stages.memorization.synthetic_set import load_meshes

    return {oid + 1: (m, np.asarray(trimesh.sample.sample_surface(m, count, seed=0)[0]))
            for oid, m in load_meshes(meshes_dir).items()}


def estimated_targets(poses_json: Path, cameras: dict, grasps_dir: Path, models: dict[int, tuple],
                      view: int, T_world_cam_view: np.ndarray | None = None) -> dict[int, list[GraspTarget]]:
    """{scene_id: targets} from ``estimate_pose``'s ``poses.json``: image ``view`` of each scene,
    each found object at T_world_cam . T_cam_object (after ICP), T_world_cam from ``cameras``
    (:func:`image_cameras`) or ``T_world_cam_view`` where given (a calibrated camera), with
    ``grasps_dir/object_<obj_id - 1>.json``'s grasps (none where it has no grasp set) and the
    up they were planned for, and its mesh and points from ``models`` (:func:`object_models`)."""
    data = json.loads(Path(poses_json).read_text())
    out: dict[int, list[GraspTarget]] = {}
    for im in data["images"]:
        if int(im["im_id"]) != view:
            continue
        k = int(im["scene_id"])
        if (k, view) not in cameras:
            raise ValueError(f"{poses_json}: scene {k} image {view} has no camera pose in the test recording")
        T_world_cam = cameras[(k, view)] if T_world_cam_view is None else T_world_cam_view
        targets = []
        for found in im["objects"]:
            obj_id = int(found["obj_id"])
            path = Path(grasps_dir) / f"object_{obj_id - 1}.json"
            grasps, record = load_grasps(path) if path.is_file() else ([], {})
            mesh, points = models.get(obj_id, (None, np.zeros((0, 3))))
            up = np.asarray(record["up"], dtype=np.float64) if "up" in record else None
            targets.append(GraspTarget(obj_id, T_world_cam @ np.asarray(found["T_cam_object_icp"], dtype=np.float64),
                                       grasps, points, mesh, up))
        out[k] = targets
    return out
