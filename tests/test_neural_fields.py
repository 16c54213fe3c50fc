"""Unit tests of the reconstruction's pieces: VolSDF density, compositing, se(3), the sparsity
weight, the ray sampler's rules, the fields' boxes and the object-frame transform."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from stages.neural.scene import DecomposedScene
from stages.geometry.transforms import rotvec_to_matrix
from stages.neural.fields import BackgroundField, ObjectSDF, laplace_cdf, volsdf_density
from stages.neural.samplers import RaySampler
from stages.reconstruct import BackgroundFieldParams, ObjectFieldParams, SampleCounts
from stages.neural.training import plane_depth, rest_frame_labels, sparsity_weight
from stages.neural.se3 import se3_exp, se3_log, so3_exp
from stages.neural.renderers import composite, ray_box_intersection, stratified_samples


def test_volsdf_density_matches_the_papers_closed_form():
    beta = torch.tensor(0.004)
    d = torch.linspace(-0.03, 0.03, 201, dtype=torch.float64)
    b = beta.double()
    expected = torch.where(d < 0, (1 / b) * (1 - 0.5 * torch.exp(d / b)), (1 / (2 * b)) * torch.exp(-d / b))
    assert torch.allclose(volsdf_density(d, b), expected, rtol=1e-10, atol=1e-10)
    assert float(volsdf_density(torch.tensor(0.0), beta)) == pytest.approx(0.5 / 0.004)
    assert float(laplace_cdf(torch.tensor(10.0), beta)) == pytest.approx(1.0)


def _plain_volume_rendering(t, sigma, rgb, norms, last=1e-3):
    """Textbook quadrature, written out with loops."""
    R, S = t.shape
    out_rgb, out_depth = torch.zeros(R, 3), torch.zeros(R)
    for r in range(R):
        T = 1.0
        for i in range(S):
            delta = (t[r, i + 1] - t[r, i] if i + 1 < S else last) * norms[r]
            a = 1 - math.exp(-float(sigma[r, i]) * float(delta))
            out_rgb[r] += T * a * rgb[r, i]
            out_depth[r] += T * a * t[r, i]
            T *= 1 - a
    return out_rgb, out_depth


def test_one_field_alone_is_plain_volume_rendering():
    g = torch.Generator().manual_seed(0)
    t, _ = torch.sort(torch.rand(4, 20, generator=g) * 2 + 0.5, -1)
    sigma = torch.rand(4, 20, generator=g) * 30
    rgb = torch.rand(4, 20, 3, generator=g)
    norms = torch.rand(4, generator=g) + 1
    out = composite(t, norms, sigma[None], rgb[None])
    exp_rgb, exp_depth = _plain_volume_rendering(t, sigma, rgb, norms)
    assert torch.allclose(out["rgb"], exp_rgb, atol=1e-5)
    assert torch.allclose(out["depth"], exp_depth, atol=1e-5)


def test_two_fields_share_the_weights_in_proportion_to_density():
    g = torch.Generator().manual_seed(1)
    t, _ = torch.sort(torch.rand(8, 32, generator=g) + 0.5, -1)
    sig = torch.rand(2, 8, 32, generator=g) * 50
    col = torch.rand(2, 8, 32, 3, generator=g)
    norms = torch.ones(8)
    out = composite(t, norms, sig, col)
    both = composite(t, norms, sig.sum(0, keepdim=True), torch.zeros(1, 8, 32, 3))
    # the summed density gives the same total weights; the fields' opacities add up to it
    assert torch.allclose(out["weights"], both["weights"], atol=1e-6)
    assert torch.allclose(out["field_opacity"].sum(0), out["opacity"], atol=1e-6)
    # a field with zero density contributes nothing
    zero = composite(t, norms, torch.stack([sig[0], torch.zeros_like(sig[0])]), col)
    alone = composite(t, norms, sig[:1], col[:1])
    assert torch.allclose(zero["rgb"], alone["rgb"], atol=1e-6)
    assert float(zero["field_opacity"][1].abs().max()) == 0.0


def test_se3_exp_log_round_trip_and_rotation_agrees_with_numpy():
    g = torch.Generator().manual_seed(2)
    xi = torch.randn(200, 6, generator=g, dtype=torch.float64) * torch.tensor([0.1] * 3 + [0.7] * 3, dtype=torch.float64)
    xi = xi[xi[:, 3:].norm(dim=1) < 3.0]
    assert torch.allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)
    tiny = xi * 1e-6
    assert torch.allclose(se3_log(se3_exp(tiny)), tiny, atol=1e-14)
    R = so3_exp(xi[:5, 3:]).numpy()
    for k in range(5):
        assert np.allclose(R[k], rotvec_to_matrix(xi[k, 3:].numpy()), atol=1e-12)
    T = se3_exp(torch.tensor([[0.1, -0.2, 0.3, 0, 0, 0]], dtype=torch.float64))[0]
    assert torch.allclose(T[:3, 3], torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))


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


def test_grid_lookup_split_over_threads_is_the_single_call():
    from stages.neural.fields import grid_lookup

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        g = torch.randn(1, 2, 5, 6, 7, generator=torch.Generator().manual_seed(0), requires_grad=True)
        u = (torch.rand(1001, 3, generator=torch.Generator().manual_seed(1)) * 2.4 - 1.2).requires_grad_(True)
        ref = F.grid_sample(g, u.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border",
                            align_corners=True).view(2, -1).t()
        out = grid_lookup(g, u)  # 1001 points for 420 values: split in two
        assert out.shape == (1001, 2)
        assert torch.allclose(out, ref, atol=1e-6)
        weights = torch.randn(1001, 2, generator=torch.Generator().manual_seed(2))
        g_ref, u_ref = torch.autograd.grad((ref * weights).sum(), [g, u])
        g_out, u_out = torch.autograd.grad((out * weights).sum(), [g, u])
        assert torch.allclose(g_out, g_ref, atol=1e-5) and torch.allclose(u_out, u_ref, atol=1e-4)
        few = grid_lookup(g, u[:3])  # too few points to split
        assert torch.allclose(few, ref[:3], atol=1e-6)
    finally:
        torch.set_num_threads(threads)


def test_ray_sampler_rules():
    F_, H, W = 3, 20, 30
    labels = np.zeros((F_, H, W), np.uint8)
    labels[0, 5:10, 5:10] = 1
    labels[2, 12:16, 20:25] = 2
    robot = np.zeros((F_, H, W), bool)
    robot[:, 0:4, :] = True
    robot[0, 5:7, 5:10] = True  # the arm over part of the object
    s = RaySampler(labels, robot, 0.5, seed=0)
    ever = (labels > 0).any(0)
    for mode in ("background", "objects", "foreground", "uniform"):
        f, v, u = s.unravel(s.draw(mode, 4000))
        assert not robot[f, v, u].any(), mode
        if mode == "background":
            assert not ever[v, u].any()
        if mode == "objects":
            assert (labels[f, v, u] > 0).all()
        if mode == "foreground":
            inside = (labels[f, v, u] > 0).mean()
            share = (labels > 0).sum() / robot.size
            assert 0.45 < inside < 0.5 + share + 0.05
    with pytest.raises(ValueError, match="unknown sampling mode"):
        s.draw("everywhere", 10)
    with pytest.raises(ValueError, match="empty"):
        RaySampler(np.zeros_like(labels), robot).draw("objects", 10)


def test_ray_box_intersection_and_stratified_samples():
    o = torch.tensor([[0.0, 0.0, -1.0], [0.0, 2.0, -1.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    tn, tf, hit = ray_box_intersection(o, d, torch.tensor([-0.5, -0.5, -0.5]), torch.tensor([0.5, 0.5, 0.5]))
    assert hit.tolist() == [True, False]
    assert float(tn[0]) == pytest.approx(0.5) and float(tf[0]) == pytest.approx(1.5)
    t = stratified_samples(tn[:1], tf[:1], 10, torch.Generator().manual_seed(0))
    assert (t >= 0.5).all() and (t <= 1.5).all() and (t.diff(dim=-1) > 0).all()


def test_object_field_starts_as_a_sphere_and_objects_move_with_their_poses():
    p = ObjectFieldParams()
    obj = ObjectSDF([-0.05] * 3, [0.05] * 3, p)
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    d = obj.sdf(pts).detach()
    assert float(d[0]) == pytest.approx(-0.025, abs=1e-4)  # radius: half of the half-side
    assert float(d[1]) == pytest.approx(0.025, abs=1e-4)
    g = obj.sdf_gradient(torch.tensor([[0.02, 0.0, 0.0]]), 1e-3)
    assert float(g.detach().norm()) == pytest.approx(1.0, abs=1e-2)
    # the sphere prior's Laplacian (the curvature loss's): 2 / rho at distance rho from its centre
    rho = torch.tensor([[0.02, 0.0, 0.0], [0.0, 0.035, 0.0], [0.01, 0.01, 0.01]])
    g2, lap = obj.sdf_gradient_and_laplacian(rho, 1e-3)
    assert torch.allclose(g2, obj.sdf_gradient(rho, 1e-3))
    assert lap.detach().numpy() == pytest.approx((2 / rho.norm(dim=-1)).numpy(), rel=0.02)
    bg = BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())
    # one frame: the object pushed 0.3 m along x; a ray along x through it sees its surface there
    T = torch.eye(4).repeat(1, 2, 1, 1)
    T[0, 1, 0, 3] = 0.3
    scene = DecomposedScene(bg, [obj], T)
    counts = SampleCounts(background=0, near_depth=0, object=256)
    o = torch.tensor([[-0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    dirs = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with torch.no_grad():
        scene.objects[0].log_beta.fill_(math.log(0.001))
        out = scene.render(o, dirs, torch.tensor([0, 1]), counts, jitter=False, with_background=False)
    depth = out["depth"] / out["opacity"]
    assert out["opacity"].min() > 0.99
    assert float(depth[0]) == pytest.approx(0.5 - 0.025, abs=0.003)
    assert float(depth[1]) == pytest.approx(0.8 - 0.025, abs=0.003)


def _two_objects_and_background():
    """Two sphere-initialised object SDFs (10 and 8 cm boxes) and a background field, seeded."""
    torch.manual_seed(0)
    p = ObjectFieldParams()
    objects = [ObjectSDF([-0.05] * 3, [0.05] * 3, p), ObjectSDF([-0.04] * 3, [0.04] * 3, p)]
    return objects, BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())


@pytest.mark.parametrize("occupancy", [False, True])
def test_rendering_without_colour_gives_the_same_opacities_and_depth(occupancy):
    """The masks' render path (no radiance evaluated) against the full one: two objects, one
    pushed, and the background, rays crossing both, with and without occupancy skipping."""
    objects, bg = _two_objects_and_background()
    T = torch.eye(4).repeat(2, 2, 1, 1)
    T[1, :, 0, 3], T[1, :, 1, 3] = 0.2, -0.06
    T[0, 1, 1, 3] = 0.03
    scene = DecomposedScene(bg, objects, T)
    o = torch.tensor([-0.5, 0.01, 0.0]).expand(64, 3)
    dirs = torch.cat([torch.ones(64, 1), torch.linspace(-0.12, 0.12, 64)[:, None], torch.zeros(64, 1)], 1)
    frames = torch.arange(64) % 2
    counts = SampleCounts(background=8, near_depth=0, object=48)
    with torch.no_grad():
        for obj in objects:
            obj.log_beta.fill_(math.log(0.002))
        if occupancy:
            scene.update_occupancy()
        renders = {}
        for with_background in (False, True):
            renders[with_background] = full = scene.render(o, dirs, frames, counts, jitter=False, with_background=with_background)
            bare = scene.render(o, dirs, frames, counts, jitter=False, with_background=with_background,
                                with_colour=False)
            assert bare["rgb"] is None and full["rgb"].shape == (64, 3)
            for key in ("opacity", "depth", "field_opacity"):
                assert torch.equal(bare[key], full[key]), key
    # the rays cross both objects' surfaces: the comparison is not between two empty renders
    alone = renders[False]["field_opacity"]
    assert (alone[1] > 0.5).sum() > 5 and (alone[2] > 0.5).sum() > 5


def test_background_skips_zero_length_samples_and_renders_the_same():
    """Rays that miss an object's box stack its samples at the background's far end, and rays
    without depth their near-depth samples: the background is evaluated only where a sample's
    interval has length, and colour, depth and the background's gradients are those of
    compositing the background evaluated at every sample."""
    torch.manual_seed(0)
    obj = ObjectSDF([-0.05] * 3, [0.05] * 3, ObjectFieldParams())
    bg = BackgroundField([-1.0] * 3, [1.0] * 3, BackgroundFieldParams())
    with torch.no_grad():
        for g in bg.encoding.grids:
            g.uniform_(-1.0, 1.0)  # a background with structure, so the gradients are not trivial
        obj.colour_net[-1].weight.zero_()
        obj.colour_net[-1].bias.zero_()  # the object's radiance: 0.5 everywhere
    scene = DecomposedScene(bg, [obj], torch.eye(4).expand(1, 1, 4, 4).clone())
    o = torch.tensor([-0.5, 0.01, 0.0]).expand(64, 3)
    dirs = torch.cat([torch.ones(64, 1), torch.linspace(-0.6, 0.6, 64)[:, None], torch.zeros(64, 1)], 1)
    frames = torch.zeros(64, dtype=torch.long)
    depth = torch.where(torch.arange(64) % 3 == 0, torch.zeros(64), torch.full((64,), 0.7))
    counts = SampleCounts(background=8, near_depth=4, object=16)
    evaluated = []
    hook = bg.register_forward_hook(lambda m, args, out: evaluated.append(args[0].shape[0]))
    out = scene.render(o, dirs, frames, counts, depth_hint=depth, jitter=False)
    hook.remove()
    (out["rgb"].sum() + out["depth"].sum()).backward()
    grads = [g.grad.clone() for g in bg.parameters()]
    bg.zero_grad()

    t, norms = out["t"].detach(), dirs.norm(dim=-1)
    x = (o[:, None] + t[..., None] * dirs[:, None]).reshape(-1, 3)
    sigma_b, colour_b = bg(x)  # every sample is inside the background's box
    misses = (t[:, -1:] == t).sum(1) > 1
    assert misses.sum() > 10 and evaluated[0] < 0.8 * x.shape[0]  # the case is exercised
    sigmas = torch.stack([sigma_b.view(64, -1), out["field_opacity"].new_zeros(t.shape)])
    colours = torch.stack([colour_b.view(64, -1, 3), colour_b.new_full((*t.shape, 3), 0.5)])
    # the object's samples as rendered: its density enters both composites alike
    ray_i, _, s_k, _, samp_i, _ = out["object_samples"][0]
    sigmas[1][ray_i, samp_i] = s_k.detach()
    ref = composite(t, norms, sigmas, colours)
    for key in ("rgb", "depth", "opacity"):
        assert torch.allclose(out[key].detach(), ref[key].detach(), atol=1e-6), key
    (ref["rgb"].sum() + ref["depth"].sum()).backward()
    for g, g_ref in zip(grads, (p.grad for p in bg.parameters())):
        assert torch.allclose(g, g_ref, atol=1e-6, rtol=1e-5)


def test_ray_sampler_draws_a_batch_from_a_few_frames():
    F_, H, W = 50, 10, 10
    labels = np.zeros((F_, H, W), np.uint8)
    labels[::2, 2:5, 2:5] = 1
    robot = np.zeros((F_, H, W), bool)
    s = RaySampler(labels, robot, 0.5, seed=0, frames_per_batch=4)
    for mode in ("background", "objects", "foreground", "uniform"):
        f, v, u = s.unravel(s.draw(mode, 256))
        assert len(set(f.tolist())) <= 4, mode
        if mode == "objects":
            assert (labels[f, v, u] == 1).all()


def test_frames_where_an_object_has_no_mask_share_the_previous_frames_pose():
    from stages.neural.training import RowwiseAdam, static_twist_index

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
    from stages.neural.training import rest_pose_prior, rest_twists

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

    from stages.reconstruct import ReconstructParams
    from stages.neural.training import build_scene, training_losses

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

    from stages.neural.scene import DecomposedScene
    from stages.reconstruct import ReconstructParams, SampleCounts
    from stages.neural.training import build_scene, training_losses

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


def test_a_fixed_small_beta_renders_the_surface_silhouette():
    from stages.neural.fields import fixed_beta

    obj = ObjectSDF([-0.05] * 3, [0.05] * 3, ObjectFieldParams())  # a sphere (the prior) of radius obj.radius
    r = float(obj.radius)

    def opacity(offset_m: float) -> float:
        """Opacity of a ray along x that passes the sphere's centre at lateral distance r + offset."""
        t = stratified_samples(torch.tensor([0.0]), torch.tensor([0.1]), 400, None, jitter=False)
        x = torch.stack([t[0] - 0.05, torch.full_like(t[0], r + offset_m), torch.zeros_like(t[0])], -1)
        with torch.no_grad():
            _, sigma, rgb = obj(x, torch.tensor([[1.0, 0.0, 0.0]]).expand(len(x), 3))
        return float(composite(t, torch.ones(1), sigma[None, None], rgb[None, None])["opacity"][0])

    # the learned beta (4 mm at the start) gives a rim: a ray 6 mm outside is half opaque
    assert opacity(0.006) > 0.5
    with fixed_beta([obj], 0.0005):
        assert float(obj.beta()) == pytest.approx(0.0005)
        # the silhouette is the surface's to within 1.5 mm
        assert opacity(0.0015) < 0.5 and opacity(0.003) < 0.05 and opacity(-0.0005) > 0.95
    assert float(obj.beta().detach()) == pytest.approx(0.004)  # restored
    with fixed_beta([obj], 0.0):  # 0 leaves the learned beta
        assert opacity(0.006) > 0.5


