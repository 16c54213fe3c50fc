"""Grasp planning (stages/grasping/): the WSG 50's collision model, antipodal contacts by ray
casting, the epsilon quality, and the planner's grasps on boxes, a cylinder, a wedge and
objects too wide or too flat for the gripper; checked against geometry computed here."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from stages.grasping.antipodal import antipodal_pairs, narrowest_width_m
from stages.grasping.grasp_quality import mass_centre, pair_qualities
from stages.grasping.gripper import load_wsg50, points_inside
from stages.grasping.object_grasps import load_grasps, plan_objects
from stages.grasping.params import GraspPlanParams
from stages.grasping.planner import approach_frames, plan_grasps

P = GraspPlanParams(samples=600, collision_points=1200, max_grasps=6)
UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def wsg():
    return load_wsg50()


def _upright(mesh):
    """``mesh`` moved so that its lowest point lies at z = 0 (standing on the table)."""
    mesh = mesh.copy()
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return mesh


def _inside_any(points_g: np.ndarray, hull_vertices: list[np.ndarray]) -> np.ndarray:
    """Points inside any of the hulls, by Delaunay simplices (not the planner's half-spaces)."""
    return np.any([Delaunay(v).find_simplex(points_g) >= 0 for v in hull_vertices], axis=0)


def test_the_wsg50_pads_open_to_the_gap_asked_and_the_palm_sits_behind_them(wsg):
    assert wsg.ref_gap_m == pytest.approx(0.104, abs=1e-6) and wsg.stroke_m == pytest.approx(0.110)
    for gap in (0.02, 0.06, 0.11):
        verts = dict(zip([p.name for p in wsg.parts], wsg.part_vertices(gap)))
        assert verts["left_finger_1"][:, 0].max() == pytest.approx(-gap / 2, abs=1e-6)
        assert verts["right_finger_1"][:, 0].min() == pytest.approx(gap / 2, abs=1e-6)
        eq = wsg.halfspaces(gap)
        between = np.array([[0.0, 0.0, 0.0], [gap / 2 - 0.003, 0.0, 0.005], [-(gap / 2 - 0.003), 0.0, -0.01]])
        assert not points_inside(between, eq).any()
        assert points_inside(np.array([[gap / 2 + 0.004, 0.0, 0.0], [-gap / 2 - 0.004, 0.0, 0.0]]), eq).all()
    assert verts["palm"][:, 2].max() < -0.06  # the palm is > 6 cm behind the pads' middle
    # swept back along the approach, the gripper takes the space it passes through
    behind = np.array([[0.0, 0.0, -0.2]])
    assert points_inside(behind, wsg.halfspaces(0.06, sweep_m=0.1)).all()
    assert not points_inside(behind, wsg.halfspaces(0.06)).any()


def test_contact_pairs_of_a_box_span_its_three_widths_and_an_overhang_hides_what_is_under_it():
    box = trimesh.creation.box((0.06, 0.04, 0.1))
    pairs = antipodal_pairs(box, 800, 0.5, 0.01, 0.11, seed=1)
    assert pairs.counts["outermost"] == 800 and len(pairs) == 800
    assert set(np.round(pairs.width_m, 4)) == {0.04, 0.06, 0.1}
    assert np.allclose(np.abs(pairs.axis), np.abs(pairs.normal_p))
    # a U: each arm's inner face looks at the other arm, so no jaw closing from outside touches it
    move = trimesh.transformations.translation_matrix
    u = trimesh.util.concatenate([trimesh.creation.box((0.02, 0.04, 0.04), move((x, 0, 0))) for x in (-0.03, 0.03)]
                                 + [trimesh.creation.box((0.08, 0.04, 0.01), move((0, 0, -0.025)))])
    pairs = antipodal_pairs(u, 3000, 0.5, 0.005, 0.2, seed=2)
    assert pairs.counts["outermost"] < 0.9 * 3000
    inner = (np.abs(np.abs(pairs.p[:, 0]) - 0.02) < 1e-6) & (pairs.p[:, 2] > -0.02)
    assert inner.sum() == 0 and len(pairs) > 1000
    assert narrowest_width_m(box) == pytest.approx(0.04, abs=1e-3)


def test_a_wedge_is_antipodal_only_with_friction_enough_for_its_slope():
    # side faces 20 degrees from vertical: the closing line across them needs friction >= tan(20 deg) = 0.36
    w, h = 0.06, 0.05
    top = w / 2 - h * np.tan(np.radians(20))
    verts = np.array([[-w / 2, -0.02, 0], [w / 2, -0.02, 0], [top, -0.02, h], [-top, -0.02, h]])
    wedge = trimesh.convex.convex_hull(np.vstack([verts, verts + [0, 0.04, 0]]))
    across = lambda pairs: int((np.abs(pairs.axis[:, 0]) > 0.9).sum())  # noqa: E731
    assert across(antipodal_pairs(wedge, 1500, 0.3, 0.005, 0.2, seed=3, cone_rays=6)) == 0
    assert across(antipodal_pairs(wedge, 1500, 0.45, 0.005, 0.2, seed=3, cone_rays=6)) > 50
    assert across(antipodal_pairs(wedge, 1500, 0.45, 0.005, 0.2, seed=3)) == 0  # along the normals: 40 deg off at q


def test_the_epsilon_quality_falls_off_centre_and_is_zero_without_friction():
    box = trimesh.creation.box((0.06, 0.04, 0.1))
    centre = mass_centre(box)
    scale = float(np.linalg.norm(box.vertices - centre, axis=1).max())
    p = np.array([[-0.03, 0.0, 0.0], [-0.03, 0.0, 0.03], [-0.03, 0.0, 0.045]])
    q = p * [-1, 1, 1]
    n_p, n_q = np.tile([-1.0, 0, 0], (3, 1)), np.tile([1.0, 0, 0], (3, 1))
    qual = pair_qualities(p, q, n_p, n_q, centre, 0.5, 8, 0.005, scale)
    assert qual[0] > qual[1] > qual[2] > 0
    assert pair_qualities(p[:1], q[:1], n_p, n_q, centre, 0.0, 8, 0.0, scale)[0] == 0.0
    assert pair_qualities(p[:1], q[:1], n_p, n_q, centre, 0.5, 8, 0.0, scale)[0] == 0.0  # point contacts: spin
    # a closing line tilted from the normals leaves less margin in the cones
    tilted = pair_qualities(p[:1] + [0, 0, 0.01], q[:1] - [0, 0, 0.01], n_p[:1], n_q[:1], centre, 0.5, 8, 0.005, scale)
    assert 0 < tilted[0] < qual[0]
    assert np.allclose(mass_centre(box), 0.0, atol=1e-9)


def test_approach_frames_are_rotations_most_downward_first_within_the_tilt():
    axis = np.array([1.0, 1.0, 0.3]) / np.linalg.norm([1.0, 1.0, 0.3])
    frames = approach_frames(axis, -UP, 24, 30.0)
    assert len(frames) >= 2
    for R in frames:
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R[:, 0], axis)
    tilts = np.degrees(np.arccos(frames[:, :, 2] @ -UP))
    assert np.all(np.diff(tilts) >= -1e-9) and tilts.max() <= 30.0 + 1e-6
    assert tilts[0] == pytest.approx(np.degrees(np.arcsin(axis[2])), abs=1e-6)  # as downward as the axis allows


