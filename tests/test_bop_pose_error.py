"""The BOP pose errors (stages/evaluation/bop_pose_error.py) give the known answers of poses
whose errors can be worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from stages.evaluation import bop_pose_error as pe
from stages.memorization.models_info import model_info

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
HALF = np.array([50.0, 30.0, 20.0])  # a 100 x 60 x 40 mm box's half extents


def _box_points(subdivisions: int = 3) -> np.ndarray:
    """Vertices of a subdivided box (mm): a point set symmetric under the box's half-turns."""
    box = trimesh.creation.box(2 * HALF)
    for _ in range(subdivisions):
        box = box.subdivide()
    return np.asarray(box.vertices)


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


R_GT = Rotation.from_euler("xyz", [10, -40, 25], degrees=True).as_matrix()
T_GT = np.array([30.0, -20.0, 800.0])


def test_add_of_a_translation_offset_is_that_offset():
    pts = _box_points()
    offset = np.array([3.0, -4.0, 12.0])  # 13 mm
    assert pe.add(R_GT, T_GT + offset, R_GT, T_GT, pts) == pytest.approx(13.0, abs=1e-9)
    assert pe.te(T_GT + offset, T_GT) == pytest.approx(13.0, abs=1e-12)
    assert pe.add(R_GT, T_GT, R_GT, T_GT, pts) == 0.0


def test_add_of_a_half_turn_of_a_box():
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * HALF
    # a half-turn about the model's z moves each corner (x, y, z) to (-x, -y, z): 2 * sqrt(x^2 + y^2) away
    expected = 2.0 * np.hypot(HALF[0], HALF[1])
    assert pe.add(R_GT @ _rz(180), T_GT, R_GT, T_GT, corners) == pytest.approx(expected, rel=1e-12)
    pts = _box_points()
    expected_mean = np.mean(2.0 * np.hypot(pts[:, 0], pts[:, 1]))
    assert pe.add(R_GT @ _rz(180), T_GT, R_GT, T_GT, pts) == pytest.approx(expected_mean, rel=1e-12)


def test_add_s_forgives_a_symmetric_flip_and_add_does_not():
    pts = _box_points()
    flipped = R_GT @ _rz(180)
    assert pe.adi(flipped, T_GT, R_GT, T_GT, pts) < 1e-9
    assert pe.add(flipped, T_GT, R_GT, T_GT, pts) > 40.0
    # a 90-degree turn is no symmetry of a 100 x 60 box: ADD-S sees it
    assert pe.adi(R_GT @ _rz(90), T_GT, R_GT, T_GT, pts) > 5.0


def test_rotation_error_in_degrees():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R_est = Rotation.from_rotvec(np.radians(7.0) * axis).as_matrix() @ R_GT
    assert pe.re(R_est, R_GT) == pytest.approx(7.0, abs=1e-9)
    assert pe.re(R_GT, R_GT) == pytest.approx(0.0, abs=1e-5)  # clipped, not NaN
    assert pe.re(R_GT @ _rz(180), R_GT) == pytest.approx(180.0, abs=1e-6)


def test_projection_error_of_a_pure_depth_offset():
    # points on the plane z = 0 of the model, model frame = camera frame, at depth Z, then moved
    # dz further: each point's image moves towards the principal point by f r (1/Z - 1/(Z + dz))
    pts = np.array([[10.0, 0.0, 0.0], [0.0, -20.0, 0.0], [30.0, 40.0, 0.0], [0.0, 0.0, 0.0]])
    Z, dz = 500.0, 100.0
    r = np.hypot(pts[:, 0], pts[:, 1])
    expected = np.mean(600.0 * r * (1.0 / Z - 1.0 / (Z + dz)))
    err = pe.proj(np.eye(3), np.array([0, 0, Z + dz]), np.eye(3), np.array([0, 0, Z]), K, pts)
    assert err == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(pe.project(pts[:1], K, np.eye(3), [0, 0, Z]), [[320.0 + 600.0 * 10 / Z, 240.0]])


