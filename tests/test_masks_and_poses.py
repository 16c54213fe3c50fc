"""Frame selection, mask splitting, pose metrics: unit tests on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest

from stages.perception.frame_selection import select_frames
from stages.geometry.transforms import make_transform, rotation_about_z
from stages.perception.motion_masks import clean_mask, moving_mask, poke_windows
from stages.evaluation.pose_metrics import accumulated_iou, relative_pose_errors
from stages.geometry.registration import icp, kabsch, one_openmp_thread, ransac_rigid


def test_frame_selection_keeps_moving_frames_and_says_why_others_go():
    kept, dropped = select_frames([0, 500, 800, 20, 0, 300], 150)
    assert kept == [0, 2, 3, 6]
    assert [d["frame"] for d in dropped] == [1, 4, 5]
    assert "20 moving pixels" in dropped[1]["reason"]


def test_poke_windows_pair_start_and_end_events():
    events = [
        {"phase": "start", "proposal": 2, "stamp_ns": 10}, {"phase": "end", "proposal": 2, "stamp_ns": 20},
        {"phase": "skipped", "proposal": 1, "stamp_ns": 25},
        {"phase": "start", "proposal": 0, "stamp_ns": 30}, {"phase": "end", "proposal": 0, "stamp_ns": 45},
    ]
    assert poke_windows(events) == [(2, 10, 20), (0, 30, 45)]
    from stages.perception.motion_masks import poked_proposal

    windows = poke_windows(events)
    assert [poked_proposal(windows, t) for t in (5, 10, 20, 25, 31, 45, 50)] == [None, 2, 2, None, 0, 0, None]


def test_moving_mask_splits_two_moving_blobs():
    import cv2

    flow = np.zeros((60, 80, 2), dtype=np.float32)
    flow[10:20, 10:20] = (3.0, 0.0)  # blob A moves right
    flow[40:50, 50:65] = (0.0, -2.0)  # blob B moves up
    m = clean_mask(moving_mask(flow, None, 1.0), 1)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8))
    assert count == 3
    assert sorted(stats[1:, cv2.CC_STAT_AREA]) == [100, 150]
    # a blob seen moving into a frame is marked where it arrives
    arrived = moving_mask(None, flow, 1.0)
    assert arrived[15, 22] and not arrived[15, 10]


def test_kabsch_and_ransac_recover_a_motion_with_outliers():
    rng = np.random.default_rng(0)
    T = make_transform(rotation_about_z(0.3), [0.05, -0.02, 0.01])
    src = rng.uniform(-0.05, 0.05, (200, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(kabsch(src, dst), T, atol=1e-9)
    dst_noisy = dst + rng.normal(0, 0.0005, dst.shape)
    dst_noisy[:40] += rng.uniform(-0.1, 0.1, (40, 3))  # 20% outliers
    est, inl = ransac_rigid(src, dst_noisy, 0.004, rng=np.random.default_rng(1))
    assert inl[40:].mean() > 0.95 and inl[:40].mean() < 0.2
    assert np.allclose(est, T, atol=2e-3)


def test_icp_recovers_a_known_motion():
    import trimesh

    mesh = trimesh.creation.box(extents=[0.1, 0.06, 0.04])
    pts = trimesh.sample.sample_surface(mesh, 3000, seed=0)[0]
    T = make_transform(rotation_about_z(0.08), [0.006, -0.004, 0.0])
    moved = pts @ T[:3, :3].T + T[:3, 3]
    est, fitness, rmse = icp(pts, moved, np.eye(4), 0.02, point_to_plane=True)
    assert fitness > 0.95 and rmse < 1e-3
    assert np.allclose(est, T, atol=2e-3)


def test_relative_pose_errors_ignore_where_each_side_puts_its_origin():
    gt = [make_transform(rotation_about_z(a), [0.5 + a * 0.1, 0.0, 0.03]) for a in np.linspace(0, 1, 5)]
    offset = make_transform(None, [0.02, 0.01, 0.0])  # the estimate's origin sits elsewhere on the object
    est = [T @ offset for T in gt]
    rot, trans = relative_pose_errors(est, gt)
    assert np.allclose(rot, 0, atol=1e-6) and np.allclose(trans, 0, atol=1e-6)
    bad = [T @ make_transform(rotation_about_z(np.radians(5)), None) if i == 2 else T for i, T in enumerate(est)]
    rot, trans = relative_pose_errors(bad, gt)
    assert rot[2] == pytest.approx(5.0, abs=1e-6) and rot[[0, 1, 3, 4]].max() < 1e-6


def test_pose_errors_in_view_are_summarised_over_the_frames_that_show_the_object():
    from stages.evaluation.plots import out_of_view_spans
    from stages.evaluation.pose_errors import in_view_frames, pose_error_summary

    # an object seen whole, then pushed out of the image: 1000 px, then 300, 40, 0
    view = in_view_frames([900, 1000, 700, 300, 40, 0], 0.5)
    assert view.tolist() == [True, True, True, False, False, False]
    assert not in_view_frames([0, 0], 0.5).any()
    rot = np.array([0.5, 1.0, 1.5, 4.0, 6.0, 8.0])
    trans = np.array([0.1, 0.2, 0.3, 1.0, 1.5, 2.0])
    s = pose_error_summary(rot, trans, view)
    assert s["rot_mean_deg"] == pytest.approx(rot.mean(), abs=1e-3) and s["trans_max_cm"] == 2.0
    assert s["rot_mean_deg_in_view"] == pytest.approx(1.0) and s["rot_max_deg_in_view"] == 1.5
    assert s["trans_mean_cm_in_view"] == pytest.approx(0.2) and s["trans_max_cm_in_view"] == 0.3
    assert s["in_view_frames"] == 3
    never = pose_error_summary(rot, trans, np.zeros(6, bool))
    assert never["trans_mean_cm_in_view"] is None and never["in_view_frames"] == 0
    assert "in_view_frames" not in pose_error_summary(rot, trans)
    # the plot shades each run of out-of-view kept frames as one span
    assert out_of_view_spans([0, 1, 2, 5, 6, 9], [True, False, False, True, False, False]) == [(0.5, 2.5), (5.5, 9.5)]
    assert out_of_view_spans([0, 1], [True, True]) == []


def test_pose_errors_are_split_into_the_frames_the_object_moves_in_and_the_rest():
    from stages.evaluation.pose_errors import moving_frames, pose_error_summary

    # at rest, a push turning it 2 deg a frame over frames 3-5, at rest again; a 0.01 deg
    # wobble at frame 8 is no motion
    turns = [0, 0, 0, 2, 4, 6, 6, 6, 6.01, 6]
    T = [make_transform(rotation_about_z(np.radians(a)), [0.6, 0.0, 0.05]) for a in turns]
    moving = moving_frames(T, 0.05, 1e-4)
    assert moving.tolist() == [False, False, True, True, True, True, False, False, False, False]
    # a slide without a turn moves it too
    slid = [make_transform(None, [0.6 + (0.001 if i >= 5 else 0.0), 0.0, 0.05]) for i in range(8)]
    assert moving_frames(slid, 0.05, 1e-4).tolist() == [False] * 4 + [True, True] + [False] * 2
    rot = np.array([0.0, 0.0, 1.0, 3.0, 5.0, 1.0, 0.2, 0.2, 0.2, 0.2])
    trans = np.full(10, 0.1)
    s = pose_error_summary(rot, trans, moving=moving)
    assert s["moving_frames"] == 4
    assert s["rot_mean_deg_moving"] == pytest.approx(2.5) and s["rot_max_deg_moving"] == 5.0
    assert s["rot_mean_deg_rest"] == pytest.approx(0.8 / 6, abs=1e-3) and s["trans_mean_cm_rest"] == pytest.approx(0.1)
    still = pose_error_summary(rot, trans, moving=np.zeros(10, bool))
    assert still["rot_mean_deg_moving"] is None and still["moving_frames"] == 0
    assert "moving_frames" not in pose_error_summary(rot, trans)


def test_accumulated_iou():
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:5] = True
    b[2:7] = True
    assert accumulated_iou([(a, b), (a, a)]) == pytest.approx((30 + 50) / (70 + 50))


def _sphere_depth(camera, centre, radius):
    """Depth image (H, W) metres of a sphere seen by ``camera`` (camera frame), NaN off it."""
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    d = camera.backproject_pixels(np.stack([u.ravel(), v.ravel()], 1), np.ones(u.size))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = d @ centre
    disc = b ** 2 - (centre @ centre - radius ** 2)
    with np.errstate(invalid="ignore"):
        s = b - np.sqrt(disc)
    z = np.where(disc > 0, s * d[:, 2], np.nan)
    return z.reshape(u.shape)


def test_visible_in_depth_keeps_the_front_of_a_sphere_and_drops_what_is_hidden():
    from stages.geometry.camera import PinholeCamera
    from stages.geometry.registration import visible_in_depth

    cam = PinholeCamera.from_fov(160, 120, 150.0)
    centre, radius = np.array([0.0, 0.0, 0.5]), 0.05
    depth = _sphere_depth(cam, centre, radius)
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(4000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = centre + radius * normals
    facing = -(normals * points).sum(1) / np.linalg.norm(points, axis=1)  # cos(normal, towards camera)
    seen = visible_in_depth(cam, points, depth, 0.005)
    assert seen[facing > 0.5].all()  # the front, away from the silhouette (pixels are 3 mm wide)
    assert not seen[facing < -0.1].any()  # the back is 1-10 cm behind the front
    # a plate in front of the left half (a pusher) hides the sphere there; no depth hides too
    occluded = depth.copy()
    occluded[:, :80] = 0.3
    occluded[:10] = np.nan
    seen_occ = visible_in_depth(cam, points, occluded, 0.005)
    uv = cam.project(points)
    assert not seen_occ[uv[:, 0] < 79.5].any()
    assert seen_occ[(uv[:, 0] > 80.5) & (uv[:, 1] > 10.5) & (facing > 0.5)].all()
    # outside the image or behind the camera: not seen
    assert not visible_in_depth(cam, np.array([[1.0, 0.0, 0.5], [0.0, 0.0, -0.5]]), depth, 0.005).any()


def test_object_components_keep_the_object_where_it_was_not_the_largest_flow_elsewhere():
    from stages.perception.motion_masks import object_components

    moving = np.zeros((100, 160), bool)
    moving[40:60, 10:30] = True  # the object, sliding out of the image on the left
    moving[20:70, 100:150] = True  # something larger far away, moving at the arm's edge
    last = np.zeros_like(moving)
    last[40:60, 14:34] = True  # where the object was in the previous frame
    ours = object_components(moving, last, min_component_px=20, max_jump_px=40)
    assert ours[50, 20] and not ours[:, 90:].any()
    # the object has left: nothing near its last mask moves, so it gets no mask at all
    gone = moving.copy()
    gone[:, :40] = False
    assert not object_components(gone, last, 20, 40).any()
    # with no last mask (its first poke), or the rule off, the largest component is the object
    assert object_components(gone, None, 20, 40)[40, 120]
    both = object_components(moving, last, 20, 0)
    assert both[50, 20] and both[40, 120]
    # components under min_component_px are dropped
    assert not object_components(moving, None, 3000, 40).any()


def test_an_objects_first_mask_must_lie_near_its_proposal():
    from stages.geometry.camera import PinholeCamera, look_at
    from stages.perception.motion_masks import object_components, proposal_pixels

    # a camera 1 m above the table looking down at the origin, 160 x 100 px, f = 100 px: a
    # proposal's points on a 10 cm square around (0.2, 0) land in a 10 x 10 px patch
    camera = PinholeCamera.from_fov(160, 100, 100.0)
    T_world_cam = look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3), up=np.array([1.0, 0.0, 0.0]))
    g = np.linspace(-0.05, 0.05, 21)
    pts = np.stack(np.meshgrid(0.2 + g, g), -1).reshape(-1, 2)
    seed = proposal_pixels(np.c_[pts, np.zeros(len(pts))], camera, T_world_cam, 1)
    rows, cols = np.nonzero(seed)
    T = np.linalg.inv(T_world_cam)
    uv = camera.project(np.c_[pts, np.zeros(len(pts))] @ T[:3, :3].T + T[:3, 3])
    assert seed.sum() == pytest.approx(11 * 11, abs=12)
    assert abs(rows.mean() - uv[:, 1].mean()) < 1 and abs(cols.mean() - uv[:, 0].mean()) < 1
    # the poke's first frames: flow at the arm's edge on another object, larger than the
    # object's own first movement, is not taken as the object's first mask
    moving = np.zeros((100, 160), bool)
    r, c = int(rows.mean()), int(cols.mean())
    moving[r - 4:r + 4, c - 4:c + 4] = True  # the object starting to move
    moving[5:40, 120:155] = True  # flow elsewhere, far larger
    ours = object_components(moving, seed, 20, 20)
    assert ours[r, c] and not ours[:, 110:].any()
    assert object_components(moving, None, 20, 20)[20, 140]  # without the seed the far flow wins


def test_a_mask_far_below_its_objects_median_area_is_dropped_as_a_sliver(tmp_path):
    import imageio.v3 as iio

    from stages.perception.motion_masks import drop_small_masks

    # object 1 (label 2): 400 px in four frames, a 30 px sliver in the fifth; object 0
    # (label 1): 100 px everywhere, small but its own usual size
    for t in range(5):
        lab = np.zeros((60, 80), np.uint8)
        lab[:10, :10] = 1
        if t < 4:
            lab[20:40, 20:40] = 2
        else:
            lab[20:23, 20:30] = 2
        iio.imwrite(tmp_path / f"{t:06d}.png", lab)
    assert drop_small_masks(tmp_path, list(range(5)), 0.0) == {}
    assert (iio.imread(tmp_path / "000004.png") == 2).sum() == 30
    assert drop_small_masks(tmp_path, list(range(5)), 0.25) == {1: [4]}
    last = iio.imread(tmp_path / "000004.png")
    assert (last == 2).sum() == 0 and (last == 1).sum() == 100
    assert (iio.imread(tmp_path / "000003.png") == 2).sum() == 400


def test_icp_under_one_openmp_thread_repeats_to_the_bit():
    """open3d's ICP sums over threads in whatever order they finish (on 2 cores, 6 runs of
    this case gave 3 different transforms): under ``one_openmp_thread`` every run gives the
    same bytes, and the thread limit is lifted afterwards."""
    from threadpoolctl import threadpool_info

    rng = np.random.default_rng(0)
    src = rng.normal(size=(40000, 3)) * [0.05, 0.03, 0.02]
    T = make_transform(rotation_about_z(0.05), [0.004, -0.002, 0.003])
    tgt = src @ T[:3, :3].T + T[:3, 3] + rng.normal(size=src.shape) * 0.0005
    before = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "openmp"}
    with one_openmp_thread():
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "openmp")
        runs = [icp(src, tgt, np.eye(4), 0.01)[0] for _ in range(6)]
    assert len({r.tobytes() for r in runs}) == 1
    assert np.abs(runs[0] - T).max() < 1e-3
    after = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "openmp"}
    assert all(after[k] == n for k, n in before.items() if k in after)


def test_an_object_moving_while_another_is_poked_gets_its_own_mask():
    from stages.perception.motion_masks import bystander_components

    last = np.zeros((100, 160), bool)
    last[30:60, 100:130] = True  # the resting object's mask when it last moved (900 px)
    # it tips over: flow covers its upper half and the strip it swings into
    tipping = np.zeros_like(last)
    tipping[25:45, 98:132] = True
    moved = bystander_components(tipping, last, min_component_px=20, min_share=0.2)
    assert moved[26, 99] and moved[40, 115] and moved.sum() == tipping.sum()
    # flow elsewhere in the image (the poked object) is not part of it
    with_poked = tipping.copy()
    with_poked[60:90, 10:50] = True
    assert not bystander_components(with_poked, last, 20, 0.2)[:, :60].any()
    # a band of flow bled from a neighbour along one edge (2 px of 30) is not motion
    band = np.zeros_like(last)
    band[30:60, 98:102] = True
    assert (band & last).sum() / last.sum() < 0.2
    assert not bystander_components(band, last, 20, 0.2).any()
    # nor are specks under min_component_px, however much of a small mask they cover
    small = np.zeros_like(last)
    small[10:13, 10:13] = True
    assert not bystander_components(small, small, 20, 0.2).any()
    # an object with no mask yet cannot be a bystander
    assert not bystander_components(tipping, np.zeros_like(last), 20, 0.2).any()


def test_pruned_proposals_are_read_from_the_poke_events():
    from stages.perception.motion_masks import pruned_proposals

    events = [{"proposal": 0, "phase": "start"}, {"proposal": 0, "phase": "end"},
              {"proposal": 1, "phase": "start"}, {"proposal": 1, "phase": "end"}, {"proposal": 1, "phase": "pruned"},
              {"proposal": 2, "phase": "skipped"}]
    assert pruned_proposals(events) == {1}


def test_a_pruned_proposal_gets_no_mask_of_its_own_motion():
    from stages.perception.motion_masks import labels_own_motion, poke_windows, poked_proposal, pruned_proposals

    events = [{"proposal": 1, "phase": "start", "stamp_ns": 10}, {"proposal": 1, "phase": "end", "stamp_ns": 20},
              {"proposal": 1, "phase": "pruned", "stamp_ns": 21},
              {"proposal": 2, "phase": "start", "stamp_ns": 30}, {"proposal": 2, "phase": "end", "stamp_ns": 40}]
    windows, immovable = poke_windows(events), pruned_proposals(events)
    own = [labels_own_motion(poked_proposal(windows, t), immovable) for t in (5, 15, 25, 35)]
    assert own == [False, False, False, True]


def test_a_tipped_object_is_registered_to_its_depth_from_a_coarse_radius_down():
    import trimesh

    from stages.tracking.initial_tracks import register_to_depth

    # a teddy-sized, uneven shape (two boxes) that has tipped 10 deg about a bottom edge since
    # its model was placed: the points at its tips moved about 1.5 cm
    parts = [trimesh.creation.box(extents=[0.06, 0.05, 0.08]),
             trimesh.creation.box(extents=[0.04, 0.04, 0.04], transform=make_transform(None, [0.0, 0.0, 0.06]))]
    model = trimesh.sample.sample_surface(trimesh.util.concatenate(parts), 4000, seed=1)[0]
    pivot = np.array([0.03, 0.0, -0.04])
    c, s = np.cos(0.175), np.sin(0.175)
    R = make_transform(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), None)[:3, :3]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, pivot - R @ pivot
    seen = model[model[:, 0] > -0.01]  # the camera sees one side
    target = seen @ T[:3, :3].T + T[:3, 3]
    C, fitness = register_to_depth(model, target, 0.02)
    err = np.degrees(np.arccos(np.clip((np.trace(C[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
    assert fitness > 0.6 and err < 1.0, (fitness, err)  # fitness: the model share the camera sees
    assert np.linalg.norm(C[:3, 3] - T[:3, 3]) < 0.001
    # nothing to register against: no correction
    C0, f0 = register_to_depth(model, np.zeros((0, 3)), 0.02)
    assert f0 == 0.0 and np.array_equal(C0, np.eye(4))
