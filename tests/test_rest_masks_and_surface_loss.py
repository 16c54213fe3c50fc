"""Training labels for objects at rest (warped, box-checked), the anchor-frame labels, the
scene-order relabelling and the surface loss's pull on a frame's pose."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.neural.fields import BackgroundField, ObjectSDF
from stages.neural.labels import MaskGeometry, above_support_regions, anchor_labels, relabel, rest_frame_labels
from stages.neural.losses import surface_loss
from stages.neural.params import BackgroundFieldParams, ObjectFieldParams
from stages.neural.scene import DecomposedScene


def _pushed_block_frames():
    """Camera at the origin looking along +z (fx = fy = 10 px/m at z = 1: 1 px = 0.1 m), a table
    at z = 2 and a 4 x 4 px block at z = 1 pushed 3 px (0.3 m) along x between frames 0 and 1,
    then at rest in frame 2."""
    H, W = 20, 30
    depth = np.full((3, H, W), 2.0, np.float32)
    depth[0, 5:9, 5:9] = 1.0
    depth[1:, 5:9, 8:12] = 1.0
    labels = np.zeros((3, H, W), np.uint8)
    labels[0, 5:9, 5:9] = 1  # full mask while it starts to move
    labels[0, 15, 20] = 1  # a stray flow pixel on the table, far from the block
    labels[1, 5, 8:10] = 1  # the mask shrinks as the push slows down
    T = np.repeat(np.eye(4)[None], 3, 0)
    T[0, :3, 3] = [0.65, 0.65, 1.0]
    T[1:, :3, 3] = [0.95, 0.65, 1.0]
    K = np.diag([10.0, 10.0, 1.0])
    geometry = MaskGeometry(K, np.eye(4), {1: T}, {1: ([-0.25, -0.25, -0.1], [0.25, 0.25, 0.1])})
    return labels, np.zeros((3, H, W), bool), depth, geometry


def test_warped_rest_labels_drop_stray_pixels_and_follow_the_object():
    labels, robot, depth, geometry = _pushed_block_frames()
    out = rest_frame_labels(labels, robot, depth, 0.02, geometry, window=8)
    assert out[0, 15, 20] == 0  # outside the block's box in its own frame: dropped
    assert (out[0, 5:9, 5:9] == 1).all()
    expected = np.zeros_like(out[2], bool)
    expected[5:9, 8:12] = True  # frame 0's full mask carried 3 px by the poses, not frame 1's two pixels
    assert np.array_equal(out[2] == 1, expected)
    assert np.array_equal(out[1], labels[1])  # a masked frame keeps its own mask
    # the copy rule (no geometry) takes the nearest mask as it is: two pixels
    plain = rest_frame_labels(labels, robot, depth, 0.02)
    assert int((plain[2] == 1).sum()) == 2


def test_warped_rest_labels_leave_out_the_robot_and_disagreeing_depth():
    labels, robot, depth, geometry = _pushed_block_frames()
    robot[2, 5, 8] = True  # the arm over one pixel of the resting block
    depth[2, 8, 11] = 1.5  # something else in front of another
    out = rest_frame_labels(labels, robot, depth, 0.02, geometry)
    assert out[2, 5, 8] == 0 and out[2, 8, 11] == 0
    assert int((out[2] == 1).sum()) == 14


def test_rest_labels_before_the_first_motion_copy_the_first_mask():
    # the block rests in frames 0-1, moves in frames 2-3 (its mask follows it), rests in 4
    H, W = 10, 20
    depth = np.full((5, H, W), 2.0, np.float32)
    labels = np.zeros((5, H, W), np.uint8)
    for f, x0 in ((0, 2), (1, 2), (2, 3), (3, 8), (4, 8)):
        depth[f, 3:7, x0:x0 + 4] = 1.0
    labels[2, 3:7, 3:7] = 1
    labels[3, 3:7, 8:12] = 1
    out = rest_frame_labels(labels, np.zeros((5, H, W), bool), depth, 0.02)
    # frame 2's mask (1 px from where the block rests; its column 6 shows the table there), not
    # frame 3's, 6 px away, which would leave nothing that agrees with the depth
    expected = np.zeros((H, W), bool)
    expected[3:7, 3:6] = True
    assert np.array_equal(out[0] == 1, expected) and np.array_equal(out[1] == 1, expected)
    assert np.array_equal(out[4] == 1, labels[3] == 1)


def test_above_support_regions_are_the_pixels_above_the_table_band():
    # camera at the origin looking down -z at a table z = -1 (normal +z, offset 1)
    dirs = np.zeros((2, 3, 3))
    dirs[..., 2] = -1.0
    depth = np.array([[[1.0, 0.995, 0.9], [0.5, 0.0, 1.2]]], np.float32)  # heights 0, 5 mm, 10 cm, 50 cm
    out = above_support_regions(depth, dirs, np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0, 0.006, 0.35)
    assert out.tolist() == [[[False, False, True], [False, False, False]]]


def test_rest_labels_are_completed_with_the_object_region_the_pusher_hid():
    # frame 0: the block moves with the pusher over its right half (the flow mask is its left
    # half); frame 1: at rest, the pusher gone, another object touching its top edge
    H, W = 12, 16
    depth = np.full((2, H, W), 2.0, np.float32)
    depth[:, 3:7, 3:9] = 1.0
    depth[1, 1:3, 3:9] = 1.0  # the other object, labelled 2 at rest
    labels = np.zeros((2, H, W), np.uint8)
    labels[0, 3:7, 3:6] = 1
    labels[1, 1:3, 3:9] = 2
    labels[0, 1:3, 3:9] = 2
    robot = np.zeros((2, H, W), bool)
    robot[0, 3:7, 6:9] = True
    robot[1, 10:, 14:] = True  # the arm far away, in a corner
    regions = depth < 1.5
    out = rest_frame_labels(labels, robot, depth, 0.02, regions=regions, completion_overlap=0.1, robot_margin_px=1)
    expected = np.zeros((H, W), bool)
    expected[3:7, 3:9] = True
    assert np.array_equal(out[1] == 1, expected)  # the whole block, not the other object's pixels
    assert (out[1, 1:3, 3:9] == 2).all()
    plain = rest_frame_labels(labels, robot, depth, 0.02)
    assert int((plain[1] == 1).sum()) == 12  # without regions: the half the flow saw


def test_rest_labels_of_two_touching_objects_split_their_region_by_nearness():
    # two blocks side by side at rest form one above-table region; each carried mask holds
    # only its block's outer half, so both take the region and share the unlabelled middle
    H, W = 8, 20
    depth = np.full((2, H, W), 2.0, np.float32)
    depth[:, 2:6, 2:18] = 1.0  # block 1: columns 2-9, block 2: columns 10-17
    labels = np.zeros((2, H, W), np.uint8)
    labels[0, 2:6, 2:6] = 1
    labels[0, 2:6, 14:18] = 2
    out = rest_frame_labels(labels, np.zeros((2, H, W), bool), depth, 0.02, regions=depth < 1.5,
                            completion_overlap=0.1)
    assert (out[1, 2:6, 2:10] == 1).all() and (out[1, 2:6, 10:18] == 2).all()
    assert (out[1][depth[1] > 1.5] == 0).all()


def test_anchor_labels_keep_only_frames_at_frame_0s_pose_and_relabel_follows_the_scene_order():
    labels = torch.zeros(4, 2, 2, dtype=torch.uint8)
    labels[:, 0, 0] = 1
    labels[:, 1, 1] = 4
    twist_index = torch.tensor([[0, 0, 2, 3], [0, 1, 1, 1]])
    out = anchor_labels(labels, twist_index)
    assert out[:, 0, 0].tolist() == [1, 1, 0, 0]
    assert out[:, 1, 1].tolist() == [4, 4, 4, 4]  # label 4 is not scene object 1's (label 2)
    ids = relabel(labels, [0, 3])  # object ids 0 and 3 -> scene objects 1 and 2
    assert ids[:, 0, 0].tolist() == [1] * 4 and ids[:, 1, 1].tolist() == [2] * 4
    assert relabel(labels, [3])[:, 0, 0].tolist() == [0] * 4


def _sphere_scene(shift_m: float):
    obj = ObjectSDF([-0.1] * 3, [0.1] * 3, ObjectFieldParams())  # starts as a sphere of radius 0.05
    bg = BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())
    T = torch.eye(4).repeat(1, 2, 1, 1)
    T[0, 1, 0, 3] = shift_m  # frame 1's initial pose is off by shift_m along x
    return DecomposedScene(bg, [obj], T)


def _sphere_batch(n: int = 400):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2])  # the half facing a camera at z = -1
    p = torch.tensor(0.05 * d / np.linalg.norm(d, axis=1, keepdims=True), dtype=torch.float32)
    origin = torch.tensor([0.0, 0.0, -1.0])
    z = p[:, 2] - origin[2]
    return {"origins": origin.expand(n, 3), "dirs": (p - origin) / z[:, None], "depth": z,
            "labels": torch.ones(n, dtype=torch.uint8), "frames": torch.ones(n, dtype=torch.long)}


def _loss(scene, batch, truncation_m):
    with torch.no_grad():
        return float(surface_loss(scene, batch, truncation_m))


def test_surface_loss_is_zero_on_the_surface_truncated_far_off_and_pulls_the_pose_back():
    batch = _sphere_batch()
    assert _loss(_sphere_scene(0.0), batch, 0.01) == pytest.approx(0.0, abs=1e-5)
    off = _loss(_sphere_scene(0.005), batch, 0.01)
    assert 0.001 < off < 0.005  # 5 mm along x: the mean |distance| over the half sphere
    assert _loss(_sphere_scene(0.04), batch, 0.01) <= 0.01 + 1e-6
    other = dict(batch, labels=torch.full_like(batch["labels"], 2))  # another object's rays
    assert _loss(_sphere_scene(0.005), other, 0.01) == 0.0
    scene = _sphere_scene(0.005)
    opt = torch.optim.Adam([scene.pose_twists], lr=1e-3)
    for _ in range(60):
        opt.zero_grad()
        surface_loss(scene, batch, 0.01).backward()
        opt.step()
    x_shift = float(scene.object_poses(torch.tensor([1]))[0, 0, 0, 3].detach())
    assert abs(x_shift) < 0.001  # the pose moved back onto the measured points
