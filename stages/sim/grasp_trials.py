"""Grasp trials in the simulated test scenes: each scene settled again exactly as ``test_scenes``
settled it (the same world, sub-seeds and initial state), the pusher swapped for the WSG 50,
then for each target object, from the same settled state, a grasp chosen and executed
(``stages.grasping.execution``). The simulator's object poses before and after each trial
are kept apart, as ground truth for ``evaluate_grasp``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stages.grasping.execution import (GraspParams, GraspTarget, choose_grasp, execute_grasp, grasps_for_rest,
                                       obstacles_for)
from stages.grasping.gripper import load_wsg50


def _poses(world, desc: dict, present: list[int]) -> dict[str, list]:
    return {desc["objects"][i]["name"]: np.round(world.object_pose(desc["objects"][i]["name"]), 6).tolist()
            for i in present}


def _trial(world, arm, gripper, target: GraspTarget, others: np.ndarray, p: GraspParams, ready_q: np.ndarray,
           plan_params) -> dict:
    """One target's trial from the current state: the choice, the execution, the commands."""
    from stages.geometry.transforms import invert

    T_base_world = invert(arm.T_world_base)

    def reach(T_world_tool):
        return arm.can_reach(T_base_world @ T_world_tool, ready_q)

    grasps, replanned = grasps_for_rest(target, plan_params, p)
    model = load_wsg50(plan_params.stroke_m)
    grasp, T_world_grasp, reason, rejections = choose_grasp(grasps, target.T_world_object, model, others, reach, p,
                                                            target.points)
    out: dict[str, Any] = {"obj_id": target.obj_id, "T_world_object": np.round(target.T_world_object, 6).tolist(),
                           "rest_change_deg": round(target.rest_change_deg(), 2), "replanned": replanned,
                           "rejections": rejections, "reason": reason}
    if grasp is None:
        return {**out, "executed": False, "holding": False}
    commands: list = []
    t0 = world.time_s
    result = execute_grasp(arm, gripper, T_base_world @ T_world_grasp, grasp.open_m, p, world.settle, commands)
    return {**out, **result, "executed": True, "grasp_rank": grasps.index(grasp),
            "quality": grasp.quality, "T_world_grasp": np.round(T_world_grasp, 6).tolist(),
            "commands": [{"what": w, "T_base_tool": np.round(T, 6).tolist()} for w, T in commands],
            "sim_s": round(world.time_s - t0, 3)}


def grasp_test_scenes(world_dir: Path, scene, test_params, targets_of: Callable[[int], list[GraspTarget]],
                      p: GraspParams, plan_params, workdir: Path, progress: Callable[..., Any],
                      log: logging.Logger, cloud_of: Callable[[int], np.ndarray] | None = None
                      ) -> tuple[list[dict], list[dict]]:
    """Trials in every test scene (the first ``p.scenes``, 0 all) for ``targets_of(scene_id)``
    (``plan_params``: ``grasp_plan``'s, for an object whose rest needs its grasps planned again;
    ``cloud_of(scene_id)``: what the camera saw there, kept clear of but for the target itself).
    -> (trials: what the robot chose, did and sensed; truth: the simulator's poses of the
    scene's objects before and after each trial, by trial index)."""
    import json

    from stages.robot.pybullet_arm import PybulletArm
    from stages.robot.pybullet_gripper import PybulletGripper, mount_gripper
    from stages.sim.test_scenes import open_test_world, settle_scene, write_models

    world_json = Path(world_dir) / "world.json"
    desc = json.loads(world_json.read_text())
    models = write_models(Path(world_dir), desc, Path(workdir) / "models")
    count = test_params.scenes if p.scenes == 0 else min(p.scenes, test_params.scenes)
    trials, truth = [], []
    for k in progress(range(count), desc="grasp scenes", unit="scene"):
        targets = targets_of(k)
        if not targets:
            continue
        world, arm = open_test_world(world_json, scene)
        try:
            settled, _ = settle_scene(world, desc, models, test_params, k, world.p.saveState(physicsClientId=world.cid))
            mount_gripper(world, Path(workdir) / "robot" / "ur5_wsg50.urdf", p.pad_friction, 80.0)
            arm = PybulletArm(world, arm.limits, arm.workspace, tracking_stop_m=arm.tracking_stop_m,
                              T_world_base=arm.T_world_base)
            gripper = PybulletGripper(world, 80.0)
            state = world.p.saveState(physicsClientId=world.cid)
            for target in targets:
                world.p.restoreState(state, physicsClientId=world.cid)
                before = _poses(world, desc, settled.present)
                t0 = time.monotonic()
                others = obstacles_for(target, targets, cloud_of(k) if cloud_of else None, p.cloud_own_radius_m)
                trial = _trial(world, arm, gripper, target, others, p,
                               np.asarray(scene.robot.ready_q, dtype=float), plan_params)
                trials.append({"scene_id": k, **trial, "wall_s": round(time.monotonic() - t0, 2)})
                truth.append({"trial": len(trials) - 1, "scene_id": k, "obj_id": target.obj_id, "before": before,
                              "after": _poses(world, desc, settled.present)})
                log.info("scene %d obj_id %d: %s", k, target.obj_id,
                         ("holding" if trial["holding"] else "not holding") if trial["executed"] else trial["reason"])
        finally:
            world.close()
    return trials, truth
