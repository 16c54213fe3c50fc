"""Stage ``calibrate``: the camera's pose in the robot base, from the recording itself.

The arm's URDF (with the tool ``robot_masks`` names) is posed at the recorded joint states of
``frames`` frames far apart in joint space, rendered from the current estimate of the camera's
pose and aligned with the measured depth by one shared point-to-plane fit, coarse to fine
(``stages.calibration.hand_eye``). It starts at the recording's /tf_static transform, moved
by ``start_offset_m`` / ``start_offset_deg`` to check that it comes back. Writes
``calibration.json`` (``T_base_cam``, ``T_world_cam``, residuals at the start, at the
recording's transform and at the result) and ``outline.png`` (the arm's outline at the start
in red and at the result in green over one frame), and ``recording.mcap``: the recording with
the calibrated camera pose in its /tf_static (``stages.recording.camera_pose``), which
``configs/variants/calibrated.yaml`` has every later stage read in place of ``poke``'s
(``pipeline.producers``).
"""

from __future__ import annotations

from pipeline import Stage
from stages.calibration.hand_eye import CalibrationParams
from stages.robot.arm_masks import RobotMaskParams


def run(ctx) -> None:
    import json

    import numpy as np

    from stages.calibration.hand_eye import calibrate_camera
    from stages.calibration.previews import calibration_outline
    from stages.recording.camera_pose import write_with_camera_pose
    from stages.recording.reader import Recording
    from stages.robot.ur5_model import write_robot_urdf

    p: CalibrationParams = ctx.params.calibrate
    arm: RobotMaskParams = ctx.params.robot_masks
    rec = Recording(ctx.inputs["recording"], require=("color", "depth", "camera_info", "tf_static", "joint_states"))
    urdf = write_robot_urdf(ctx.workdir / "robot" / "robot.urdf", arm.pusher, arm.urdf)
    result = calibrate_camera(rec, urdf, arm.base_frame, p, ctx.progress)
    out = ctx.outputs["calibration"]
    out.mkdir()
    result["tf_static"] = write_with_camera_pose(ctx.inputs["recording"], ctx.outputs["recording"],
                                                 np.asarray(result["T_world_cam"]))
    (out / "calibration.json").write_text(json.dumps(result, indent=1))
    calibration_outline(rec, urdf, result["frames"], np.asarray(result["T_base_cam_start"]),
                        np.asarray(result["T_base_cam"]), out / "outline.png")
    res = result["residuals"]
    ctx.metrics.update(frames_used=result["frames_used"], from_recorded=result["from_recorded"],
                       start_from_recorded=result["start_from_recorded"], residuals=res)
    ctx.log.info("camera in base: %.2f cm, %.2f deg from the recording's transform; depth error %s mm -> %s mm; "
                 "%s of %d frames", result["from_recorded"]["cm"], result["from_recorded"]["deg"],
                 res["start"]["median_depth_error_mm"], res["result"]["median_depth_error_mm"],
                 result["frames_used"], len(result["frames"]))


STAGE = Stage(
    name="calibrate",
    run=run,
    inputs={"recording": "poke.recording"},
    params={"calibrate": CalibrationParams, "robot_masks": RobotMaskParams},
    outputs={"calibration": "calibration", "recording": "recording.mcap"},
    description="the camera's pose in the robot base from the recorded arm (rendered URDF vs depth, many frames)",
)