@pytest.mark.parametrize("shape", ["box", "cylinder", "bar"])
def test_planned_grasps_come_from_above_hold_the_object_between_the_pads_and_clear_it_and_the_table(shape, wsg):
    mesh = _upright({"box": trimesh.creation.box((0.06, 0.04, 0.1)),
                     "cylinder": trimesh.creation.cylinder(0.03, 0.12, sections=48),
                     "bar": trimesh.creation.box((0.2, 0.05, 0.02))}[shape])
    plan = plan_grasps(mesh, UP, wsg, P)
    assert plan.reason is None and len(plan.grasps) == P.max_grasps
    assert plan.table_height_m == pytest.approx(0.0, abs=1e-9)
    qualities = [g.quality for g in plan.grasps]
    assert qualities == sorted(qualities, reverse=True)
    surface = trimesh.sample.sample_surface(mesh, 4000, seed=9)[0]
    for g in plan.grasps:
        assert g.tilt_deg <= P.max_tilt_deg + 1e-6 and g.open_m == pytest.approx(g.width_m + 2 * P.clearance_m)
        assert g.width_m <= 0.11 - 2 * P.clearance_m
        local = (surface - g.T_object_grasp[:3, 3]) @ g.T_object_grasp[:3, :3]
        assert not _inside_any(local, wsg.part_vertices(g.open_m, P.approach_m)).any()
        # the contacts lie on the surface, on the closing axis, the width apart
        contacts_g = (g.contacts - g.T_object_grasp[:3, 3]) @ g.T_object_grasp[:3, :3]
        assert np.allclose(contacts_g, [[-g.width_m / 2, 0, 0], [g.width_m / 2, 0, 0]], atol=1e-6)
        assert np.abs(trimesh.proximity.closest_point(mesh, g.contacts)[1]).max() < 1e-6
        lowest = min(float(((v @ g.T_object_grasp[:3, :3].T) + g.T_object_grasp[:3, 3])[:, 2].min())
                     for v in wsg.part_vertices(g.open_m))
        assert lowest >= P.table_clearance_m - 1e-9
    if shape == "box":  # across the 4 or 6 cm side, from straight above
        assert plan.grasps[0].width_m in (pytest.approx(0.04, abs=1e-3), pytest.approx(0.06, abs=1e-3))
        assert plan.grasps[0].tilt_deg < 1.0


