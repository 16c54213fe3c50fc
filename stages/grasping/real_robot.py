"""Grasps sent to a real UR5 through ur-rtde, as a dry run: the same choice and the same
moves as in the simulator (``stages.grasping.execution``), each command validated against
the workspace box and the speed limits and logged, none sent. There is no WSG 50 driver
here, so only the dry run exists."""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np

from stages.grasping.execution import (GraspParams, GraspTarget, choose_grasp, execute_grasp, grasps_for_rest,
                                       obstacles_for)
from stages.grasping.gripper import PAD_CENTRE_Z_M, load_wsg50


def dry_run_trials(targets: dict[int, list[GraspTarget]], clouds: dict[int, np.ndarray], robot,
                   T_world_base: np.ndarray, p: GraspParams, plan_params, progress: Callable,
                   log: logging.Logger) -> list[dict]:
    """For each scene's targets (``clouds``: what the camera saw there), the grasp the dry-run
    UR5 (``robot``: ``scene.robot``'s params) would execute and every command it would send.
    -> trials as ``grasp`` writes them
    (``holding`` unknown: None)."""
    from stages.geometry.transforms import invert
    from stages.robot.dry_run_gripper import DryRunGripper
    from stages.robot.interface import MotionLimits, Workspace
    from stages.robot.ur_rtde_arm import URRtdeArm, URRtdeConfig

    T_base_world = invert(T_world_base)
    trials = []
    for k in progress(sorted(targets), desc="grasp (dry run)", unit="scene"):
        for target in targets[k]:
            # the TCP is the grasp frame: between the pads, PAD_CENTRE_Z_M beyond the flange
            cfg = URRtdeConfig(host=robot.host, connect_timeout_s=robot.connect_timeout_s, dry_run=True,
                               tcp_offset=(0.0, 0.0, PAD_CENTRE_Z_M, 0.0, 0.0, 0.0), home_q=tuple(robot.home_q),
                               workspace=Workspace(robot.workspace_min, robot.workspace_max),
                               limits=MotionLimits(robot.max_linear_speed, robot.max_linear_accel,
                                                   robot.max_joint_speed, robot.max_joint_accel))
            with URRtdeArm(cfg) as arm:
                model = load_wsg50(plan_params.stroke_m)
                gripper = DryRunGripper(model.stroke_m)
                obstacles = obstacles_for(target, targets[k], clouds.get(k), p.cloud_own_radius_m)
                grasps, _ = grasps_for_rest(target, plan_params, p)
                grasp, T, reason, why = choose_grasp(grasps, target.T_world_object, model, obstacles,
                                                     lambda T_w: arm.can_reach(T_base_world @ T_w), p, target.points)
                trial = {"scene_id": k, "obj_id": target.obj_id, "reason": reason, "rejections": why,
                         "executed": grasp is not None, "holding": None}
                if grasp is not None:
                    result = execute_grasp(arm, gripper, T_base_world @ T, grasp.open_m, p, lambda s: None, [],
                                           cfg.limits)
                    trial.update(stopped=result["stopped"], arm_commands=list(arm.command_log),
                                 gripper_commands=list(gripper.command_log))
                trials.append(trial)
                log.info("dry run: scene %d obj_id %d: %s", k, target.obj_id,
                         f"{len(trial.get('arm_commands', []))} arm commands" if grasp is not None else reason)
    return trials
