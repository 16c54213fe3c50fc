"""PVNet's parts on small real data: the network's shapes, its targets, keypoint voting on a
synthetic vector field, PnP + ICP on a rendered view, and a training loss that falls."""

from __future__ import annotations

import logging

import numpy as np
import pytest


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    from stages.geometry.transforms import rotvec_to_matrix

    return rotvec_to_matrix(np.array([rx, ry, rz]))


def test_network_outputs_at_stride_two_with_a_channel_pair_per_object_and_keypoint():
    import torch

    from stages.memorization.pvnet import PVNet

    net = PVNet(objects=3, keypoints=9, width=0.25).eval()
    with torch.no_grad():
        seg, vertex = net(torch.rand(2, 3, 64, 96))
    assert seg.shape == (2, 4, 32, 48)
    assert vertex.shape == (2, 3 * 9 * 2, 32, 48)


def test_targets_point_from_each_cell_to_its_objects_keypoints():
    from stages.memorization.training_data import Sample, targets

    label = np.zeros((32, 32), np.uint8)
    label[8:24, 8:24] = 2
    kps = np.array([[20.0, 4.0], [4.0, 28.0]])
    label_t, vertex = targets(Sample(np.zeros((32, 32, 3), np.uint8), label, {2: kps}), classes=2, keypoints=2,
                              stride=2)
    assert label_t.shape == (16, 16) and set(np.unique(label_t)) == {0, 2}
    assert np.all(vertex[:4] == 0)  # class 1's channels are empty
    i, j = 6, 5  # a cell of class 2, centred on pixel (2 * 5 + 0.5, 2 * 6 + 0.5)
    d = kps[0] - np.array([2 * j + 0.5, 2 * i + 0.5])
    assert np.allclose(vertex[4:6, i, j], d / np.linalg.norm(d), atol=1e-6)
    assert np.allclose(np.linalg.norm(vertex[4:8].reshape(2, 2, 16, 16), axis=1)[:, label_t == 2], 1, atol=1e-5)


def test_voting_recovers_keypoints_from_a_noisy_vector_field_with_outliers():
    from stages.memorization.voting import VotingParams, vote_keypoints

    rng = np.random.default_rng(3)
    pixels = rng.uniform(20, 80, (1500, 2))
    keypoints = np.array([[50.3, 47.9], [10.0, 95.5], [130.2, 60.1]])  # one inside, two outside the pixels
    d = keypoints[None] - pixels[:, None]
    angle = rng.normal(0, np.deg2rad(2.0), d.shape[:2])
    c, s = np.cos(angle), np.sin(angle)
    vectors = np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], -1)
    vectors[:300] = rng.normal(size=(300, 3, 2))  # a fifth of the pixels point anywhere
    votes = vote_keypoints(pixels, vectors, VotingParams(hypotheses=256, inlier_cos=0.99))
    for vote, truth, tolerance in zip(votes, keypoints, (0.6, 2.5, 2.5)):  # px: far outside, less certain
        assert np.linalg.norm(vote.point - truth) < tolerance
        assert 0.5 < vote.inlier_share <= 0.85
        assert np.linalg.norm(vote.mean - truth) < 3 * np.sqrt(np.trace(vote.cov))
    assert np.trace(votes[0].cov) < np.trace(votes[2].cov)  # the hypotheses spread more far away


