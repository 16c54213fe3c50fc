"""Re-registration of resting objects (stages/tracking/rest_registration.py) on synthetic point
clouds and recorded cases (tests/data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from stages.geometry.transforms import make_transform, rotation_about_z, rotation_angle, transform_points
from stages.tracking.rest_registration import (RestRegistrationParams, apply_corrections, min_target_points,
                                               register_rest_segments, rest_segments)
from stages.tracking.rest_views import RestView, evenly_spaced, mean_depth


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
    20 on. view_of(frames, min_share) gives the block at its true pose (at the frames' middle one) and a
    far-away distractor."""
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

    def view_of(frames, min_share):
        return RestView(np.vstack([frames_true[frames[len(frames) // 2]], distractor]))

    return model, np.array(truth), track, view_of


def test_rest_segments_are_runs_of_one_pose():
    T = ([np.eye(4)] * 6 + [make_transform(None, [0.01 * i, 0, 0]) for i in range(1, 4)]
         + [make_transform(None, [0.1, 0, 0])] * 5)
    kept = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
    assert rest_segments(np.array(T), kept, 5) == [[0, 1, 2, 3, 4, 5], [9, 10, 11, 12, 13]]
    # frames that were not kept do not break a run, and short runs are no segments
    assert rest_segments(np.array(T), [0, 2, 4, 9, 13], 2) == [[0, 2, 4], [9, 13]]


def test_a_rest_segment_is_registered_and_the_push_interpolated(scene):
    model, truth, track, view_of = scene
    result = register_rest_segments(track, list(range(40)), model, view_of, RestRegistrationParams(min_points=500))
    assert [r.outcome for r in result.segments] == ["registered"]
    assert result.segments[0].rotation_deg == pytest.approx(6.0, abs=0.5)
    err = [np.degrees(rotation_angle(result.track[t][:3, :3].T @ truth[t][:3, :3])) for t in range(40)]
    before = [np.degrees(rotation_angle(track[t][:3, :3].T @ truth[t][:3, :3])) for t in range(40)]
    assert max(err[:10]) < 1e-9  # the first segment defines the object frame
    assert max(err[20:]) < 0.3 and min(before[20:]) > 5.9
    assert np.linalg.norm(result.track[30][:3, 3] - truth[30][:3, 3]) < 0.002
    # during the push the correction grows with the frame index; the chain's error grew too
    assert max(err[10:20]) < 0.6


def test_settings_that_cannot_register_are_refused_by_name(scene):
    model, truth, track, view_of = scene
    for params, key in ((RestRegistrationParams(icp_radii_m=()), "icp_radii_m"),
                        (RestRegistrationParams(icp_radii_m=(0.01, 0.0)), "icp_radii_m"),
                        (RestRegistrationParams(yaw_starts_deg=()), "yaw_starts_deg")):
        with pytest.raises(ValueError, match=key):
            register_rest_segments(track, list(range(40)), model, view_of, params)


def test_too_few_points_leave_the_track_as_it_was(scene):
    model, truth, track, view_of = scene
    result = register_rest_segments(track, list(range(40)), model, view_of,
                                    RestRegistrationParams(min_points_floor=10_000))
    assert [r.outcome for r in result.segments] == ["too few points"]
    assert np.array_equal(result.track, track)


def test_a_small_objects_rest_is_registered_on_its_share_of_the_first_rests_points(scene):
    model, truth, track, view_of = scene
    small = model[::8]  # 500 points: under min_points (800) in every view, the first rest's too
    few = {"min_points": 800, "min_points_floor": 150}

    def small_view(frames, min_share):
        return RestView(view_of(frames, min_share).points[::8])

    result = register_rest_segments(track, list(range(40)), small, small_view, RestRegistrationParams(**few))
    assert [r.outcome for r in result.segments] == ["registered"] and result.segments[0].target_points < 800
    assert np.degrees(rotation_angle(result.track[30][:3, :3].T @ truth[30][:3, :3])) < 0.5
    # a rest showing less than min_points_share of what the first one did stays unregistered
    result = register_rest_segments(track, list(range(40)), small, small_view,
                                    RestRegistrationParams(**few, min_points_share=1.5))
    assert [r.outcome for r in result.segments] == ["too few points"]


def test_the_fewest_target_points_follow_the_first_rest_between_floor_and_min_points():
    p = RestRegistrationParams(min_points=800, min_points_share=0.4, min_points_floor=150)
    assert [min_target_points(n, p) for n in (100, 1000, 1500, 5000)] == [150, 400, 600, 800]


def test_a_shift_the_normals_pin_is_kept(scene):
    model, truth, track, view_of = scene
    # the chain also put the block 4 mm off: the fit's centroid shift is over a 1 mm limit, but
    # the block's faces face every way, so the shift is the chain's drift and is corrected
    shifted = track.copy()
    shifted[20:, 0, 3] += 0.004
    result = register_rest_segments(shifted, list(range(40)), model, view_of,
                                    RestRegistrationParams(min_points=500, max_shift_m=0.001))
    assert [r.outcome for r in result.segments] == ["registered"]
    assert result.segments[0].shift_m > 0.003
    assert np.degrees(rotation_angle(result.track[30][:3, :3].T @ truth[30][:3, :3])) < 0.3
    assert np.linalg.norm(result.track[30][:3, 3] - truth[30][:3, 3]) < 0.001


def test_a_slide_along_a_flat_face_is_dropped():
    from stages.tracking.rest_icp import keep_pinned_shift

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
    model, truth, track, view_of = scene
    # the chain tipped the block by 5 deg and lifted it by 3 mm over the push; the rest cannot
    # be registered (too few points), so only the table says how it lies
    centroid = model.mean(axis=0)
    tipped = track.copy()
    for t in range(10, 40):
        tipped[t] = tilted_about_x(track[t], 5.0 * min((t - 9) / 11, 1.0), centroid)
    up = np.array([0, 0, 1.0])
    result = register_rest_segments(tipped, list(range(40)), model, view_of,
                                    RestRegistrationParams(min_points_floor=10_000), up=up)
    seg = result.segments[0]
    assert seg.outcome == "too few points" and seg.tilt_removed_deg == pytest.approx(5.0, abs=0.05)
    for t in (20, 30, 39):
        # the chain's yaw error (6 deg) stays, its tilt is gone, and the centroid is back at its height
        err = result.track[t][:3, :3].T @ truth[t][:3, :3]
        assert np.degrees(rotation_angle(err)) == pytest.approx(6.0, abs=0.01)
        height = transform_points(result.track[t], centroid[None])[0][2]
        assert abs(height - transform_points(truth[t], centroid[None])[0][2]) < 1e-9
    assert np.abs(result.track[5] - tipped[5]).max() < 1e-12  # the first segment is the reference
    # without a table normal, or beyond max_tilt_deg (a topple), the pose is left as it was
    for kwargs, params in (({}, RestRegistrationParams(min_points_floor=10_000)),
                           ({"up": up}, RestRegistrationParams(min_points_floor=10_000, max_tilt_deg=4.0))):
        result = register_rest_segments(tipped, list(range(40)), model, view_of, params, **kwargs)
        assert np.array_equal(result.track, tipped) and result.segments[0].tilt_removed_deg == 0.0


def test_the_depth_of_a_rest_is_averaged_without_the_robots_pixels():
    # 30 frames of a flat surface 0.8 m away with 2 mm noise, quantised in 1 mm steps; the
    # pusher hides the left third in every frame, the next third in 10 of them
    rng = np.random.default_rng(0)
    depths = np.round((0.8 + 0.002 * rng.standard_normal((30, 40, 60))) / 0.001) * 0.001
    hidden = np.zeros(depths.shape, bool)
    hidden[:, :, :20] = True
    hidden[:10, :, 20:40] = True
    depths[3, 5, 50] = np.nan  # a dropout
    d = mean_depth(depths, hidden)
    assert np.isnan(d[:, :20]).all()  # hidden in every frame: no measurement
    assert np.isfinite(d[:, 20:]).all()  # hidden in a third of the frames, or one dropout: averaged
    assert np.allclose(d[:, 20:40], depths[10:, :, 20:40].mean(axis=0))
    assert d[5, 50] == pytest.approx(np.delete(depths[:, 5, 50], 3).mean())
    # the averaged noise is about the single frame's over sqrt(30)
    assert np.std(d[:, 40:]) < 0.3 * np.std(depths[0, :, 40:])
    # pixels measured in fewer than half the frames are left out
    hidden[:16, :, 40:] = True
    assert np.isnan(mean_depth(depths, hidden)[:, 40:]).all()


def test_the_averaged_view_keeps_an_outline_the_sensor_drops_at_edges():
    # a box's top 0.75 m away in front of a table at 0.8 m, 30 frames of the Kinect-like
    # noise: the pixels beside the 5 cm jump have no measurement in 70% of the frames
    from stages.sim.depth_noise import DepthNoiseParams, apply_depth_noise

    rng = np.random.default_rng(0)
    truth = np.full((200, 60), 0.8)
    truth[:, :30] = 0.75
    depths = np.stack([apply_depth_noise(truth, DepthNoiseParams(), rng) for _ in range(30)])
    edge = depths[:, :, 29]  # the box's outermost column
    assert 0.2 < np.isfinite(edge).mean() < 0.4
    averaged = mean_depth(depths, None, RestRegistrationParams().view_min_share)
    assert np.isfinite(averaged[:, 29]).mean() > 0.45
    assert np.isfinite(averaged[:, :29]).all()
    # at half the frames the outline would lose its last column (the box one pixel short on
    # the side where it meets the table, not where a turn shows its next face)
    assert np.isfinite(mean_depth(depths, None, 0.5)[:, 29]).mean() < 0.05


def test_a_segments_view_frames_are_spread_over_it():
    frames = list(range(100, 120))
    assert evenly_spaced(frames, 5) == [100, 105, 110, 114, 119]
    assert evenly_spaced(frames, 1) == [110]
    assert evenly_spaced(frames, 50) == frames


def rendered_view(mesh: trimesh.Trimesh, T_world_object: np.ndarray):
    """The depth image (120, 160) of ``mesh`` at ``T_world_object`` seen by a camera 0.5 m away
    and 45 deg above the table, as a RestView (its points and its visibility test)."""
    from stages.geometry.camera import PinholeCamera
    from stages.geometry.transforms import invert
    from stages.geometry.registration import visible_in_depth

    K, w, h = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]]), 160, 120
    eye = np.array([0.35, 0.0, 0.35])
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T_wc = make_transform(np.c_[x, np.cross(z, x), z], eye)
    placed = mesh.copy()
    placed.apply_transform(T_world_object)
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1).reshape(-1, 3)
    rays = rays @ T_wc[:3, :3].T
    hits, ray, _ = placed.ray.intersects_location(np.repeat(eye[None], len(rays), 0), rays, multiple_hits=False)
    depth = np.full(h * w, np.nan)
    depth[ray] = (hits - eye) @ z
    depth = depth.reshape(h, w)
    cam = PinholeCamera(K, w, h)
    T_cw = invert(T_wc)
    return RestView(transform_points(T_wc, cam.backproject(depth)[0]),
                    lambda points_w, tol: visible_in_depth(cam, transform_points(T_cw, points_w), depth, tol))


def test_the_fit_counts_only_the_model_points_the_view_shows():
    from stages.tracking.rest_icp import fit_rest_view

    # a roundish object (an ellipsoid with a block on one end) modelled all round, seen from
    # one side: without the visibility test most of the model has no match, and a perfect fit
    # reads as a poor one (an inlier share under min_fitness, 0.4)
    body = trimesh.creation.icosphere(subdivisions=4).apply_scale([0.05, 0.03, 0.025])
    handle = trimesh.creation.box(extents=[0.03, 0.02, 0.02]).apply_translation([0.03, 0, 0.025])
    mesh = trimesh.util.concatenate([body, handle])
    model = np.asarray(trimesh.sample.sample_surface(mesh, 3000, seed=0)[0])
    truth = make_transform(rotation_about_z(np.radians(40.0)), [0.0, 0.0, 0.025])
    view = rendered_view(mesh, truth)
    guess = yaw_about(truth, -6.0)
    C_true = truth @ np.linalg.inv(guess)
    p = RestRegistrationParams()
    C, fitness, used = fit_rest_view(transform_points(guess, model), view, np.eye(4), p)
    assert np.degrees(rotation_angle(C[:3, :3] @ C_true[:3, :3].T)) < 1.0
    assert fitness > 0.9 and used < 0.5 * len(model)
    _, fitness_all, used_all = fit_rest_view(transform_points(guess, model), view, np.eye(4),
                                             RestRegistrationParams(visible_tolerance_m=0.0))
    assert used_all == len(model) and fitness_all < p.min_fitness


def test_a_turned_start_finds_the_basin_the_predicted_pose_misses():
    # recorded (the default scene's cat at its third rest after a push, turned 142 deg since
    # its first view): source = the model at the predicted pose, 5.9 deg off; target = the
    # rest's points near it and its averaged depth (a crop, in 0.1 mm); C_true = the correction
    # to the true pose (from the simulator)
    from stages.geometry.camera import PinholeCamera
    from stages.geometry.registration import one_openmp_thread, visible_in_depth
    from stages.tracking.rest_icp import fit_rest_view, register_rest_view

    data = np.load(Path(__file__).parent / "data" / "cat_turned_basin.npz")
    depth = data["depth_dmm"].astype(float) / 1e4
    depth[depth == 0] = np.nan
    cam = PinholeCamera(data["K"], depth.shape[1], depth.shape[0])
    T_cam_world = data["T_cam_world"]
    view = RestView(data["target"].astype(float),
                    lambda points_w, tol: visible_in_depth(cam, transform_points(T_cam_world, points_w), depth, tol))
    source, C_true = data["source"].astype(float), data["C_true"]
    off = lambda C: np.degrees(rotation_angle(C[:3, :3] @ C_true[:3, :3].T))  # noqa: E731
    p = RestRegistrationParams()
    with one_openmp_thread():  # as pose_init runs it
        C_one, fitness_one, _ = fit_rest_view(source, view, np.eye(4), p)
        C, fitness, yaw = register_rest_view(source, view, data["up"], p)
        C_alone, _, yaw_alone = register_rest_view(source, view, None, p)  # no table normal: one start
    assert off(np.eye(4)) > 5.0
    assert off(C_one) > 10.0  # from the predicted pose alone ICP runs into another basin
    assert off(C) < 1.0 and fitness > fitness_one and yaw != 0.0
    assert yaw_alone == 0.0 and np.allclose(C_alone, C_one)


def test_a_diverging_point_to_plane_step_is_redone_point_to_point():
    # recorded: the default scene's cat at its last rest, turned ~157 deg since its first
    # view, so the model (mostly its first side) meets the target (mostly its far side).
    # source = the model at the predicted pose, target = the frame's points near it (world, m);
    # C_true = the correction that puts the model at its true pose (from the simulator)
    from stages.geometry.transforms import rotation_angle
    from stages.geometry.registration import icp, one_openmp_thread
    from stages.tracking.rest_icp import guarded_icp

    data = np.load(Path(__file__).parent / "data" / "cat_far_side.npz")
    source, target, C_true = data["source"].astype(float), data["target"].astype(float), data["C_true"]
    off = lambda C: np.degrees(rotation_angle(C[:3, :3] @ C_true[:3, :3].T))  # noqa: E731
    C_plane, C_guarded = np.eye(4), np.eye(4)
    with one_openmp_thread():  # as pose_init runs it
        for radius in (0.015, 0.0075, 0.00375):  # the radii pose_init used when this was recorded
            C_plane, fitness_plane, _ = icp(source, target, C_plane, radius, point_to_plane=True, normal_radius=0.01)
            C_guarded, fitness = guarded_icp(source, target, C_guarded, radius, 0.01, 15.0)
    assert fitness_plane < 0.1 or off(C_plane) > 15, (fitness_plane, off(C_plane))  # point-to-plane alone runs off
    assert off(C_guarded) < 2.0 and fitness > 0.5, (off(C_guarded), fitness)
