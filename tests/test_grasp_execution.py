"""Executing grasps: the UR5 + WSG 50 URDF in pybullet (its pads open to the gap asked), the
choice of a grasp against the table, the other objects, the tilt and the arm's reach, and
the scoring of trials against the truth with every failure's reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stages.evaluation.grasp_scores import GraspEvalParams, failure_reason, score_trials
from stages.grasping.execution import HALF_TURN_Z, GraspParams, choose_grasp, gripper_clear
from stages.grasping.gripper import load_wsg50
from stages.grasping.planner import Grasp
from stages.robot.wsg50_model import FINGER_JOINTS, TCP_LINK, finger_travel, write_gripper_robot_urdf

P = GraspParams()


@pytest.fixture(scope="module")
def wsg():
    return load_wsg50()


def _grasp(centre=(0.5, 0.0, 0.05), width=0.05) -> Grasp:
    """A grasp from straight above (z down), closing along world x, in the world = object frame."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = centre
    return Grasp(T, width, width + 0.02, 0.05, 0.0, np.array([[-width / 2, 0, 0], [width / 2, 0, 0]]) + centre)


def test_the_wsg50_urdf_loads_and_its_pads_open_to_the_gap_asked(tmp_path):
    import pybullet as p

    urdf = write_gripper_robot_urdf(tmp_path / "robot.urdf")
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdf), useFixedBase=True, physicsClientId=cid)
        joints = {p.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
                  for j in range(p.getNumJoints(body, physicsClientId=cid))}
        links = {p.getJointInfo(body, j, physicsClientId=cid)[12].decode(): j for j in joints.values()}
        assert set(FINGER_JOINTS) <= set(joints) and TCP_LINK in links
        for gap in (0.03, 0.08):
            for name in FINGER_JOINTS:
                p.resetJointState(body, joints[name], finger_travel(gap), physicsClientId=cid)
            tcp = np.array(p.getLinkState(body, links[TCP_LINK], computeForwardKinematics=True,
                                          physicsClientId=cid)[4])
            lo_l, hi_l = (np.array(v) for v in p.getAABB(body, links["wsg_left"], physicsClientId=cid))
            lo_r, hi_r = (np.array(v) for v in p.getAABB(body, links["wsg_right"], physicsClientId=cid))
            # the fingers' boxes' innermost faces are the pads', measured in the flange's frame
            R = np.array(p.getMatrixFromQuaternion(p.getLinkState(body, links[TCP_LINK], physicsClientId=cid)[5],
                                                   physicsClientId=cid)).reshape(3, 3)
            corners = lambda lo, hi: (np.array(np.meshgrid(*zip(lo, hi))).reshape(3, -1).T - tcp) @ R  # noqa: E731
            inner = corners(lo_r, hi_r)[:, 0].min() - corners(lo_l, hi_l)[:, 0].max()
            assert inner == pytest.approx(gap, abs=0.004)  # AABBs carry pybullet's collision margin
    finally:
        p.disconnect(cid)


