"""Re-registration of resting objects (stages/rest_registration.py) on synthetic point clouds and one recorded case (tests/data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from stages.geometry import make_transform, rotation_about_z, rotation_angle, transform_points
from stages.rest_registration import RestRegistrationParams, apply_corrections, register_rest_segments, rest_segments


def l_block_points(count: int = 4000, seed: int = 0) -> np.ndarray:
    """Surface points (count, 3) of an L-shaped block, 12 x 8 x 6 cm with a 5 x 4 x 4 cm step on
    top: no symmetry about the vertical, so its yaw is observable. Object frame, metres."""
    base = trimesh.creation.box(extents=[0.12, 0.08, 0.03])
    step = trimesh.creation.box(extents=[0.05, 0.04, 0.03])
    step.apply_translation([0.035, 0.02, 0.03])
    mesh = trimesh.util.concatenate([base, step])
    return np.asarray(trimesh.sample.sample_surface(mesh, count, seed=seed)[0])


def yaw_about(T: np.ndarray, degrees: float) -> np.ndarray:
    """``T`` turned by ``degrees`` about the vertical through its origin."""
    return T @ make_transform(rotation_about_z(np.radians(degrees)))


@pytest.fixture
def scene():
    """40 frames: rest at T0 (0-9), a push (10-19) turning the block by 30 deg about z, rest at
    T1 (20-39). The chained track undershot the turn by 6 deg and holds that error from frame
    20 on. scene_points gives the block at its true pose and a far-away distractor."""
    model = l_block_points()
    T0 = make_transform(None, [0.6, 0.1, 0.03])
    T1 = make_transform(rotation_about_z(np.radians(30.0)), [0.65, 0.12, 0.03])
    truth = [T0] * 10 + [T0] * 10 + [T1] * 20
    track = np.array([T0] * 10 + [T0] * 10 + [yaw_about(T1, -6.0)] * 20)
    for t in range(10, 20):  # the push: the truth and the chain move in steps
        a = (t - 9) / 11
        truth[t] = make_transform(rotation_about_z(np.radians(30.0 * a)), T0[:3, 3] * (1 - a) + T1[:3, 3] * a)
        track[t] = yaw_about(truth[t], -6.0 * a)
    distractor = np.random.default_rng(1).uniform([0.9, -0.2, 0.0], [1.0, -0.1, 0.1], (500, 3))
    frames_true = [transform_points(T, model) for T in truth]

    def scene_points(t):
        return np.vstack([frames_true[t], distractor])

    return model, np.array(truth), track, scene_points


def test_rest_segments_are_runs_of_one_pose():
    T = [np.eye(4)] * 6 + [make_transform(None, [0.01 * i, 0, 0]) for i in range(1, 4)] + [make_transform(None, [0.1, 0, 0])] * 5
    kept = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
    assert rest_segments(np.array(T), kept, 5) == [[0, 1, 2, 3, 4, 5], [9, 10, 11, 12, 13]]
    # frames that were not kept do not break a run, and short runs are no segments
    assert rest_segments(np.array(T), [0, 2, 4, 9, 13], 2) == [[0, 2, 4], [9, 13]]


def test_a_rest_segment_is_registered_and_the_push_interpolated(scene):
    model, truth, track, scene_points = scene
    result = register_rest_segments(track, list(range(40)), model, scene_points, RestRegistrationParams(min_points=500))
    assert [r.outcome for r in result.segments] == ["registered"]
    assert result.segments[0].rotation_deg == pytest.approx(6.0, abs=0.5)
    err = [np.degrees(rotation_angle(result.track[t][:3, :3].T @ truth[t][:3, :3])) for t in range(40)]
    before = [np.degrees(rotation_angle(track[t][:3, :3].T @ truth[t][:3, :3])) for t in range(40)]
    assert max(err[:10]) < 1e-9  # the first segment defines the object frame
    assert max(err[20:]) < 0.3 and min(before[20:]) > 5.9
    assert np.linalg.norm(result.track[30][:3, 3] - truth[30][:3, 3]) < 0.002
    # during the push the correction grows with the frame index; the chain's error grew too
    assert max(err[10:20]) < 0.6


def test_too_few_points_leave_the_track_as_it_was(scene):
    model, truth, track, scene_points = scene
    result = register_rest_segments(track, list(range(40)), model, scene_points,
                                    RestRegistrationParams(min_points=10_000))
    assert [r.outcome for r in result.segments] == ["too few points"]
    assert np.array_equal(result.track, track)


def test_a_shift_the_normals_pin_is_kept(scene):
    model, truth, track, scene_points = scene
    # the chain also put the block 4 mm off: the fit's centroid shift is over a 1 mm limit, but
    # the block's faces face every way, so the shift is the chain's drift and is corrected
    shifted = track.copy()
    shifted[20:, 0, 3] += 0.004
    result = register_rest_segments(shifted, list(range(40)), model, scene_points,
                                    RestRegistrationParams(min_points=500, max_shift_m=0.001))
    assert [r.outcome for r in result.segments] == ["registered"]
    assert result.segments[0].shift_m > 0.003
    assert np.degrees(rotation_angle(result.track[30][:3, :3].T @ truth[30][:3, :3])) < 0.3
    assert np.linalg.norm(result.track[30][:3, 3] - truth[30][:3, 3]) < 0.001


def test_a_slide_along_a_flat_face_is_dropped():
    from stages.rest_registration import keep_pinned_shift

    # a 20 x 6 x 5 cm box seen on its top and one long side only: no normal has a component
    # along its length (x), so a shift along x is a slide; one along y (the side's normal) is not
    rng = np.random.default_rng(0)
    top = np.c_[rng.uniform(-0.1, 0.1, 3000), rng.uniform(-0.03, 0.03, 3000), np.full(3000, 0.05)]
    side = np.c_[rng.uniform(-0.1, 0.1, 3000), np.full(3000, -0.03), rng.uniform(0.0, 0.05, 3000)]
    seen = np.vstack([top, side])
    centroid = seen.mean(axis=0)
    C = make_transform(rotation_about_z(np.radians(2.0)), [0.0, 0.0, 0.0])
    C[:3, 3] = centroid + np.array([0.015, 0.004, 0.0]) - C[:3, :3] @ centroid  # 1.5 cm along x, 4 mm along y
    out, pinned = keep_pinned_shift(C, centroid, seen, seen, RestRegistrationParams())
    assert pinned == 2
    assert np.allclose(out[:3, :3], C[:3, :3])
    assert np.allclose(transform_points(out, centroid[None])[0] - centroid, [0.0, 0.004, 0.0], atol=1e-4)
    # with the short end in view too, every direction is pinned and the whole shift stays
    end = np.c_[np.full(1500, 0.1), rng.uniform(-0.03, 0.03, 1500), rng.uniform(0.0, 0.05, 1500)]
    whole = np.vstack([seen, end])
    out, pinned = keep_pinned_shift(C, centroid, whole, whole, RestRegistrationParams())
    assert pinned == 3 and np.allclose(out, C)


def test_corrections_interpolate_between_segments():
    track = np.array([make_transform(None, [0.01 * t, 0, 0]) for t in range(20)])
    D1 = make_transform(rotation_about_z(np.radians(10.0)), [0.0, 0.02, 0.0])
    out = apply_corrections(track, [(0, 4, np.eye(4)), (10, 14, D1)])
    assert np.allclose(out[:5], track[:5])
    assert np.allclose(out[12], track[12] @ D1) and np.allclose(out[19], track[19] @ D1)
    middle = np.linalg.inv(track[7]) @ out[7]  # alpha = (7 - 4) / (10 - 4)
    assert np.degrees(rotation_angle(middle[:3, :3])) == pytest.approx(5.0, abs=1e-9)
    assert middle[1, 3] == pytest.approx(0.01)


def tilted_about_x(T: np.ndarray, degrees: float, centroid: np.ndarray) -> np.ndarray:
    """``T`` tipped by ``degrees`` about the world x axis through the object's ``centroid``."""
    c = transform_points(T, centroid[None])[0]
    a = np.radians(degrees)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return make_transform(R, c + 0.003 * np.array([0, 0, 1.0])) @ make_transform(None, -c) @ T