def test_an_object_whose_first_pose_covers_few_frames_is_centred_on_its_mean_twist(tmp_path):
    from types import SimpleNamespace

    from stages.neural.training import load_scene, pose_gauges, save_scene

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


def test_masks_rendered_only_where_the_occupancy_reaches_are_those_of_every_pixel():
    """``render_object_masks`` renders only the pixels ``occupied_pixels`` marks: over two
    objects (one pushed between the frames, one seen obliquely near the image's edge) the
    labels equal rendering every pixel of the image, and far fewer pixels are rendered than
    the boxes' rectangles hold."""
    from stages.neural import training as R

    objects, bg = _two_objects_and_background()
    T = torch.eye(4).repeat(2, 2, 1, 1)
    T[1, :, 0, 3], T[1, :, 1, 3] = 0.09, -0.06
    T[0, 1, 0, 3] = 0.02
    T[0, 1, :3, :3] = torch.as_tensor(rotvec_to_matrix(np.array([0.0, 0.0, 0.6])), dtype=torch.float32)
    scene = DecomposedScene(bg, objects, T)
    w, h = 96, 72
    K = np.array([[200.0, 0, w / 2], [0, 200.0, h / 2], [0, 0, 1]])
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down the world's -z from 0.5 m
    T_wc[:3, 3] = [0.02, -0.01, 0.5]
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    zeros = torch.zeros(2, h, w)
    data = R.TrainingData([0, 1], torch.zeros(2, h, w, 3, dtype=torch.uint8), zeros, zeros.to(torch.uint8),
                          zeros.bool(), zeros[0], zeros[0], torch.as_tensor(d_cam @ T_wc[:3, :3].T, dtype=torch.float32),
                          torch.as_tensor(T_wc[:3, 3], dtype=torch.float32), K, T_wc)
    counts = SampleCounts(background=0, near_depth=0, object=48)
    with torch.no_grad():
        for obj in objects:
            obj.log_beta.fill_(math.log(0.0005))
        scene.update_occupancy(resolution=16)  # cells of 2-3 pixels: the cubes' reach counts
        for i in (0, 1):
            culled = R.render_object_masks(scene, data, i, counts, torch.device("cpu"))
            every = np.zeros((h, w), np.uint8)
            vv, uu = np.nonzero(np.ones((h, w), bool))
            R._label_pixels(scene, data, i, counts, torch.device("cpu"), vv, uu, every, None, 0.5)
            assert np.array_equal(culled, every)
            assert (culled == 1).sum() > 100 and (culled == 2).sum() > 100
            Ti = scene.object_poses(torch.tensor([i]))[:, 0].double().numpy()
            marked = sum(R.occupied_pixels(scene.occupancy[k].numpy(), o.lo.numpy().astype(float),
                                           o.hi.numpy().astype(float), Ti[k], data).sum()
                         for k, o in enumerate(objects))
            rects = [R.projected_box_rect(Ti[k], o.lo.numpy(), o.hi.numpy(), data) for k, o in enumerate(objects)]
            assert marked < 0.8 * sum((r[2] - r[0]) * (r[3] - r[1]) for r in rects)
            assert marked >= (culled > 0).sum()


def test_poses_stay_at_their_start_for_the_first_share_of_the_joint_phase():
    """``schedule.freeze_poses_first``: 1.0 holds every twist through the joint phase (the
    fields still learn); 0.0 lets the poses of the frames after the first move."""
    import logging
    from dataclasses import replace

    from tqdm import tqdm

    from stages.reconstruct import ReconstructParams
    from stages.neural.training import TrainingData, build_scene, train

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
