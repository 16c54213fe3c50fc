"""Viewpoints of the synthetic set (the paper's Sec. III-C): cameras on ``hemispheres``
concentric hemispheres of radii evenly spaced over ``radius_m`` around the object, looking at
its centre, turned about the viewing direction by a random in-plane angle.

The hemispheres are the upper ones of the object frame: its axis is the world's up as the
object frame saw it at the first frame (where each object stood on the table), so no camera
looks from under the table, which the recording never saw. Elevations are drawn area-uniform
on the sphere (uniform in sin(elevation)), azimuths uniform.
"""

from __future__ import annotations

import numpy as np


def _frame_about(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose third column is the unit vector ``up`` (3,)."""
    z = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray, inplane: float = 0.0) -> np.ndarray:
    """``T_cam_obj`` (4, 4) of a camera at ``position`` (3,) m looking at ``target`` (3,) (both
    object frame), image up along ``up`` (3,) (not parallel to the viewing direction), then
    turned by ``inplane`` rad about its viewing axis (positive: the image content turns
    clockwise on screen, as a rotation from x towards y in the OpenCV camera frame)."""
    forward = np.asarray(target, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to up")
    right /= norm
    down = np.cross(forward, right)
    R_obj_cam = np.stack([right, down, forward], axis=1)
    c, s = np.cos(inplane), np.sin(inplane)
    R_obj_cam = R_obj_cam @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R_obj_cam.T
    T[:3, 3] = -R_obj_cam.T @ np.asarray(position, dtype=np.float64)
    return T


def hemisphere_radii(radius_m: tuple[float, float], hemispheres: int) -> np.ndarray:
    """(hemispheres,) radii (m) evenly spaced over [radius_m[0], radius_m[1]]."""
    lo, hi = sorted(float(r) for r in radius_m)
    return np.linspace(lo, hi, int(hemispheres))


def sample_views(n: int, centre: np.ndarray, params, rng: np.random.Generator,
                 up: np.ndarray = (0.0, 0.0, 1.0)) -> list[np.ndarray]:
    """``n`` views of an object (``params``: a SynthesizeParams; ``hemispheres``, ``radius_m``,
    ``elevation_deg``, ``inplane_deg``) looking at ``centre`` (3,) m, the hemispheres' axis
    ``up`` (3,) (object frame). Each view draws its hemisphere uniformly among the radii, its
    elevation area-uniform in ``elevation_deg``, its azimuth uniform in [0, 2 pi) and its
    in-plane angle uniform in ``inplane_deg``; deterministic for a given ``rng``. Returns
    ``T_cam_obj`` (4, 4) m, OpenCV axes, one per view."""
    radii = hemisphere_radii(params.radius_m, params.hemispheres)
    e_lo, e_hi = np.radians(sorted(params.elevation_deg))
    i_lo, i_hi = np.radians(sorted(params.inplane_deg))
    R_up = _frame_about(np.asarray(up, dtype=np.float64))
    axis = R_up[:, 2]
    centre = np.asarray(centre, dtype=np.float64)
    views = []
    for _ in range(int(n)):
        r = float(radii[rng.integers(len(radii))])
        elevation = float(np.arcsin(rng.uniform(np.sin(e_lo), np.sin(e_hi))))
        azimuth = float(rng.uniform(0.0, 2 * np.pi))
        inplane = float(rng.uniform(i_lo, i_hi))
        local = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        position = centre + r * (R_up @ local)
        views.append(look_at(position, centre, axis, inplane))
    return views


def off_axis(T_cam_obj: np.ndarray, direction_cam: np.ndarray) -> np.ndarray:
    """``T_cam_obj`` (4, 4) turned about the camera centre so that what was on the optical axis
    lies along ``direction_cam`` (3,) (camera frame) at the same distance: the smallest
    rotation taking +z to that direction, applied in the camera frame."""
    d = np.asarray(direction_cam, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s, c = np.linalg.norm(axis), float(np.dot(z, d))
    if s < 1e-12:
        return np.array(T_cam_obj, dtype=np.float64)
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + s * Kx + (1 - c) * Kx @ Kx
    out = np.eye(4)
    out[:3, :3] = R @ T_cam_obj[:3, :3]
    out[:3, 3] = R @ T_cam_obj[:3, 3]
    return out
