"""Camera views of a test scene: camera poses over the table, renders of the simulated world
from any such pose, the objects' visible and full (amodal) masks, and the preview grid.

World frame: z up, the table top at z = 0; lengths in metres, angles in radians inside
(the params give degrees). Camera poses ``T_world_cam`` are in the OpenCV convention.
"""

from __future__ import annotations

import numpy as np

from stages.geometry.camera import gl_view_matrix, look_at

#: where a hidden body waits while a full mask is rendered: far beyond the far clipping plane
_AWAY = np.array([1000.0, 1000.0, 1000.0])
_AWAY_STEP_M = 10.0

_COLOURS = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240),
            (240, 50, 230)]


def view_poses(rng: np.random.Generator, n_views: int, T_world_cam0: np.ndarray, target: np.ndarray,
               distance_m: tuple[float, float], elevation_deg: tuple[float, float],
               azimuth_deg: tuple[float, float]) -> list[np.ndarray]:
    """``n_views`` camera poses (4, 4) looking at ``target`` (3,) world metres: view 0 is
    ``T_world_cam0`` (the scene's own camera), each other one at a distance, elevation above
    the table and azimuth about world z drawn uniformly from the given ranges; azimuth 0 is
    the direction from ``target`` to the scene camera, so the views stay on its side of the
    table (the arm's base is on the other side)."""
    target = np.asarray(target, dtype=float)
    c0 = T_world_cam0[:3, 3]
    az0 = float(np.arctan2(c0[1] - target[1], c0[0] - target[0]))
    poses = [np.array(T_world_cam0, dtype=float)]
    for _ in range(1, n_views):
        d = rng.uniform(*distance_m)
        el = np.deg2rad(rng.uniform(*elevation_deg))
        az = az0 + np.deg2rad(rng.uniform(*azimuth_deg))
        eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at(eye, target))
    return poses


def render_from(world, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the world's camera (its intrinsics, clipping planes and renderer) sees from
    ``T_world_cam`` (4, 4): rgb (H, W, 3) uint8, true depth (H, W) metres (inf = nothing),
    segmentation (H, W) int (pybullet body id, -1 = background)."""
    saved = world._view
    world._view = gl_view_matrix(T_world_cam)
    try:
        return world.render()
    finally:
        world._view = saved


def body_mask(seg: np.ndarray, uid: int) -> np.ndarray:
    """(H, W) bool: the pixels of body ``uid`` in a segmentation image (the low 24 bits hold
    the body id when pybullet also encodes link indices)."""
    return (seg >= 0) & ((seg & ((1 << 24) - 1)) == uid)


def full_masks(world, T_world_cam: np.ndarray, uids: list[int]) -> dict[int, np.ndarray]:
    """Each body's full (amodal) mask (H, W) bool from ``T_world_cam``: rendered with every
    other body of the world (objects, table, arm) moved far away, then put back where it was
    (no physics step runs in between, so the scene is unchanged)."""
    p, cid = world.p, world.cid
    bodies = [p.getBodyUniqueId(i, physicsClientId=cid) for i in range(p.getNumBodies(physicsClientId=cid))]
    saved = {b: p.getBasePositionAndOrientation(b, physicsClientId=cid) for b in bodies}
    out = {}
    try:
        for uid in uids:
            for k, b in enumerate(bodies):
                pos = saved[b][0] if b == uid else _AWAY + k * _AWAY_STEP_M
                p.resetBasePositionAndOrientation(b, list(pos), saved[b][1], physicsClientId=cid)
            out[uid] = body_mask(render_from(world, T_world_cam)[2], uid)
    finally:
        for b, (pos, quat) in saved.items():
            p.resetBasePositionAndOrientation(b, pos, quat, physicsClientId=cid)
    return out


def outline(rgb: np.ndarray, masks: list[np.ndarray]) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3) uint8 with each mask's (H, W) bool outline drawn in its colour."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    for k, m in enumerate(masks):
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, _COLOURS[k % len(_COLOURS)], 1)
    return img


def preview_grid(images: list[np.ndarray], columns: int = 3) -> np.ndarray:
    """``images`` (each (H, W, 3) uint8, the same size) tiled row by row, ``columns`` wide,
    with a 2-pixel white gap; empty cells are white."""
    h, w = images[0].shape[:2]
    columns = max(1, min(columns, len(images)))
    rows = -(-len(images) // columns)
    gap = 2
    grid = np.full((rows * (h + gap) - gap, columns * (w + gap) - gap, 3), 255, dtype=np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, columns)
        grid[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = img
    return grid