def test_an_object_too_wide_everywhere_gets_no_grasp_and_says_why(wsg):
    plan = plan_grasps(_upright(trimesh.creation.box((0.2, 0.2, 0.2))), UP, wsg, P)
    assert plan.grasps == [] and plan.reason.startswith("too wide for the gripper: 20.0 cm")
    slab = _upright(trimesh.creation.box((0.2, 0.2, 0.04)))
    flat = plan_grasps(slab, UP, wsg, P)
    assert flat.grasps == [] and "collides with the object or the table" in flat.reason
    side = plan_grasps(slab, UP, wsg, dataclasses.replace(P, max_tilt_deg=90))
    assert side.grasps == [] or min(g.tilt_deg for g in side.grasps) > 45  # only from the side, if at all


def test_grasp_sets_are_written_with_a_picture_and_read_back(tmp_path, wsg):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    box = _upright(trimesh.creation.box((0.05, 0.08, 0.06)))
    box.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(box.vertices), 1)).astype(np.uint8)
    box.export(meshes / "object_0.ply")
    _upright(trimesh.creation.box((0.2, 0.2, 0.2))).export(meshes / "object_1.ply")
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"objects": {"0": [{"T_world_object": np.eye(4).tolist()}]}}))
    out = tmp_path / "grasps"
    metrics = plan_objects(meshes, poses, out, P, lambda it, **kw: it, __import__("logging").getLogger("t"))
    assert metrics["0"]["grasps"] == P.max_grasps and metrics["1"]["grasps"] == 0
    assert metrics["1"]["reason"].startswith("too wide")
    grasps, record = load_grasps(out / "object_0.json")
    assert len(grasps) == P.max_grasps and record["gripper"] == "schunk_wsg50_110"
    assert min(abs(grasps[0].width_m - w) for w in (0.05, 0.08)) < 1e-3  # across a side, not from the top
    assert np.allclose(grasps[0].T_object_grasp[:3, :3].T @ grasps[0].T_object_grasp[:3, :3], np.eye(3), atol=1e-5)
    assert (out / "object_0.png").stat().st_size > 5000 and (out / "object_1.png").exists()
    (out / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="broken.json: not a grasp set"):
        load_grasps(out / "broken.json")
    with pytest.raises(FileNotFoundError, match="run grasp_plan"):
        load_grasps(Path(tmp_path / "none.json"))
