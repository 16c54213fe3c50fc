"""Smoothing of a pose track's moving frames (stages.tracking.smoothing)."""

from __future__ import annotations

import numpy as np

from stages.geometry.transforms import make_transform, matrix_to_quat, quat_to_matrix, rotation_angle, rotation_about_z
from stages.tracking.smoothing import average_pose, smooth_motion_frames


def _pose(yaw_deg: float, x: float) -> np.ndarray:
    return make_transform(rotation_about_z(np.radians(yaw_deg)), np.array([x, 0.0, 0.05]))


def test_the_average_of_poses_symmetric_about_one_is_that_pose_whatever_the_quaternion_signs():
    centre = make_transform(quat_to_matrix(np.array([0.3, -0.2, 0.5, 0.78]) / np.linalg.norm([0.3, -0.2, 0.5, 0.78])),
                            np.array([0.1, 0.2, 0.3]))
    turns = [make_transform(rotation_about_z(np.radians(a)), np.array([d, 0.0, 0.0]))
             for a, d in ((3, 0.01), (-3, -0.01))]
    T = np.stack([centre @ turns[0], centre, centre @ turns[1]])
    avg = average_pose(T, reference=1)
    assert np.degrees(rotation_angle(avg[:3, :3].T @ centre[:3, :3])) < 1e-6
    assert np.allclose(avg[:3, 3], centre[:3, 3])
    # q and -q are the same rotation; the signs are aligned to the reference's, so which
    # pose is the reference does not matter, even when one's quaternion has the other sign
    q = matrix_to_quat(T[0, :3, :3])
    assert np.allclose(quat_to_matrix(-q), T[0, :3, :3])
    assert np.allclose(average_pose(T, reference=0), avg)
    assert np.allclose(average_pose(T, reference=2), avg)


def test_smoothing_cuts_a_moving_objects_step_noise_and_leaves_rests_and_dropped_frames_as_they_are():
    # 10 frames at rest, 30 pushed at 0.2 deg and 1 mm a frame, 10 at rest; frame 45 dropped
    rng = np.random.default_rng(0)
    true_yaw = np.concatenate([np.zeros(10), 0.2 * np.arange(1, 31), np.full(10, 6.0)])
    true_x = np.concatenate([np.zeros(10), 0.001 * np.arange(1, 31), np.full(10, 0.03)])
    noise = np.zeros(50)
    # the chained steps' error zigzags from frame to frame (the duck's: steps of 0.4-3.6 deg
    # where it turned 0.1-0.2 deg)
    noise[10:40] = 2.0 * (-1.0) ** np.arange(30) + rng.normal(0, 0.3, 30)
    track = np.stack([_pose(y + e, x) for y, e, x in zip(true_yaw, noise, true_x)])
    kept = [t for t in range(50) if t != 45]
    out = smooth_motion_frames(track, kept, half_window=2, min_rest_frames=5)

    def yaw_errors(tr):
        return np.array([np.degrees(rotation_angle(tr[t, :3, :3].T @ _pose(true_yaw[t], 0)[:3, :3]))
                         for t in range(10, 40)])

    before, after = yaw_errors(track), yaw_errors(out)
    assert after.mean() < 0.5 * before.mean()
    assert after.max() < before.max()
    for t in list(range(10)) + list(range(40, 50)):  # rests and the dropped frame: untouched
        assert np.array_equal(out[t], track[t]), t
    # translation: a polynomial fit of a linear motion is the motion (the ends lean on the rests)
    assert np.abs(out[12:38, 0, 3] - true_x[12:38]).max() < 1e-9
    assert np.array_equal(smooth_motion_frames(track, kept, 0, 5), track)


def test_a_quadratic_fit_follows_a_pushs_acceleration_where_the_mean_lags():
    # at rest, then accelerating at 0.05 deg / frame^2 for 20 frames, then at rest again
    yaw = np.concatenate([np.zeros(10), 0.05 * np.arange(1, 21) ** 2, np.full(10, 20.0)])
    track = np.stack([_pose(y, 0.0) for y in yaw])
    kept = list(range(40))

    def worst_error(tr, frames):
        return max(np.degrees(rotation_angle(tr[t, :3, :3].T @ track[t, :3, :3])) for t in frames)

    inner = range(12, 28)  # windows inside the accelerating stretch
    assert worst_error(smooth_motion_frames(track, kept, 2, 5, order=2), inner) < 1e-3
    assert worst_error(smooth_motion_frames(track, kept, 2, 5, order=1), inner) > 0.05