def test_an_unregistered_segment_falls_back_on_the_table(scene):
    model, truth, track, scene_points = scene
    # the chain tipped the block by 5 deg and lifted it by 3 mm over the push; the rest cannot
    # be registered (too few points), so only the table says how it lies
    centroid = model.mean(axis=0)
    tipped = track.copy()
    for t in range(10, 40):
        tipped[t] = tilted_about_x(track[t], 5.0 * min((t - 9) / 11, 1.0), centroid)
    up = np.array([0, 0, 1.0])
    result = register_rest_segments(tipped, list(range(40)), model, scene_points,
                                    RestRegistrationParams(min_points=10_000), up=up)
    seg = result.segments[0]
    assert seg.outcome == "too few points" and seg.tilt_removed_deg == pytest.approx(5.0, abs=0.05)
    for t in (20, 30, 39):
        # the chain's yaw error (6 deg) stays, its tilt is gone, and the centroid is back at its height
        err = result.track[t][:3, :3].T @ truth[t][:3, :3]
        assert np.degrees(rotation_angle(err)) == pytest.approx(6.0, abs=0.01)
        assert abs(transform_points(result.track[t], centroid[None])[0][2] - transform_points(truth[t], centroid[None])[0][2]) < 1e-9
    assert np.abs(result.track[5] - tipped[5]).max() < 1e-12  # the first segment is the reference
    # without a table normal, or beyond max_tilt_deg (a topple), the pose is left as it was
    for kwargs, params in (({}, RestRegistrationParams(min_points=10_000)),
                           ({"up": up}, RestRegistrationParams(min_points=10_000, max_tilt_deg=4.0))):
        result = register_rest_segments(tipped, list(range(40)), model, scene_points, params, **kwargs)
        assert np.array_equal(result.track, tipped) and result.segments[0].tilt_removed_deg == 0.0


