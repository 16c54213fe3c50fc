"""Executing a planned grasp: the object's grasps carried into the world by its estimated
pose, the first that is clear of the table and of the other objects (their estimated poses)
and that the arm reaches, then approach, close, lift and hold.

T_world_grasp = T_world_cam . T_cam_object . T_object_grasp (the paper's
T_gb = T_go . T_oc . T_cb, with the camera's pose in the world from the recording or from
``calibrate``). A planned grasp is a contact pair with an approach chosen for the object's
rest when it was planned; the object may rest otherwise now, so the approach about the same
closing axis is chosen again, most downward in the world first, clear of the object itself,
the table and the other objects. The gripper is symmetric about its approach axis, so each
is tried also turned half a turn about it, whichever the arm reaches.

Units: metres, seconds; tilts in degrees.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np

from pipeline.params import param, positive
from stages.geometry.transforms import transform_points
from stages.grasping.gripper import ParallelJawGripper, load_wsg50, points_inside
from stages.grasping.planner import Grasp, approach_frames

HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0, 1.0])  # the same grasp, the fingers swapped


@dataclass
class GraspParams:
    """Config section ``grasp``: choosing and executing a grasp."""

    # where the grasps go: the simulated UR5 + WSG 50, or a dry-run UR5 through ur-rtde (every
    # command validated and logged, none sent: there is no WSG 50 driver here)
    backend: str = param("pybullet", choices=("pybullet", "ur_rtde_dry_run"))
    view: int = param(0, ge=0)  # the test image whose estimates are used (0: the scene's own camera)
    scenes: int = param(0, ge=0)  # test scenes tried (0: all)
    # the camera's pose in the world: the recording's, or the one ``calibrate`` measured
    camera: str = param("recorded", choices=("recorded", "calibrated"))
    # an object may rest otherwise than when it was planned: approaches kept within this of
    # straight down in the world
    max_tilt_deg: float = param(45.0, gt=0, le=90)
    approach_m: float = positive(0.10)  # the straight final approach (m), as grasp_plan checked it
    # the arm's joint move ends this high above the table (m), over the approach start, and goes
    # down from there in straight lines: a joint move's path is not checked against the objects
    safe_height_m: float = positive(0.30)
    approach_speed: float = positive(0.05)  # m/s
    lift_m: float = positive(0.15)  # the 15 cm
    lift_speed: float = positive(0.10)  # m/s
    hold_s: float = positive(2.0)  # held up this long before the check
    force_n: float = param(40.0, gt=0, le=80)  # grip force per finger (N): the WSG 50's up to 80
    pad_friction: float = positive(1.0)  # the pads' Coulomb coefficient (pybullet multiplies it with the object's)
    table_clearance_m: float = param(0.005, ge=0)  # the gripper's lowest point above the table (world z = 0)
    collision_margin_m: float = param(0.003, ge=0)  # the hulls grown by this against the other objects
    obstacle_points: int = positive(1500)  # surface points per other object checked
    # the test image's depth as obstacles too (whatever nobody modelled: a fixed object), one
    # point per cube of this side (m), those above the table by more than cloud_min_height_m,
    # less those within cloud_own_radius_m of the target's own surface (its pose's error, the pads' clearance)
    cloud_voxel_m: float = positive(0.005)
    cloud_min_height_m: float = param(0.005, ge=0)
    cloud_own_radius_m: float = positive(0.02)
    candidates: int = positive(20)  # grasps of the object tried, best first
    approaches: int = positive(24)  # approach directions tried about each grasp's closing axis (and the most downward)
    # an object resting turned more than this (deg) from the rest its grasps were planned for
    # gets them planned again for its rest (its pads would reach under the table otherwise)
    replan_deg: float = param(20.0, ge=0, le=180)
    min_holding_gap_m: float = param(0.004, ge=0)  # pads further apart than this after the hold: holding


@dataclass
class GraspTarget:
    """An object to grasp in one scene: ``obj_id``, where it is believed to be
    (``T_world_object``), its grasps in its own frame (best first) and surface points of it
    (N, 3) in its own frame, which the other targets' trials avoid."""

    obj_id: int
    T_world_object: np.ndarray
    grasps: list[Grasp]
    points: np.ndarray
    mesh: object = None  # its mesh (object frame), to plan again for another rest
    planned_up: np.ndarray | None = None  # the world's up in the object frame the grasps were planned for

    def up_now(self) -> np.ndarray:
        """(3,) the world's up in the object frame at ``T_world_object``."""
        return self.T_world_object[:3, :3].T @ np.array([0.0, 0.0, 1.0])

    def rest_change_deg(self) -> float:
        """How far (deg) the object's rest is turned from the one its grasps were planned for."""
        if self.planned_up is None:
            return 0.0
        u = np.asarray(self.planned_up, dtype=np.float64)
        return float(np.degrees(np.arccos(np.clip(u @ self.up_now() / np.linalg.norm(u), -1.0, 1.0))))


