"""Unit tests of the reconstruction's model: VolSDF density, compositing, se(3), the grid
lookup, the ray sampler's rules, the fields' boxes, the object-frame transform, the scene's
render paths and the rendered masks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from stages.geometry.transforms import rotvec_to_matrix
from stages.neural.fields import BackgroundField, ObjectSDF, laplace_cdf, volsdf_density
from stages.neural.params import BackgroundFieldParams, ObjectFieldParams, SampleCounts
from stages.neural.renderers import composite, ray_box_intersection, stratified_samples
from stages.neural.samplers import RaySampler
from stages.neural.scene import DecomposedScene
from stages.neural.se3 import se3_exp, se3_log, so3_exp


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
    scale = torch.tensor([0.1] * 3 + [0.7] * 3, dtype=torch.float64)
    xi = torch.randn(200, 6, generator=g, dtype=torch.float64) * scale
    xi = xi[xi[:, 3:].norm(dim=1) < 3.0]
    assert torch.allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)
    tiny = xi * 1e-6
    assert torch.allclose(se3_log(se3_exp(tiny)), tiny, atol=1e-14)
    R = so3_exp(xi[:5, 3:]).numpy()
    for k in range(5):
        assert np.allclose(R[k], rotvec_to_matrix(xi[k, 3:].numpy()), atol=1e-12)
    T = se3_exp(torch.tensor([[0.1, -0.2, 0.3, 0, 0, 0]], dtype=torch.float64))[0]
    assert torch.allclose(T[:3, 3], torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))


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
            renders[with_background] = full = scene.render(o, dirs, frames, counts, jitter=False,
                                                           with_background=with_background)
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


def test_masks_rendered_only_where_the_occupancy_reaches_are_those_of_every_pixel():
    """``render_object_masks`` renders only the pixels ``occupied_pixels`` marks: over two
    objects (one pushed between the frames, one seen obliquely near the image's edge) the
    labels equal rendering every pixel of the image, and far fewer pixels are rendered than
    the boxes' rectangles hold."""
    from stages.neural.data import TrainingData
    from stages.neural.mask_rendering import _label_pixels, occupied_pixels, projected_box_rect, render_object_masks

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
    data = TrainingData([0, 1], torch.zeros(2, h, w, 3, dtype=torch.uint8), zeros, zeros.to(torch.uint8),
                          zeros.bool(), zeros[0], zeros[0],
                          torch.as_tensor(d_cam @ T_wc[:3, :3].T, dtype=torch.float32),
                          torch.as_tensor(T_wc[:3, 3], dtype=torch.float32), K, T_wc)
    counts = SampleCounts(background=0, near_depth=0, object=48)
    with torch.no_grad():
        for obj in objects:
            obj.log_beta.fill_(math.log(0.0005))
        scene.update_occupancy(resolution=16)  # cells of 2-3 pixels: the cubes' reach counts
        for i in (0, 1):
            culled = render_object_masks(scene, data, i, counts, torch.device("cpu"))
            every = np.zeros((h, w), np.uint8)
            vv, uu = np.nonzero(np.ones((h, w), bool))
            _label_pixels(scene, data, i, counts, torch.device("cpu"), vv, uu, every, None, 0.5)
            assert np.array_equal(culled, every)
            assert (culled == 1).sum() > 100 and (culled == 2).sum() > 100
            Ti = scene.object_poses(torch.tensor([i]))[:, 0].double().numpy()
            marked = sum(occupied_pixels(scene.occupancy[k].numpy(), o.lo.numpy().astype(float),
                                           o.hi.numpy().astype(float), Ti[k], data).sum()
                         for k, o in enumerate(objects))
            rects = [projected_box_rect(Ti[k], o.lo.numpy(), o.hi.numpy(), data) for k, o in enumerate(objects)]
            assert marked < 0.8 * sum((r[2] - r[0]) * (r[3] - r[1]) for r in rects)
            assert marked >= (culled > 0).sum()
