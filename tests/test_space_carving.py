"""Space carving of a box resting on a table, seen by a fixed camera while it turns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.geometry.camera import PinholeCamera, look_at
from stages.geometry.transforms import make_transform
from stages.neural.space_carving import carve_solid_core

HALF = np.array([0.06, 0.035, 0.025])  # the box's half extents, m; it rests on z = 0
W, H = 320, 240
K = np.array([[280.0, 0, W / 2], [0, 280.0, H / 2], [0, 0, 1]])
CAMERA = PinholeCamera(K, W, H)
T_WORLD_CAM = look_at(np.array([0.0, -0.45, 0.35]), np.array([0.0, 0.0, 0.02]))


def _yaw_pose(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([0.0, 0.0, HALF[2]]))


def _render(T_world_object: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) m along the camera z of the box on the table plane z = 0, and the box's
    mask (H, W): exact ray casting (slab test for the box, ray-plane for the table)."""
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    dirs = d_cam @ T_WORLD_CAM[:3, :3].T  # camera-z component 1: t is the z-depth
    o = T_WORLD_CAM[:3, 3]
    t_table = -o[2] / dirs[..., 2]
    Ti = np.linalg.inv(T_world_object)
    oo, do = Ti[:3, :3] @ o + Ti[:3, 3], dirs @ Ti[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-HALF - oo) / do, (HALF - oo) / do
    near = np.minimum(t1, t2).max(-1)
    far = np.maximum(t1, t2).min(-1)
    hit = (far >= near) & (near > 0)
    depth = np.where(hit, near, t_table)
    return depth, hit


def _carve(yaws, **kwargs):
    poses = np.stack([_yaw_pose(y) for y in yaws])
    depth, mask = map(np.stack, zip(*(_render(T) for T in poses)))
    lo, hi = -HALF - 0.02, HALF + 0.02
    return carve_solid_core(depth, mask, CAMERA, T_WORLD_CAM, poses, lo, hi, (np.array([0.0, 0.0, 1.0]), 0.0),
                            voxel_m=0.004, margin_m=0.006, **kwargs)


def _centres(core):
    idx = np.argwhere(core.solid)
    return core.lo + (idx + 0.5) * core.voxel_m


def test_the_solid_core_lies_inside_the_box_and_fills_its_unseen_far_bottom():
    core = _carve(np.radians([0.0, 5.0, 10.0, 15.0]))
    x = _centres(core)
    assert len(x) > 100
    # every solid voxel centre lies inside the true box (to half a voxel)
    assert (np.abs(x) <= HALF + 0.002).all()
    # and none below the table's margin: the box's frame has the table at z = -HALF[2]
    assert x[:, 2].min() > -HALF[2] + 0.006 - 0.002
    # the far bottom edge (+y side, low), which no ray of these views reaches, is solid
    far_bottom = (x[:, 1] > 0.01) & (x[:, 2] < -0.005)
    assert far_bottom.sum() > 50
    # most of the box's inside deeper than the margin plus a voxel is solid
    q = core.contains(torch.as_tensor(_inner_grid(), dtype=torch.float32))
    assert q.float().mean() > 0.9


def _inner_grid():
    axes = [np.linspace(-h + 0.012, h - 0.012, 7) for h in HALF]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def test_the_tables_shadow_behind_the_box_is_not_solid():
    """The table just behind the box (its +y side) is hidden from the camera: the carved hull
    keeps it, the core must not (nothing of the box was measured above it)."""
    core = _carve([0.0])
    shadow = np.array([[0.0, HALF[1] + 0.012, -HALF[2] + 0.009], [0.03, HALF[1] + 0.014, -HALF[2] + 0.01]])
    assert not core.contains(torch.as_tensor(shadow, dtype=torch.float32)).any()


def test_a_single_view_of_a_voxel_as_empty_carves_nothing_two_do():
    """A voxel in the box that one frame wrongly sees empty (a flying pixel) stays solid."""
    yaws = np.radians([0.0, 0.0, 0.0])
    poses = np.stack([_yaw_pose(y) for y in yaws])
    depth, mask = map(np.stack, zip(*(_render(T) for T in poses)))
    # the pixel of the box's centre sees through it in frame 0 only
    centre_c = np.linalg.inv(T_WORLD_CAM) @ poses[0] @ np.array([0, 0, 0, 1.0])
    u = int(np.floor(K[0, 0] * centre_c[0] / centre_c[2] + K[0, 2] + 0.5))
    v = int(np.floor(K[1, 1] * centre_c[1] / centre_c[2] + K[1, 2] + 0.5))
    args = (CAMERA, T_WORLD_CAM, poses, -HALF - 0.02, HALF + 0.02, (np.array([0.0, 0.0, 1.0]), 0.0))
    centre = torch.zeros(1, 3)
    depth[0, v - 1:v + 2, u - 1:u + 2] = 2.0
    assert bool(carve_solid_core(depth, mask, *args).contains(centre)[0])
    depth[1, v - 1:v + 2, u - 1:u + 2] = 2.0
    assert not bool(carve_solid_core(depth, mask, *args).contains(centre)[0])


def test_the_solid_core_loss_is_the_mean_outside_depth_of_the_core_and_fills_it():
    """An object SDF that starts as a sphere of radius 5 cm against a solid core that reaches
    out to a 7 cm cube: the loss is the mean of max(d, 0) over the core's points (0 on the
    points inside the sphere), and minimising it grows the surface over the core."""
    from stages.neural.fields import ObjectSDF
    from stages.neural.losses import solid_core_loss
    from stages.neural.params import ObjectFieldParams
    from stages.neural.space_carving import SolidCore

    obj = ObjectSDF([-0.1] * 3, [0.1] * 3, ObjectFieldParams())
    core = SolidCore(np.array([-0.07] * 3), 0.01, np.ones((14, 14, 14), bool))
    pts = torch.rand(4000, 3, generator=torch.Generator().manual_seed(0)) * 0.2 - 0.1
    with torch.no_grad():
        d = obj.sdf(pts).reshape(-1)
        inside = (pts.abs() < 0.07).all(-1)
        expected = float(d[inside].clamp_min(0).sum() / len(pts))
        assert float(solid_core_loss(obj, core, pts)) == pytest.approx(expected, rel=1e-5)
        assert expected > 0.001
        assert float(solid_core_loss(obj, SolidCore(np.array([-0.02] * 3), 0.01, np.ones((4, 4, 4), bool)), pts)) == 0.0
    opt = torch.optim.Adam(obj.parameters(), lr=0.01)
    for _ in range(100):
        opt.zero_grad()
        solid_core_loss(obj, core, pts).backward()
        opt.step()
    with torch.no_grad():
        corner = obj.sdf(torch.tensor([[0.06, 0.06, 0.06]])).reshape(-1)
    assert float(corner) < 0.0  # was 0.104 - 0.05 > 0 on the sphere