def grasps_for_rest(target: GraspTarget, plan_params, p: "GraspParams") -> tuple[list[Grasp], bool]:
    """The target's grasps for the rest it is in: as planned, or, where the rest is turned
    more than ``replan_deg`` from the planned one and its mesh is there, planned again
    (``stages.grasping.planner``, ``plan_params``) with the world's up at its pose. -> (grasps, replanned)."""
    from stages.grasping.planner import plan_grasps

    if target.mesh is None or target.rest_change_deg() <= p.replan_deg:
        return target.grasps, False
    plan = plan_grasps(target.mesh, target.up_now(), load_wsg50(plan_params.stroke_m), plan_params)
    return plan.grasps, True


def obstacles_for(target: GraspTarget, targets: list[GraspTarget], cloud: np.ndarray | None,
                  own_radius_m: float) -> np.ndarray:
    """(N, 3) world points the gripper must keep clear of when grasping ``target``: the other
    targets' surfaces at their poses and the scene's ``cloud`` (what the camera saw), less the
    cloud's points within ``own_radius_m`` of the target's own surface at its estimated pose."""
    from scipy.spatial import cKDTree

    pts = [transform_points(t.T_world_object, t.points) for t in targets if t.obj_id != target.obj_id]
    if cloud is not None and len(cloud):
        own = transform_points(target.T_world_object, target.points)
        far = cKDTree(own).query(cloud, distance_upper_bound=own_radius_m)[0] > own_radius_m if len(own) else None
        pts.append(cloud if far is None else cloud[far])
    return np.vstack(pts) if pts else np.zeros((0, 3))


def gripper_clear(T_world_grasp: np.ndarray, open_m: float, gripper: ParallelJawGripper, obstacles: np.ndarray,
                  p: GraspParams, own: np.ndarray | None = None) -> str | None:
    """Why the gripper at ``T_world_grasp`` (4, 4), pads ``open_m`` apart, swept along its
    approach, is not clear (None if it is): too tilted, below the table, holding one of
    ``obstacles`` (N, 3) world points (the other objects) or of ``own`` (M, 3) (the object's
    own surface, world frame)."""
    z = T_world_grasp[:3, 2]
    tilt = float(np.degrees(np.arccos(np.clip(-z[2], -1.0, 1.0))))
    if tilt > p.max_tilt_deg + 1e-6:
        return "approach too tilted"
    R, t = T_world_grasp[:3, :3], T_world_grasp[:3, 3]
    lowest = min(float((v @ R.T + t)[:, 2].min()) for v in gripper.part_vertices(open_m))
    if lowest < p.table_clearance_m:
        return "gripper below the table"
    hulls = None
    for points, what in ((own, "collides with the object"), (obstacles, "collides with another object")):
        if points is not None and len(points):
            hulls = gripper.halfspaces(open_m, p.approach_m) if hulls is None else hulls
            if points_inside((points - t) @ R, hulls, p.collision_margin_m).any():
                return what
    return None


