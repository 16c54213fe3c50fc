"""Unit tests of the reconstruction's training: the sparsity weight and its loss terms, the
support plane's depth, the rest labels, shared pose twists and the row-wise Adam, the rest
prior, the pose gauges and checkpoints, and the schedule's frozen poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stages.neural.data import plane_depth
from stages.neural.fields import BackgroundField, ObjectSDF
from stages.neural.labels import rest_frame_labels
from stages.neural.losses import sparsity_weight
from stages.neural.params import BackgroundFieldParams, ObjectFieldParams
from stages.neural.scene import DecomposedScene


def test_sparsity_weight_is_one_behind_the_farthest_depth_and_decays_in_front():
    z_m = torch.tensor([1.0, 1.0, 1.0, 0.0])
    z = torch.tensor([1.2, 1.0, 0.99, 0.5])
    w = sparsity_weight(z_m, z, 500.0)
    assert w[0] == 1 and w[1] == 1 and w[3] == 1  # behind, on, and never measured
    assert float(w[2]) == pytest.approx(math.exp(-5.0), rel=1e-4)


def test_plane_depth_of_rays_meeting_the_table():
    origin = np.array([0.0, 0.0, 1.0])  # 1 m above the plane z = 0.02
    dirs = np.array([[0.0, 0.0, -1.0], [0.5, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    z = plane_depth(dirs, origin, np.array([0.0, 0.0, 1.0]), -0.02)
    assert z[:2].tolist() == [pytest.approx(0.98), pytest.approx(0.98)]  # depth along the camera axis
    assert z[2] == 0 and z[3] == 0  # parallel, and pointing away


def test_rest_frame_labels_carry_the_last_moving_mask():
    labels = np.zeros((4, 3, 4), np.uint8)
    labels[1, 0, :2] = 1  # object 1 moves in frame 1 only
    labels[0, 2, 3] = 2  # object 2 moves in frame 0 only
    robot = np.zeros((4, 3, 4), bool)
    robot[3, 0, 0] = True  # the arm covers a pixel in frame 3
    depth = np.ones((4, 3, 4), np.float32)
    depth[2, 0, 1] = 1.5  # something else in front in frame 2
    out = rest_frame_labels(labels, robot, depth, 0.02)
    assert out[0, 0].tolist() == [1, 1, 0, 0]  # before its first motion: its first mask
    assert out[2, 0].tolist() == [1, 0, 0, 0]  # the depth disagrees at (0, 1)
    assert out[3, 0].tolist() == [0, 1, 0, 0]  # the robot pixel stays unlabelled
    assert (out[1:, 2, 3] == 2).all() and (out[:, 1] == 0).all()
    assert np.array_equal(out[labels > 0], labels[labels > 0])  # moving frames unchanged


def test_rest_frame_labels_do_not_carry_a_mask_cut_by_the_image_border():
    labels = np.zeros((4, 6, 6), np.uint8)
    labels[0, 2:4, 2:4] = 1  # object 1 moves inside the image
    labels[2, 4:, 2:4] = 1  # ... then rests partly out of view at the bottom edge
    robot = np.zeros((4, 6, 6), bool)
    depth = np.ones((4, 6, 6), np.float32)
    out = rest_frame_labels(labels, robot, depth, 0.02, from_border=False)
    assert (out[1] == labels[0]).all()  # a whole view is carried
    assert not out[3].any()  # the cut one is not
    assert (rest_frame_labels(labels, robot, depth, 0.02)[3] == labels[2]).all()


def test_frames_where_an_object_has_no_mask_share_the_previous_frames_pose():
    from stages.neural.labels import static_twist_index
    from stages.neural.training import RowwiseAdam

    labels = torch.zeros(6, 4, 4, dtype=torch.uint8)
    labels[2, 0, 0] = 1  # object 0 moves in frames 2 and 3
    labels[3, 0, 0] = 1
    labels[4, 1, 1] = 2  # object 1 in frame 4
    idx = static_twist_index(labels, [0, 1])
    assert idx.tolist() == [[0, 0, 2, 3, 3, 3], [0, 0, 0, 0, 4, 4]]
    T = torch.eye(4).repeat(2, 6, 1, 1)
    bg = BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())
    objs = [ObjectSDF([-0.05] * 3, [0.05] * 3, ObjectFieldParams()) for _ in range(2)]
    scene = DecomposedScene(bg, objs, T, idx)
    with torch.no_grad():
        scene.pose_twists[0, 3, 0] = 0.01
        scene.pose_twists[0, 0, 0] = 0.5  # frame 0 is fixed whatever its parameter says
    x = scene.object_poses()[0, :, 0, 3]
    assert x.tolist() == pytest.approx([0, 0, 0, 0.01, 0.01, 0.01])
    # the row-wise Adam moves only the rows that had a gradient
    scene.pose_twists.grad = torch.zeros_like(scene.pose_twists)
    scene.pose_twists.grad[0, 2, 1] = 1.0
    before = scene.pose_twists.detach().clone()
    RowwiseAdam(scene.pose_twists, 1e-3).step(1e-3)
    moved = (scene.pose_twists.detach() != before).any(-1)
    assert moved.nonzero().tolist() == [[0, 2]]
    assert float(before[0, 2, 1] - scene.pose_twists.detach()[0, 2, 1]) == pytest.approx(1e-3, rel=1e-3)


def test_the_rest_prior_pulls_each_rest_twist_towards_frame_0s_and_nothing_else():
    from stages.neural.losses import rest_pose_prior, rest_twists

    idx = torch.tensor([[0, 0, 2, 3, 3, 3, 6, 6], [0, 1, 2, 3, 4, 5, 6, 7]])
    # object 0 rests from frame 3 (twist 3) and from frame 6 (twist 6); object 1 never rests
    assert rest_twists(idx).nonzero().tolist() == [[0, 3], [0, 6]]
    T = torch.eye(4).repeat(2, 8, 1, 1)
    bg = BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())
    objs = [ObjectSDF([-0.05] * 3, [0.05] * 3, ObjectFieldParams()) for _ in range(2)]
    # centred on its mean twist: frame 0's twist is free, and the prior is on the difference
    scene = DecomposedScene(bg, objs, T, idx, torch.tensor([True, False]))
    with torch.no_grad():
        scene.pose_twists[0, 0] = torch.tensor([0.001, 0, 0, 0, 0, 0.002])
        scene.pose_twists[0, 3] = torch.tensor([0.001, 0, 0, 0, 0, 0.002])  # as frame 0: no cost
        scene.pose_twists[0, 6] = torch.tensor([0.002, 0, 0, 0, 0.004, 0.002])  # 1 mm, 4 mrad off
        scene.pose_twists[1, 2] = 0.3  # a moving frame's twist is free
    prior = rest_pose_prior(scene, rotation_weight=2.0, translation_weight=3.0)
    assert float(prior.detach()) == pytest.approx(3.0 * 0.001 ** 2 + 2.0 * 0.004 ** 2, rel=1e-4)
    scene.pose_twists.requires_grad_(True)
    rest_pose_prior(scene, 2.0, 3.0).backward()
    moved = (scene.pose_twists.grad != 0).any(-1)
    assert moved.nonzero().tolist() == [[0, 0], [0, 6]]


def test_sparsity_spares_the_band_just_behind_the_background_surface():
    from dataclasses import replace

    from stages.neural.losses import training_losses
    from stages.neural.params import ReconstructParams
    from stages.neural.scene import build_scene

    p = ReconstructParams(losses=replace(ReconstructParams().losses, surface=0.0))  # the batch has no labels
    scene = build_scene(p, ([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]), [([-0.1] * 3, [0.1] * 3)],
                        torch.eye(4, dtype=torch.float64)[None, None].expand(1, 1, 4, 4).clone())
    # one ray, z_m = 1 m; samples 1 cm and 5 cm behind it, seen through (transmittance 1)
    t = torch.tensor([1.01, 1.05])
    samples = (torch.zeros(2, dtype=torch.long), t, torch.full((2,), 500.0), torch.zeros(2, 3), torch.arange(2),
               torch.full((2,), p.losses.sparsity_sample_spacing_m))
    out = {"rgb": torch.zeros(1, 3), "depth": torch.ones(1), "object_samples": [samples],
           "transmittance": torch.ones(1, 2)}
    batch = {"rgb": torch.zeros(1, 3), "depth": torch.ones(1), "z_max": torch.ones(1), "z_support": torch.ones(1)}
    g = torch.Generator().manual_seed(0)

    def sparsity(band_m):
        q = replace(p, losses=replace(p.losses, sparsity_behind_band_m=band_m))
        return float(training_losses(scene, out, batch, q, "joint", g)["sparsity"])

    per_sample = (1 - math.exp(-500.0 / 2.5)) * 1024
    assert sparsity(0.0) == pytest.approx(2 * per_sample, rel=1e-5)  # the paper's: both count fully
    assert sparsity(0.02) == pytest.approx(per_sample, rel=1e-5)  # only the one beyond the 2 cm band


def test_sparsity_per_unit_length_does_not_depend_on_how_densely_the_ray_is_sampled():
    """The same empty stretch of ray, sampled 4 or 16 times: with sample-interval weighting the
    loss is the same (and that of the paper's spacing); unweighted, it grows with the count."""
    from dataclasses import replace

    from stages.neural.losses import training_losses
    from stages.neural.params import ReconstructParams, SampleCounts
    from stages.neural.scene import DecomposedScene, build_scene

    p = ReconstructParams(losses=replace(ReconstructParams().losses, sparsity_behind_band_m=0.0,
                                         sparsity_visible_only=False, surface=0.0))
    scene = build_scene(p, ([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]), [([-0.1] * 3, [0.1] * 3)],
                        torch.eye(4, dtype=torch.float64)[None, None].expand(1, 1, 4, 4).clone())
    assert isinstance(scene, DecomposedScene)
    o = torch.tensor([[0.0, 0.0, -0.5]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    batch = {"rgb": torch.zeros(1, 3), "depth": torch.zeros(1), "z_max": torch.zeros(1), "z_support": torch.zeros(1)}

    def sparsity(n_samples, spacing_m):
        counts = SampleCounts(background=4, near_depth=0, object=n_samples)
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            out = scene.render(o, d, torch.zeros(1, dtype=torch.long), counts, generator=g, jitter=False)
        ray_i, t, sigma, xo, samp_i, interval = out["object_samples"][0]
        assert float(interval.sum()) == pytest.approx(0.2, abs=0.2 / n_samples + 1e-6)  # the box's 20 cm
        q = replace(p, losses=replace(p.losses, sparsity_sample_spacing_m=spacing_m))
        return float(training_losses(scene, out, batch, q, "joint", g)["sparsity"])

    weighted = [sparsity(n, 0.00625) for n in (16, 64)]
    assert weighted[0] > 0 and weighted[1] == pytest.approx(weighted[0], rel=0.1)
    unweighted = [sparsity(n, 0.0) for n in (16, 64)]
    assert unweighted[1] == pytest.approx(4 * unweighted[0], rel=0.1)


def test_an_object_whose_first_pose_covers_few_frames_is_centred_on_its_mean_twist(tmp_path):
    from types import SimpleNamespace

    from stages.neural.checkpoints import load_scene, save_scene
    from stages.neural.scene import pose_gauges

    # object 0 moves from frame 1 on (its frame-0 twist covers 1 of 5 frames), object 1 from
    # frame 3 on (3 of 5)
    idx = torch.tensor([[0, 1, 2, 3, 4], [0, 0, 0, 3, 4]])
    assert pose_gauges(idx, 0.5).tolist() == [True, False]
    assert pose_gauges(idx, 0.0).tolist() == [False, False]  # the paper's: frame 0 always held
    T = torch.eye(4).repeat(2, 5, 1, 1)
    bg = BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())
    objs = [ObjectSDF([-0.05] * 3, [0.05] * 3, ObjectFieldParams()) for _ in range(2)]
    scene = DecomposedScene(bg, objs, T, idx, pose_gauges(idx, 0.5))
    with torch.no_grad():
        scene.pose_twists[:, :, 0] = torch.tensor([0.5, 0.02, 0.02, 0.03, 0.03])  # x translations
    x = scene.object_poses()[:, :, 0, 3].detach()
    # object 0: every frame's twist counts, less their mean (0.12); the relative motion stays
    assert x[0].tolist() == pytest.approx([0.38, -0.1, -0.1, -0.09, -0.09], abs=1e-6)
    assert float(x[0].mean()) == pytest.approx(0.0, abs=1e-6)
    # object 1: frame 0's twist (shared by frames 1 and 2) held at zero whatever it says
    assert x[1].tolist() == pytest.approx([0.0, 0.0, 0.0, 0.03, 0.03], abs=1e-6)
    # the mean is a constant to the gradient: a loss on frame 3's pose moves frame 3's twist
    # alone, not every frame's by -1/F of it (Adam would then move frames no ray touched)
    scene.object_poses()[0, 3, 0, 3].backward()
    g = scene.pose_twists.grad[0, :, 0]
    assert g[3] != 0.0 and g[[0, 1, 2, 4]].abs().max() == 0.0
    scene.pose_twists.grad = None
    # the gauge is part of the checkpoint: a loaded scene gives the same poses
    p = SimpleNamespace(object_field=ObjectFieldParams(), background_field=BackgroundFieldParams())
    boxes = {0: ([-0.05] * 3, [0.05] * 3), 1: ([-0.05] * 3, [0.05] * 3)}
    save_scene(scene, tmp_path, p, ([-1.0] * 3, [1.0] * 3), boxes, [0, 1], list(range(5)), np.eye(4))
    loaded, _ = load_scene(tmp_path)
    assert torch.allclose(loaded.object_poses(), scene.object_poses().detach())
    # a checkpoint from before per-object gauges (pose_free (F, 1), frame 0 held) still loads
    from safetensors.torch import load_file, save_file

    state = load_file(str(tmp_path / "scene.safetensors"))
    state["pose_free"] = torch.ones(5, 1)
    state["pose_free"][0] = 0.0
    del state["pose_mean_gauge"]
    save_file(state, str(tmp_path / "scene.safetensors"))
    old, _ = load_scene(tmp_path)
    held = old.object_poses()[:, :, 0, 3].flatten().tolist()
    assert held == pytest.approx([0.0, 0.02, 0.02, 0.03, 0.03, 0.0, 0.0, 0.0, 0.03, 0.03], abs=1e-6)


def test_poses_stay_at_their_start_for_the_first_share_of_the_joint_phase():
    """``schedule.freeze_poses_first``: 1.0 holds every twist through the joint phase (the
    fields still learn); 0.0 lets the poses of the frames after the first move."""
    import logging
    from dataclasses import replace

    from tqdm import tqdm

    from stages.neural.data import TrainingData
    from stages.neural.params import ReconstructParams
    from stages.neural.scene import build_scene
    from stages.neural.training import train

    w, h, F_ = 24, 18, 3
    K = np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
    T_wc = np.eye(4)
    T_wc[:3, 3] = [0.0, 0.0, -0.5]  # looking along +z at the object at the origin
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    disc = ((u - w / 2) ** 2 + (v - h / 2) ** 2) < 25
    rgb = torch.zeros(F_, h, w, 3, dtype=torch.uint8)
    rgb[:, torch.from_numpy(disc)] = torch.tensor([200, 40, 40], dtype=torch.uint8)
    depth = torch.from_numpy(np.where(disc, 0.46, 0.8).astype(np.float32)).expand(F_, h, w).clone()
    labels = torch.from_numpy(disc.astype(np.uint8)).expand(F_, h, w).clone()
    zmax = depth[0].clone()
    data = TrainingData(list(range(F_)), rgb, depth, labels, torch.zeros(F_, h, w, dtype=torch.bool), zmax, zmax,
                        torch.as_tensor(dirs, dtype=torch.float32), torch.as_tensor(T_wc[:3, 3], dtype=torch.float32),
                        K, T_wc)
    base = ReconstructParams(rays_per_batch=64, frames_per_batch=0, eikonal_points=32)
    base = replace(base, losses=replace(base.losses, solid_core=0.0))

    def twists_after_joint_phase(freeze_first: float) -> torch.Tensor:
        p = replace(base, schedule=replace(base.schedule, background_iterations=0, object_iterations=0,
                                           joint_iterations=6, freeze_poses_first=freeze_first,
                                           freeze_poses_last=0.0))
        torch.manual_seed(0)
        scene = build_scene(p, ([-1.0] * 3, [1.0] * 3), [([-0.06] * 3, [0.06] * 3)],
                            torch.eye(4).expand(1, F_, 4, 4).clone())
        before = [t.detach().clone() for t in scene.objects[0].parameters()]
        train(scene, data, p, torch.device("cpu"), lambda it, **kw: tqdm(it, disable=True), logging.getLogger("test"))
        learned = any(not torch.equal(a, b) for a, b in zip(before, scene.objects[0].parameters()))
        assert learned  # the fields train either way
        return scene.pose_twists.detach().clone()

    assert twists_after_joint_phase(1.0).abs().max() == 0.0
    moved = twists_after_joint_phase(0.0)
    assert moved[0, 0].abs().max() == 0.0  # frame 0 holds the object frame
    assert moved[0, 1:].abs().max() > 0.0