@pytest.fixture(scope="module")
def rendered_box():
    """A box rendered at a known pose by the synthetic set's renderer: (mesh, K, T, depth, mask)."""
    import trimesh

    from stages.memorization.rendering import MeshRenderer

    mesh = trimesh.creation.box((0.12, 0.08, 0.05))
    mesh.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    K = np.array([[300.0, 0, 127.5], [0, 300.0, 127.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = _rotation(0.5, -0.3, 0.8)
    T[:3, 3] = [0.03, -0.02, 0.55]
    with MeshRenderer({1: mesh}, 256) as renderer:
        out = renderer.render(K, {1: T})
    return mesh, K, T, out


def test_pnp_and_icp_recover_a_known_pose_from_a_rendered_view(rendered_box):
    import trimesh

    from stages.geometry.transforms import rotation_angle
    from stages.memorization.keypoints import project_points, surface_keypoints
    from stages.memorization.pose_estimation import EstimateParams, refine_by_icp, solve_pnp

    mesh, K, T, out = rendered_box
    depth = np.where(out.depth > 0, out.depth, np.nan)
    kps = surface_keypoints(np.asarray(mesh.vertices), 8)
    uv = project_points(K, T, kps) + np.random.default_rng(0).normal(0, 1.0, (len(kps), 2))
    T_pnp = solve_pnp(kps, uv, K)
    assert T_pnp is not None
    assert np.linalg.norm(T_pnp[:3, 3] - T[:3, 3]) < 0.02
    surface = np.asarray(trimesh.sample.sample_surface_even(mesh, 3000, seed=0)[0])
    T_icp, report = refine_by_icp(T_pnp, surface, depth, out.depth > 0, K, EstimateParams())
    assert report["used"], report
    assert np.linalg.norm(T_icp[:3, 3] - T[:3, 3]) < 0.002
    assert np.rad2deg(rotation_angle(T_icp[:3, :3].T @ T[:3, :3])) < 1.0


def test_icp_reaches_a_pose_whose_distance_pnp_got_wrong_after_aligning_to_the_depth(rendered_box):
    """RGB-only PnP of a small object errs mostly in distance: 12 % too far here (about 8 cm),
    beyond ICP's 2 cm correspondences; sliding the pose along its ray to the depth first
    brings ICP home, and without it ICP does not get there."""
    import trimesh

    from stages.geometry.camera import PinholeCamera
    from stages.geometry.transforms import rotation_angle
    from stages.memorization.pose_estimation import EstimateParams, align_to_depth, refine_by_icp

    mesh, K, T, out = rendered_box
    depth = np.where(out.depth > 0, out.depth, np.nan)
    surface = np.asarray(trimesh.sample.sample_surface_even(mesh, 3000, seed=0)[0])
    T_far = T.copy()
    T_far[:3, 3] *= 1.12
    assert np.linalg.norm(T_far[:3, 3] - T[:3, 3]) > 0.05
    pts, _ = PinholeCamera(K, depth.shape[1], depth.shape[0]).backproject(depth, out.depth > 0)
    assert np.linalg.norm(align_to_depth(T_far, pts, surface, K)[:3, 3] - T[:3, 3]) < 0.01
    T_icp, report = refine_by_icp(T_far, surface, depth, out.depth > 0, K, EstimateParams())
    assert report["used"] and report["depth_shift_m"] > 0.05, report
    assert np.linalg.norm(T_icp[:3, 3] - T[:3, 3]) < 0.002
    assert np.rad2deg(rotation_angle(T_icp[:3, :3].T @ T[:3, :3])) < 1.0
    T_plain, plain = refine_by_icp(T_far, surface, depth, out.depth > 0, K, EstimateParams(icp_align_depth="none"))
    assert not plain["used"] or np.linalg.norm(T_plain[:3, 3] - T[:3, 3]) > 0.01


def test_turned_starts_skip_a_boxs_symmetries_and_turn_an_asymmetric_shape_half_round():
    import trimesh

    from stages.geometry.transforms import rotation_angle
    from stages.memorization.pose_estimation import turned_starts

    box = trimesh.creation.box(extents=(0.12, 0.08, 0.05))
    pts = np.asarray(trimesh.sample.sample_surface_even(box, 3000, seed=0)[0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation(0.3, -0.2, 0.5), (0.05, -0.02, 0.6)
    assert turned_starts(T, pts, symmetry_mm=3.0) == []  # each half turn maps a box onto itself
    # a box with a block on one end: no half turn about its principal axes is a symmetry
    ell = trimesh.util.concatenate([box, trimesh.creation.box(extents=(0.04, 0.08, 0.05),
                                                              transform=trimesh.transformations.translation_matrix(
                                                                  (0.04, 0.0, 0.05)))])
    pts = np.asarray(trimesh.sample.sample_surface_even(ell, 3000, seed=0)[0])
    starts = turned_starts(T, pts, symmetry_mm=3.0)
    assert len(starts) == 3
    centre = pts.mean(0)
    for S in starts:
        assert np.rad2deg(rotation_angle(T[:3, :3].T @ S[:3, :3])) == pytest.approx(180.0, abs=1e-3)
        # the turn is about the model's centroid: it stays where it was in the camera
        assert np.allclose(S[:3, :3] @ centre + S[:3, 3], T[:3, :3] @ centre + T[:3, 3], atol=1e-9)


def test_icp_is_skipped_and_says_why_without_depth_points(rendered_box):
    import trimesh

    from stages.memorization.pose_estimation import EstimateParams, refine_by_icp

    mesh, K, T, out = rendered_box
    surface = np.asarray(trimesh.sample.sample_surface_even(mesh, 500, seed=0)[0])
    T_out, report = refine_by_icp(T, surface, np.full(out.depth.shape, np.nan), out.depth > 0, K, EstimateParams())
    assert not report["used"] and "depth points" in report["reason"]
    assert np.array_equal(T_out, T)


def test_training_loss_falls_on_drawn_objects():
    import cv2

    from stages.memorization.training import PVNetParams, TrainingSet, train_pvnet
    from stages.memorization.training_data import Sample
    from stages.neural.determinism import deterministic_torch

    rng = np.random.default_rng(0)
    samples = []
    for _ in range(24):
        rgb = rng.integers(0, 60, (64, 64, 3)).astype(np.uint8)
        label = np.zeros((64, 64), np.uint8)
        c = rng.uniform(22, 42, 2)
        cv2.circle(rgb, tuple(int(v) for v in c), 14, (220, 60, 30), -1)
        cv2.circle(label, tuple(int(v) for v in c), 14, 1, -1)
        kps = np.array([c + [10, 0], c - [0, 10], c])
        samples.append(Sample(rgb, label, {1: kps}))
    data = TrainingSet([1], {1: np.zeros((3, 3))}, samples, [])
    p = PVNetParams(width=0.25, keypoints=2, iterations=60, batch_size=8, learning_rate=3e-3, sources="synthetic")
    with deterministic_torch(2, 0):
        _, history = train_pvnet(data, p, "cpu", lambda it, **kw: it, logging.getLogger("test"))
    first, last = np.mean(history["total"][:10]), np.mean(history["total"][-10:])
    assert last < 0.6 * first, (first, last)
    assert np.mean(history["vote"][-10:]) < np.mean(history["vote"][:10])