def test_cm_degree_criterion_boundaries():
    assert pe.cm_deg_correct(R_GT, T_GT + [0, 0, 49.9], R_GT, T_GT)  # mm
    assert not pe.cm_deg_correct(R_GT, T_GT + [0, 0, 50.0], R_GT, T_GT)  # 5 cm is not below 5 cm
    assert pe.cm_deg_correct(R_GT, T_GT / 1000 + [0, 0.0499, 0], R_GT, T_GT / 1000, unit_mm=False)
    assert not pe.cm_deg_correct(R_GT, T_GT / 1000 + [0, 0.0501, 0], R_GT, T_GT / 1000, unit_mm=False)
    assert pe.cm_deg_correct(_rz(4.9) @ R_GT, T_GT, R_GT, T_GT)
    assert not pe.cm_deg_correct(_rz(5.1) @ R_GT, T_GT, R_GT, T_GT)
    assert pe.cm_deg_correct(_rz(9.0) @ R_GT, T_GT + [0, 90, 0], R_GT, T_GT, cm=10, deg=10)
    assert pe.add_correct(9.99, 100.0) and not pe.add_correct(10.0, 100.0)
    assert pe.add_correct(19.0, 100.0, fraction=0.2)


def test_symmetry_transforms_identity_first_and_sampled_continuous():
    assert len(pe.symmetry_transforms({"diameter": 1.0})) == 1
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[:3, 3] = [0.0, 20.0, 10.0]  # a flip about the line y = 10, z = 5 (mm)
    info = {"symmetries_discrete": [flip.ravel().tolist()],
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5.0, 0.0, 0.0]}]}
    syms = pe.symmetry_transforms(info, max_continuous_step_deg=10.0)
    assert len(syms) == 2 * 36
    np.testing.assert_array_equal(syms[0][0], np.eye(3))
    np.testing.assert_array_equal(syms[0][1], np.zeros(3))
    assert any(np.allclose(R, flip[:3, :3]) and np.allclose(t, flip[:3, 3]) for R, t in syms)
    angles = sorted(pe.re(R, np.eye(3)) for R, _ in syms[:36])
    np.testing.assert_allclose(angles[1:3], [10.0, 10.0], atol=1e-9)
    for R, t in syms[:36]:  # rotations about the axis through (5, 0, 0) keep that point
        np.testing.assert_allclose(R @ [5.0, 0.0, 7.0] + t, [5.0, 0.0, 7.0], atol=1e-9)
    assert len(pe.symmetry_transforms(info)) == 2 * 360


def test_mssd_and_mspd_take_the_best_symmetric_pose():
    pts = _box_points(2)
    info = model_info(pts, [np.diag([-1.0, -1.0, 1.0, 1.0])])
    syms = pe.symmetry_transforms(info)
    assert len(syms) == 2
    flipped = R_GT @ _rz(180)
    assert pe.mssd(flipped, T_GT, R_GT, T_GT, pts, syms) < 1e-9
    assert pe.mspd(flipped, T_GT, R_GT, T_GT, K, pts, syms) < 1e-6
    # without the symmetry the flip's worst point is a corner, 2 * sqrt(50^2 + 30^2) mm away
    assert pe.mssd(flipped, T_GT, R_GT, T_GT, pts, syms[:1]) == pytest.approx(2 * np.hypot(50, 30), rel=1e-12)
    offset = np.array([0.0, 0.0, 7.0])
    assert pe.mssd(R_GT, T_GT + offset, R_GT, T_GT, pts, syms) == pytest.approx(7.0, rel=1e-12)
    mspd = pe.mspd(R_GT, T_GT + [2.0, 0, 0], R_GT, T_GT, K, pts, syms)
    worst = np.max(np.abs(600.0 * 2.0 / (pts @ R_GT.T + T_GT)[:, 2]))  # a sideways shift of 2 mm at depth z
    assert mspd == pytest.approx(worst, rel=1e-9)