def test_a_segment_is_registered_where_the_object_is_seen_best(scene):
    model, truth, track, scene_points = scene
    # the pusher still covers the block at the segment's middle frame (30): half its points
    # are gone there; the last frame shows it whole
    def occluded(t):
        points = scene_points(t)
        return points[points[:, 0] > 0.65] if 21 <= t <= 38 else points

    result = register_rest_segments(track, list(range(40)), model, occluded,
                                    RestRegistrationParams(min_points=500, candidate_frames=3))
    seg = result.segments[0]
    assert seg.frame in (20, 39) and seg.outcome == "registered"
    assert np.degrees(rotation_angle(result.track[30][:3, :3].T @ truth[30][:3, :3])) < 0.3


def test_the_frame_kept_is_the_one_icp_fits_best_not_the_one_with_most_points(scene):
    model, truth, track, scene_points = scene
    # at frames 21-38 the pusher hides half the block and its own points crowd in beside it:
    # more points near the predicted block than the whole block gives, yet half the model
    # finds no match there
    pusher = np.random.default_rng(2).uniform([0.0, -0.01, 0.0], [0.01, 0.01, 0.08], (6000, 3))

    def crowded(t):
        points = scene_points(t)
        if not 21 <= t <= 38:
            return points
        kept = points[points[:, 0] > 0.65]
        return np.vstack([kept, pusher + [0.655, 0.12, 0.0]])

    p = RestRegistrationParams(min_points=500, candidate_frames=3)
    result = register_rest_segments(track, list(range(40)), model, crowded, p)
    seg = result.segments[0]
    assert seg.frame in (20, 39) and seg.outcome == "registered" and seg.fitness > 0.9
    assert np.degrees(rotation_angle(result.track[30][:3, :3].T @ truth[30][:3, :3])) < 0.3
    # at its middle frame alone the fit is worse
    middle = register_rest_segments(track, list(range(40)), model, crowded,
                                    RestRegistrationParams(min_points=500, candidate_frames=1)).segments[0]
    assert middle.frame == 30 and middle.fitness < seg.fitness


def test_a_diverging_point_to_plane_step_is_redone_point_to_point():
    # recorded: the default scene's cat at its last rest, turned ~157 deg since its first
    # view, so the model (mostly its first side) meets the target (mostly its far side).
    # source = the model at the predicted pose, target = the frame's points near it (world, m);
    # C_true = the correction that puts the model at its true pose (from the simulator)
    from stages.geometry import rotation_angle
    from stages.registration import icp, one_openmp_thread
    from stages.rest_registration import guarded_icp

    data = np.load(Path(__file__).parent / "data" / "cat_far_side.npz")
    source, target, C_true = data["source"].astype(float), data["target"].astype(float), data["C_true"]
    off = lambda C: np.degrees(rotation_angle(C[:3, :3] @ C_true[:3, :3].T))  # noqa: E731
    C_plane, C_guarded = np.eye(4), np.eye(4)
    with one_openmp_thread():  # as pose_init runs it
        for radius in (0.015, 0.0075, 0.00375):  # RestRegistrationParams' crop_m, /2, /4
            C_plane, fitness_plane, _ = icp(source, target, C_plane, radius, point_to_plane=True, normal_radius=0.01)
            C_guarded, fitness = guarded_icp(source, target, C_guarded, radius, 0.01, 15.0)
    assert fitness_plane < 0.1 or off(C_plane) > 15, (fitness_plane, off(C_plane))  # point-to-plane alone runs off
    assert off(C_guarded) < 2.0 and fitness > 0.5, (off(C_guarded), fitness)
