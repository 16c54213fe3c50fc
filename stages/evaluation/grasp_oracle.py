"""The grasp oracle: grasps planned on each test scene's true models and executed at the
true poses, through the same planner, choice and execution as ``grasp``: what is left of
the failures is the planner's and the gripper's, not the perception's."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stages.grasping.execution import GraspParams, GraspTarget
from stages.grasping.params import GraspPlanParams


def true_object_grasps(test_gt: Path, plan: GraspPlanParams, log: logging.Logger) -> dict[int, tuple]:
    """{obj_id: (grasps, surface points (N, 3) m, name, mesh m)} of the movable true models (BOP PLY,
    mm), planned with the model frame's +z as up (the models stand upright in their frames)."""
    import trimesh

    from stages.grasping.gripper import load_wsg50
    from stages.grasping.planner import plan_grasps
    from stages.memorization.bop import load_model_ply

    gripper = load_wsg50(plan.stroke_m)
    out = {}
    for obj in json.loads((Path(test_gt) / "objects.json").read_text())["objects"]:
        if obj["fixed"]:
            continue
        mesh = load_model_ply(Path(test_gt) / "models" / f"obj_{int(obj['obj_id']):06d}.ply")
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices) / 1000.0, mesh.faces, process=False)
        result = plan_grasps(mesh, np.array([0.0, 0.0, 1.0]), gripper, plan)
        if result.reason:
            log.warning("oracle: %s has no grasp: %s", obj["name"], result.reason)
        points = np.asarray(trimesh.sample.sample_surface(mesh, 1500, seed=0)[0])
        out[int(obj["obj_id"])] = (result.grasps, points, obj["name"], mesh)
    return out


def oracle_trials(test_gt: Path, world_dir: Path, scene, test_params, plan: GraspPlanParams, p: GraspParams,
                  workdir: Path, progress: Callable[..., Any], log: logging.Logger,
                  test_recording: Path | None = None) -> tuple[list, list, dict]:
    """The oracle's (trials, truth, {obj_id: name}) in every test scene ``grasp`` tries, keeping
    clear of what the camera saw in ``test_recording`` as ``grasp`` does."""
    from stages.grasping.targets import image_cameras, scene_clouds
    from stages.sim.grasp_trials import grasp_test_scenes

    models = true_object_grasps(test_gt, plan, log)
    scenes = {int(s["scene_id"]): s for s in json.loads((Path(test_gt) / "scenes.json").read_text())["scenes"]}

    def targets_of(k: int) -> list[GraspTarget]:
        return [GraspTarget(int(o["obj_id"]), np.asarray(o["T_world_object"]), models[int(o["obj_id"])][0],
                            models[int(o["obj_id"])][1], models[int(o["obj_id"])][3], np.array([0.0, 0.0, 1.0]))
                for o in scenes.get(k, {}).get("objects", []) if int(o["obj_id"]) in models]

    clouds = {} if test_recording is None else scene_clouds(test_recording, image_cameras(test_recording), p.view,
                                                            p.cloud_voxel_m, p.cloud_min_height_m)
    trials, truth = grasp_test_scenes(world_dir, scene, test_params, targets_of, p, plan, workdir, progress, log,
                                      clouds.get)
    return trials, truth, {k: v[2] for k, v in models.items()}
