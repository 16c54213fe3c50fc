"""The simulated camera sees what its published intrinsics say: pybullet's renderer, given
``PinholeCamera.gl_projection``, puts every surface point at the pixel where ``K`` projects it."""

import numpy as np
import pybullet as pb
import trimesh

from stages.geometry.camera import PinholeCamera, gl_view_matrix, linearize_gl_depth, look_at
from stages.geometry.transforms import transform_to_pose


def _tilted_box_pose() -> np.ndarray:
    """T_world_box (4, 4): a box turned 35 deg about z and tipped 20 deg about x, 5 cm up."""
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.euler_matrix(np.radians(20.0), 0.0, np.radians(35.0))[:3, :3]
    T[:3, 3] = (0.03, -0.02, 0.05)
    return T


def _rendered_by_pybullet(camera: PinholeCamera, T_world_cam, half_extents, T_world_box, near=0.1, far=3.0):
    """Silhouette (H, W) bool and z-depth (H, W) metres of one box rendered by pybullet's TinyRenderer."""
    cid = pb.connect(pb.DIRECT)
    try:
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=cid)
        pos, quat = transform_to_pose(T_world_box)
        body = pb.createMultiBody(0, -1, vis, pos.tolist(), quat.tolist(), physicsClientId=cid)
        _, _, _, zbuf, seg = pb.getCameraImage(
            camera.width, camera.height, viewMatrix=gl_view_matrix(T_world_cam),
            projectionMatrix=camera.gl_projection(near, far), renderer=pb.ER_TINY_RENDERER, physicsClientId=cid)
    finally:
        pb.disconnect(physicsClientId=cid)
    seg = np.asarray(seg).reshape(camera.height, camera.width)
    return seg == body, linearize_gl_depth(np.asarray(zbuf).reshape(camera.height, camera.width), near, far)


def _ray_cast_through_pixel_centres(camera: PinholeCamera, T_world_cam, half_extents, T_world_box, offset=(0.0, 0.0)):
    """Silhouette and z-depth of the same box from rays through K^-1 [u + du, v + dv, 1] (OpenCV
    pixel centres are at integer coordinates)."""
    box = trimesh.creation.box(extents=2 * np.asarray(half_extents), transform=T_world_box)
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    pix = np.stack([u.ravel() + offset[0], v.ravel() + offset[1], np.ones(u.size)], axis=1)
    dirs_cam = pix @ np.linalg.inv(camera.K).T  # z component 1: the hit distance is the z-depth
    dirs_world = dirs_cam @ T_world_cam[:3, :3].T
    origins = np.repeat(T_world_cam[None, :3, 3], len(dirs_world), axis=0)
    locations, index_ray, _ = box.ray.intersects_location(origins, dirs_world, multiple_hits=True)
    depth = np.full(u.size, np.inf)
    z = (locations - T_world_cam[:3, 3]) @ T_world_cam[:3, 2]
    np.minimum.at(depth, index_ray, z)
    depth = depth.reshape(camera.height, camera.width)
    return np.isfinite(depth), depth


def test_pybullet_renders_each_point_where_the_intrinsics_project_it():
    # an off-centre principal point and fx != fy, so no symmetry hides a shift
    camera = PinholeCamera(np.array([[230.0, 0.0, 70.3], [0.0, 215.0, 52.6], [0.0, 0.0, 1.0]]), 160, 112)
    T_world_cam = look_at(np.array([0.36, 0.1, 0.28]), np.array([0.0, 0.0, 0.03]))
    half, T_box = (0.06, 0.035, 0.025), _tilted_box_pose()
    seen, depth = _rendered_by_pybullet(camera, T_world_cam, half, T_box)
    assert 1500 < seen.sum() < 0.6 * seen.size

    def iou(offset):
        cast, _ = _ray_cast_through_pixel_centres(camera, T_world_cam, half, T_box, offset)
        return (seen & cast).sum() / (seen | cast).sum()

    at_centres = iou((0.0, 0.0))
    # edge pixels whose centre lies within rounding of the boundary may go either way
    assert at_centres >= 0.995, at_centres
    # a half-pixel shift either way (the error of the projection this replaced) is measurably worse
    for offset in ((0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5), (-0.5, 0.5)):
        assert iou(offset) < at_centres - 0.01, offset

    cast, cast_depth = _ray_cast_through_pixel_centres(camera, T_world_cam, half, T_box)
    from scipy.ndimage import binary_erosion

    inner = binary_erosion(seen & cast, iterations=2)
    err_mm = np.abs(depth[inner] - cast_depth[inner]) * 1000
    assert inner.sum() > 1000
    assert np.median(err_mm) < 0.05 and np.percentile(err_mm, 99) < 0.5, (np.median(err_mm), np.percentile(err_mm, 99))
