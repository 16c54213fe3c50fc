"""Stage ``grasp``: the memorized objects grasped in the test scenes (paper Sec. III-D).

Each test scene is settled again in the simulator exactly as ``test_scenes`` settled it, the
pusher swapped for a WSG 50 gripper. For every object ``estimate_pose`` found in the scene's
image ``grasp.view``, its grasps (``grasp_plan``) are carried into the world by the estimated
pose and the camera's pose (the recording's, or ``calibrate``'s with ``grasp.camera:
calibrated``); the first clear of the table and of the other found objects, and reachable,
is executed: approach, close, lift 15 cm, hold 2 s (``stages.grasping.execution``). An object
resting turned more than ``grasp.replan_deg`` from the rest it was planned at gets its grasps
planned again for its rest, with ``grasp_plan``'s params. Writes
``trials/trials.json`` (per trial what was chosen, commanded and sensed, or why nothing was)
and ``gt/truth.json`` (the simulator's object poses before and after each trial, for
``evaluate_grasp`` only). With ``grasp.backend: ur_rtde_dry_run`` the same choice and moves go
to a dry-run UR5 (``scene.robot``'s limits and workspace) and gripper instead, every command
validated and logged (``stages.grasping.real_robot``); there is no truth then.
"""

from __future__ import annotations

from pipeline import Stage
from stages.grasping.execution import GraspParams
from stages.grasping.params import GraspPlanParams
from stages.sim.test_scenes import TestScenesParams
from stages.sim.world import SceneParams


def run(ctx) -> None:
    import json

    import numpy as np

    from stages.grasping.targets import estimated_targets, image_cameras, object_models, scene_clouds
    from stages.sim.grasp_trials import grasp_test_scenes

    p: GraspParams = ctx.params.grasp
    i = ctx.inputs
    T_cam = None
    if p.camera == "calibrated":
        if p.view != 0:
            raise ValueError("grasp.camera: calibrated is the scene camera's pose: it needs grasp.view: 0")
        T_cam = np.asarray(json.loads((i["calibration"] / "calibration.json").read_text())["T_world_cam"])
    cameras = image_cameras(i["test_recording"])
    targets = estimated_targets(i["poses"] / "poses.json", cameras, i["grasps"],
                                object_models(i["meshes"], p.obstacle_points), p.view, T_cam)
    clouds = scene_clouds(i["test_recording"], cameras, p.view, p.cloud_voxel_m, p.cloud_min_height_m, T_cam)
    if p.backend == "ur_rtde_dry_run":
        from stages.grasping.real_robot import dry_run_trials
        from stages.sim.session import robot_base_in_world

        trials, truth = dry_run_trials(targets, clouds, ctx.params.scene.robot, robot_base_in_world(ctx.params.scene),
                                       p, ctx.params.grasp_plan, ctx.progress, ctx.log), []
    else:
        trials, truth = grasp_test_scenes(i["world"], ctx.params.scene, ctx.params.test_scenes,
                                          lambda k: targets.get(k, []), p, ctx.params.grasp_plan, ctx.workdir,
                                          ctx.progress, ctx.log, clouds.get)
    ctx.outputs["trials"].mkdir()
    (ctx.outputs["trials"] / "trials.json").write_text(json.dumps({"trials": trials}, indent=1))
    ctx.outputs["gt"].mkdir()
    (ctx.outputs["gt"] / "truth.json").write_text(json.dumps({"trials": truth}, indent=1))
    ctx.metrics.update(trials=len(trials), executed=sum(t["executed"] for t in trials),
                       holding=sum(bool(t["holding"]) for t in trials),
                       sim_s_max=max((t.get("sim_s", 0.0) for t in trials), default=0.0))


STAGE = Stage(
    name="grasp",
    run=run,
    inputs={"world": "scene.world", "test_recording": "test_scenes.recording", "poses": "estimate_pose.poses",
            "grasps": "grasp_plan.grasps", "meshes": "mesh.meshes", "calibration": "calibrate.calibration"},
    params={"scene": SceneParams, "test_scenes": TestScenesParams, "grasp": GraspParams, "grasp_plan": GraspPlanParams},
    outputs={"trials": "trials", "gt": "gt"},
    description="the found objects grasped in the simulated test scenes: choose, approach, close, lift, hold",
)