def world_approaches(grasp: Grasp, T_world_object: np.ndarray, p: GraspParams) -> list[np.ndarray]:
    """(4, 4) T_world_grasp candidates of ``grasp``'s contact pair at ``T_world_object``: its
    closing axis with ``approaches`` directions about it (and the most downward), those within
    ``max_tilt_deg`` of the world's down, most downward first, each also turned half a turn
    about its approach. The object may rest otherwise than when it was planned, so the
    approach is chosen again for the world it is in."""
    down = T_world_object[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    out = []
    for F in approach_frames(grasp.T_object_grasp[:3, 0], down, p.approaches, p.max_tilt_deg):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = F, grasp.T_object_grasp[:3, 3]
        out += [T_world_object @ T, T_world_object @ T @ HALF_TURN_Z]
    return out


def choose_grasp(grasps: list[Grasp], T_world_object: np.ndarray, gripper: ParallelJawGripper,
                 obstacles: np.ndarray, reach: Callable[[np.ndarray], tuple[bool, str]], p: GraspParams,
                 own: np.ndarray | None = None) -> tuple[Grasp | None, np.ndarray | None, str | None, dict]:
    """The first of ``grasps`` (best first, at most ``candidates``) with an approach
    (:func:`world_approaches`) that is clear (:func:`gripper_clear`; ``own`` (M, 3) the object's
    surface points in its own frame) and whose start and grasp pose ``reach(T_world_tool)``
    accepts. -> (grasp, T_world_grasp, None, rejections) or (None, None, the commonest
    rejection, rejections)."""
    why: Counter = Counter()
    if not grasps:
        return None, None, "no grasp planned", {}
    own_world = None if own is None else transform_points(T_world_object, own)
    for g in grasps[: p.candidates]:
        candidates = world_approaches(g, T_world_object, p)
        if not candidates:
            why["approach too tilted"] += 1
        for T in candidates:
            reason = gripper_clear(T, g.open_m, gripper, obstacles, p, own_world)
            if reason is None:
                msg = ""
                for pose in (safe_above(approach_start(T, p.approach_m), p.safe_height_m),
                             approach_start(T, p.approach_m), T):
                    ok, msg = reach(pose)
                    if not ok:
                        break
                else:
                    return g, T, None, dict(why)
                reason = "out of reach: " + msg.split(" (")[0]
            why[reason] += 1
    return None, None, why.most_common(1)[0][0], dict(why)


def safe_above(T: np.ndarray, height_m: float) -> np.ndarray:
    """(4, 4) ``T`` raised straight up to at least ``height_m`` above the table (world and base
    z agree): where the arm's joint move ends, above every object, before it goes down in
    straight lines."""
    out = T.copy()
    out[2, 3] = max(float(T[2, 3]), height_m)
    return out


def approach_start(T_world_grasp: np.ndarray, approach_m: float) -> np.ndarray:
    """(4, 4) the grasp pose moved back ``approach_m`` along its approach axis."""
    T = T_world_grasp.copy()
    T[:3, 3] -= T[:3, 2] * approach_m
    return T


def execute_grasp(arm, gripper, T_base_grasp: np.ndarray, open_m: float, p: GraspParams,
                  wait: Callable[[float], None], log: list, limits=None) -> dict:
    """Open, move to ``safe_height_m`` above the approach start (a joint move where the arm has
    inverse kinematics), down to it and on to the grasp in straight lines, close, lift
    ``lift_m`` straight up (base z is world z), hold ``hold_s``. The moves to the approach
    start go at 70 % (joint) or 50 % (linear) of ``limits`` (the arm's ``MotionLimits``;
    default ``arm.limits``). ``log`` gets each commanded tool pose. ->
    {"holding": pads apart after the hold, "gap_m", "stopped": the robot error that ended it
    early, or None}."""
    from stages.robot.interface import RobotError

    limits = arm.limits if limits is None else limits

    start = approach_start(T_base_grasp, p.approach_m)
    above = safe_above(start, p.safe_height_m)
    lift = T_base_grasp.copy()
    lift[2, 3] += p.lift_m
    try:
        gripper.open_to(open_m)
        log.append(("above", above))
        if hasattr(arm, "inverse_kinematics"):
            q, _, _ = arm.inverse_kinematics(above)
            arm.move_joints(q, limits.max_joint_speed * 0.7, limits.max_joint_accel * 0.7)
        else:
            arm.move_linear(above, limits.max_linear_speed * 0.5, limits.max_linear_accel * 0.5)
        log.append(("approach start", start))
        arm.move_linear(start, limits.max_linear_speed * 0.5, limits.max_linear_accel * 0.5)
        log.append(("grasp", T_base_grasp))
        arm.move_linear(T_base_grasp, p.approach_speed, 0.5)
        gripper.close(p.force_n)
        log.append(("lift", lift))
        arm.move_linear(lift, p.lift_speed, 0.5)
        wait(p.hold_s)
    except RobotError as err:
        return {"holding": False, "gap_m": round(gripper.gap(), 5), "stopped": str(err)}
    gap = gripper.gap()
    return {"holding": bool(gap > p.min_holding_gap_m), "gap_m": round(gap, 5), "stopped": None}