def test_a_grasp_is_refused_below_the_table_too_tilted_or_into_another_object(wsg):
    g = _grasp()
    assert gripper_clear(g.T_object_grasp, g.open_m, wsg, np.zeros((0, 3)), P) is None
    low = _grasp(centre=(0.5, 0.0, 0.005))
    assert gripper_clear(low.T_object_grasp, low.open_m, wsg, np.zeros((0, 3)), P) == "gripper below the table"
    tilted = g.T_object_grasp.copy()
    c, s = np.cos(np.radians(60)), np.sin(np.radians(60))
    tilted[:3, :3] = tilted[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert gripper_clear(tilted, g.open_m, wsg, np.zeros((0, 3)), P) == "approach too tilted"
    # a neighbour 4 cm beside the contact: inside the right finger's path
    neighbour = np.array([[0.5 + 0.045, 0.0, 0.05 + 0.02]])
    assert gripper_clear(g.T_object_grasp, g.open_m, wsg, neighbour, P) == "collides with another object"
    far = np.array([[0.5, 0.3, 0.05]])
    assert gripper_clear(g.T_object_grasp, g.open_m, wsg, far, P) is None


def test_the_choice_takes_the_first_clear_reachable_grasp_turning_it_if_the_arm_needs(wsg):
    low, good = _grasp(centre=(0.5, 0.0, 0.005)), _grasp(centre=(0.6, 0.0, 0.05))

    def only_turned(T):  # the arm reaches only with the closing axis along world -x
        return (T[0, 0] < 0, "out of reach (IK error 12.0 mm, 3.0 deg)")

    grasp, T, reason, why = choose_grasp([low, good], np.eye(4), wsg, np.zeros((0, 3)), only_turned, P)
    assert grasp is good and reason is None and np.allclose(T, good.T_object_grasp @ HALF_TURN_Z)
    assert why["gripper below the table"] >= 2 and why["out of reach: out of reach"] == 1
    none = choose_grasp([low, good], np.eye(4), wsg, np.zeros((0, 3)), lambda T: (False, "inverse kinematics"), P)
    assert none[0] is None and none[2] in ("gripper below the table", "out of reach: inverse kinematics")
    assert choose_grasp([], np.eye(4), wsg, np.zeros((0, 3)), only_turned, P)[2] == "no grasp planned"
    one = dataclasses.replace(P, candidates=1)
    assert choose_grasp([low, good], np.eye(4), wsg, np.zeros((0, 3)), only_turned, one)[0] is None


def test_an_object_resting_on_its_side_is_grasped_from_above_about_the_same_closing_axis(wsg):
    # planned standing (approach along the object's -z), the object now lies on its side: turned
    # 90 deg about x, its -z points along world y
    g = _grasp(centre=(0.0, 0.0, 0.0))
    side = np.eye(4)
    side[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    side[:3, 3] = (0.5, 0.0, 0.05)
    as_planned = side @ g.T_object_grasp
    assert gripper_clear(as_planned, g.open_m, wsg, np.zeros((0, 3)), P) == "approach too tilted"
    grasp, T, reason, _ = choose_grasp([g], side, wsg, np.zeros((0, 3)), lambda T: (True, ""), P)
    assert grasp is g and reason is None
    assert np.allclose(T[:3, 2], [0, 0, -1], atol=1e-9)  # straight down in the world
    assert np.allclose(np.abs(T[:3, 0]), [1, 0, 0], atol=1e-9) and np.allclose(T[:3, 3], side[:3, 3])
    # the object's own surface where the right finger passes (4 cm out, 3 cm up in the world) refuses it
    in_the_way = np.array([[0.5 + 0.04, 0.0, 0.05 + 0.03]])
    assert gripper_clear(T, g.open_m, wsg, np.zeros((0, 3)), P, in_the_way) == "collides with the object"
    own = (in_the_way - side[:3, 3]) @ side[:3, :3]  # the same point in the object frame
    blocked = choose_grasp([g], side, wsg, np.zeros((0, 3)), lambda T: (True, ""), P, own)
    assert blocked[0] is None or not np.allclose(blocked[1], T)  # another approach, or none


def _pose(z=0.03):
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.0, z)
    return T


def test_trials_are_scored_by_the_truth_and_every_failure_has_its_reason():
    p = GraspEvalParams()
    scenes = [{"scene_id": 0, "objects": [{"name": "duck", "fixed": False}, {"name": "thermos", "fixed": True}]},
              {"scene_id": 1, "objects": [{"name": "duck", "fixed": False}]},
              {"scene_id": 2, "objects": [{"name": "duck", "fixed": False}]},
              {"scene_id": 3, "objects": [{"name": "duck", "fixed": False}]}]
    executed = {"obj_id": 1, "executed": True, "stopped": None, "T_world_object": _pose().tolist()}
    trials = [{**executed, "scene_id": 0, "holding": True},
              {**executed, "scene_id": 1, "holding": False},
              {**executed, "scene_id": 2, "holding": False, "T_world_object": _pose(0.08).tolist()}]
    truth = [{"before": {"duck": _pose().tolist()}, "after": {"duck": _pose(0.03 + 0.14).tolist()}},
             {"before": {"duck": _pose().tolist()}, "after": {"duck": _pose().tolist()}},
             {"before": {"duck": _pose().tolist()}, "after": {"duck": _pose().tolist()}}]
    out = score_trials(trials, truth, scenes, {1: "duck"}, {1: np.eye(4)}, 0.15, p)
    assert set(out) == {"duck"}  # the fixed thermos is no trial
    duck = out["duck"]
    assert duck["trials"] == 4 and duck["successes"] == 1 and duck["success_rate"] == 25.0
    assert duck["failures"] == {"slipped": 1, "missed": 1, "not found": 1}
    assert failure_reason({"executed": False, "reason": "out of reach: inverse kinematics"}, None, p) == "out of reach"
    assert failure_reason({"executed": False, "reason": "collides with another object"}, None, p) == "no clear grasp"
    assert failure_reason({"executed": True, "stopped": "protective stop"}, (0.1, 0.1), p) == "stopped on the approach"
    # held but lifted too little (it slid down between the pads): a failure
    low = [{**trials[0]}]
    short = [{"before": {"duck": _pose().tolist()}, "after": {"duck": _pose(0.05).tolist()}}]
    assert score_trials(low, short, scenes[:1], {1: "duck"}, {1: np.eye(4)}, 0.15, p)["duck"]["successes"] == 0


def test_a_trial_names_the_rank_of_the_grasp_it_chose_past_the_first(wsg):
    grasps = [_grasp(centre=(0.5, 0.0, 0.005)), _grasp(centre=(0.6, 0.0, 0.05))]
    chosen = choose_grasp(grasps, np.eye(4), wsg, np.zeros((0, 3)), lambda T: (True, ""), P)[0]
    assert grasps.index(chosen) == 1  # by identity: equal arrays need no comparison


def test_an_object_turned_onto_another_face_gets_its_grasps_planned_again_for_that_rest(wsg):
    import trimesh

    from stages.grasping.execution import GraspTarget, grasps_for_rest
    from stages.grasping.params import GraspPlanParams
    from stages.grasping.planner import plan_grasps

    plan = GraspPlanParams(samples=400, collision_points=800, max_grasps=4)
    bar = trimesh.creation.box((0.04, 0.05, 0.16))  # a tall bar: grasped across from above when standing
    standing = plan_grasps(bar, np.array([0.0, 0.0, 1.0]), wsg, plan).grasps
    lying = np.eye(4)
    lying[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # its +z now along world y
    lying[:3, 3] = (0.5, 0.0, 0.025)
    target = GraspTarget(1, lying, standing, np.zeros((0, 3)), bar, np.array([0.0, 0.0, 1.0]))
    assert target.rest_change_deg() == pytest.approx(90.0)
    grasps, replanned = grasps_for_rest(target, plan, P)
    assert replanned and len(grasps) == 4
    for g in grasps:  # planned for the rest it is in: from above in the world, clear of the table
        z_world = lying[:3, :3] @ g.T_object_grasp[:3, 2]
        assert z_world[2] < -np.cos(np.radians(plan.max_tilt_deg)) + 1e-6
    same = GraspTarget(1, np.eye(4), standing, np.zeros((0, 3)), bar, np.array([0.0, 0.0, 1.0]))
    assert grasps_for_rest(same, plan, P) == (standing, False)


def test_the_camera_cloud_is_an_obstacle_but_where_it_lies_on_the_target_itself():
    from stages.grasping.execution import GraspTarget, obstacles_for

    own = np.array([[0.0, 0.0, 0.02], [0.01, 0.0, 0.02]])
    target = GraspTarget(1, _pose(0.0), [], own)
    other = GraspTarget(2, _pose(0.0), [], np.array([[0.1, 0.0, 0.02]]))
    cloud = np.array([[0.5, 0.0, 0.03], [0.5, 0.2, 0.1], [0.52, 0.0, 0.02]])  # on the target, a thermos, near it
    pts = obstacles_for(target, [target, other], cloud, 0.015)
    assert len(pts) == 2 and np.allclose(pts[0], [0.6, 0.0, 0.02]) and np.allclose(pts[1], [0.5, 0.2, 0.1])
    assert len(obstacles_for(target, [target], None, 0.015)) == 0
