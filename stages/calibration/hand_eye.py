"""The camera's pose in the robot base, from the recording itself (eye-to-hand calibration).

The paper aligns the gripper's model with its hand-annotated mask in one RGB-D image. Here
the whole arm is used, over many frames of the recording: the arm's URDF posed at each
frame's recorded joint states is rendered (``stages.robot.renderer``) from the current
estimate of the camera's pose, its visible surface back-projected into the base frame, and
all frames' arm points are aligned with the depth the camera measured by one shared
point-to-plane fit (Gauss-Newton on the 6-DoF ``T_cam_base``, robust weights), coarse to fine
over ``radii_m``, re-rendering after each radius so that the points are the ones the camera
would see. Frames are picked far apart in joint space, so the arm's poses pin every direction.

Residuals (``depth_agreement``): over each frame's rendered arm pixels, the median absolute
difference between the rendered and the measured depth and the share within
``agree_m``; a silhouette that sits on the measured arm scores near 1.

Units: metres, radians inside; the report in centimetres and degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.params import non_negative, param, positive
from stages.geometry.camera import PinholeCamera
from stages.geometry.transforms import invert, rotation_angle, rotvec_to_matrix, transform_points


@dataclass
class CalibrationParams:
    frames: int = positive(24)  # frames used, picked far apart in joint space
    # correspondence radii (m), coarse to fine: the first must reach as far as the start is off
    radii_m: tuple[float, ...] = positive((0.08, 0.04, 0.02, 0.01))
    iterations: int = positive(8)  # Gauss-Newton steps per radius
    min_arm_pixels: int = positive(500)  # frames whose rendered arm covers fewer pixels are skipped
    max_points_per_frame: int = positive(4000)  # arm points kept per frame (thinned evenly)
    huber_m: float = positive(0.005)  # residuals beyond this weigh less (Huber)
    normal_neighbours: int = positive(20)  # measured points' normals: fitted over this many neighbours
    agree_m: float = positive(0.01)  # a rendered arm pixel agrees when the measured depth is this close
    # a start offset (m, deg) applied to the recording's transform before calibrating, along a
    # seeded direction: to check that the calibration comes back (0 = start at the recording's)
    start_offset_m: float = non_negative(0.0)
    start_offset_deg: float = non_negative(0.0)
    start_offset_seed: int = param(0)


def farthest_joint_states(positions: np.ndarray, candidates: np.ndarray, count: int) -> list[int]:
    """Up to ``count`` of the ``candidates`` (frame indices) whose joint ``positions`` (N, J)
    lie farthest apart (greedy farthest-point sampling from the first candidate)."""
    candidates = [int(c) for c in candidates]
    if not candidates:
        return []
    picked = [candidates[0]]
    dist = np.linalg.norm(positions[candidates] - positions[candidates[0]], axis=1)
    while len(picked) < min(count, len(candidates)):
        i = int(np.argmax(dist))
        if dist[i] <= 0:
            break
        picked.append(candidates[i])
        dist = np.minimum(dist, np.linalg.norm(positions[candidates] - positions[candidates[i]], axis=1))
    return sorted(picked)


def offset_transform(offset_m: float, offset_deg: float, seed: int) -> np.ndarray:
    """A rigid transform (4, 4) that shifts by ``offset_m`` and turns by ``offset_deg`` about
    seeded random unit directions (identity for zero offsets)."""
    rng = np.random.default_rng(seed)
    t, w = rng.normal(size=3), rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(w / np.linalg.norm(w) * np.radians(offset_deg))
    T[:3, 3] = t / np.linalg.norm(t) * offset_m
    return T


def point_to_plane_step(source: np.ndarray, target: np.ndarray, normals: np.ndarray, huber_m: float) -> np.ndarray:
    """One robust Gauss-Newton step (4, 4) moving ``source`` (N, 3) onto the planes of
    ``target`` (N, 3) with unit ``normals`` (N, 3), pairs given; identity with fewer than 6."""
    if len(source) < 6:
        return np.eye(4)
    r = np.einsum("ij,ij->i", normals, source - target)
    J = np.hstack([np.cross(source, normals), normals])
    w = np.where(np.abs(r) <= huber_m, 1.0, huber_m / np.maximum(np.abs(r), 1e-12))
    H = (J * w[:, None]).T @ J + 1e-9 * np.eye(6)
    x = np.linalg.solve(H, -(J * w[:, None]).T @ r)
    step = np.eye(4)
    step[:3, :3] = rotvec_to_matrix(x[:3])
    step[:3, 3] = x[3:]
    return step


@dataclass
class ArmView:
    """One frame's arm as rendered at an estimate (base-frame points, (N, 3)) and what the
    camera measured (camera-frame points (M, 3), their normals (M, 3), a KD-tree of the points)."""

    arm_base: np.ndarray
    measured: np.ndarray
    normals: np.ndarray
    tree: object


def measured_cloud(camera: PinholeCamera, depth: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (M, 3) of ``depth`` (H, W, metres) and their normals (open3d, over
    ``neighbours`` neighbours, turned towards the camera)."""
    import open3d as o3d

    pts = camera.backproject(depth)[0]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=neighbours))
    n = np.asarray(pcd.normals)
    n[np.einsum("ij,ij->i", n, pts) > 0] *= -1
    return pts, n


def render_arm_points(renderer, joints: dict[str, float], T_base_cam: np.ndarray, camera: PinholeCamera,
                      max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """The arm at ``joints`` seen from ``T_base_cam``: its visible surface points in the base
    frame (N, 3, at most ``max_points``, thinned evenly) and its rendered depth (H, W, inf off the arm)."""
    renderer.set_camera(T_base_cam)
    mask, depth = renderer.render(joints)
    z = np.where(mask, depth, np.nan)
    pts = camera.backproject(z)[0]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(int)]
    return transform_points(T_base_cam, pts), depth


def align(views: list[ArmView], T_cam_base: np.ndarray, radius_m: float, p: CalibrationParams) -> np.ndarray:
    """``T_cam_base`` (4, 4) refined by ``p.iterations`` shared point-to-plane steps: every
    frame's arm points paired with that frame's nearest measured point within ``radius_m``."""
    for _ in range(p.iterations):
        src, dst, nrm = [], [], []
        for v in views:
            a = transform_points(T_cam_base, v.arm_base)
            d, idx = v.tree.query(a, distance_upper_bound=radius_m)
            ok = d < radius_m
            src.append(a[ok])
            dst.append(v.measured[idx[ok]])
            nrm.append(v.normals[idx[ok]])
        step = point_to_plane_step(np.concatenate(src), np.concatenate(dst), np.concatenate(nrm), p.huber_m)
        T_cam_base = step @ T_cam_base
        if rotation_angle(step[:3, :3]) < 1e-7 and np.linalg.norm(step[:3, 3]) < 1e-7:
            break
    return T_cam_base


def depth_agreement(rendered: np.ndarray, measured: np.ndarray, agree_m: float) -> tuple[float, float, int]:
    """Over the rendered arm's pixels (finite ``rendered``, (H, W) m) with a measurement: the
    median |rendered - measured| (m), the share within ``agree_m``, and the pixel count."""
    on = np.isfinite(rendered) & np.isfinite(measured) & (measured > 0)
    if not on.any():
        return float("nan"), 0.0, 0
    diff = np.abs(rendered[on] - measured[on])
    return float(np.median(diff)), float((diff <= agree_m).mean()), int(on.sum())


def pose_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """How far apart two poses (4, 4) are: translation (cm) and rotation (deg)."""
    D = invert(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 100), float(np.degrees(rotation_angle(D[:3, :3])))


def frames_far_apart(rec, p: CalibrationParams) -> tuple[list[str], dict[int, np.ndarray]]:
    """The joint names and, for ``p.frames`` recorded frames far apart in joint space, each
    frame's joint positions (J,) (the last /joint_states message at or before its stamp)."""
    names, stamps, positions = rec.joint_states()
    if not len(stamps):
        raise ValueError(f"{rec.path}: no /joint_states messages: the arm's pose is unknown")
    k = np.searchsorted(stamps, rec.stamps_ns(), side="right") - 1
    frames = np.nonzero(k >= 0)[0]
    picked = farthest_joint_states(positions[k[frames]], frames, p.frames)
    return list(names), {i: positions[k[i]] for i in picked}


def calibrate_camera(rec, urdf, base_frame: str, p: CalibrationParams, progress) -> dict:
    """``T_base_cam`` of the recording ``rec`` (a ``stages.recording.reader.Recording``) from
    its depth and joint states, with the arm's ``urdf`` (its root link at ``base_frame``),
    started at the recording's /tf_static transform (offset by ``p.start_offset_*``). Returns
    the result (``T_base_cam`` and ``T_world_cam`` as nested lists, the frames used, the
    residuals at the start, at the recording's transform and at the result, and how far the
    result is from each)."""
    from scipy.spatial import cKDTree

    from stages.robot.renderer import RobotRenderer

    width, height = rec.image_size
    camera = PinholeCamera(rec.K, width, height)
    T_world_base = rec.transform("world", base_frame)
    recorded = invert(T_world_base) @ rec.T_world_cam
    start = recorded @ offset_transform(p.start_offset_m, p.start_offset_deg, p.start_offset_seed)
    names, joints = frames_far_apart(rec, p)
    depth = {f.index: f.depth for f in rec.frames(sorted(joints))}
    measured = {i: measured_cloud(camera, d, p.normal_neighbours) for i, d in depth.items()}
    measured = {i: (pts, n, cKDTree(pts)) for i, (pts, n) in measured.items()}
    T = start
    with RobotRenderer(urdf, np.eye(4), rec.K, width, height, start) as renderer:
        for radius in progress(list(p.radii_m), desc="calibrate", unit="radius"):
            views = []
            for i, q in joints.items():
                arm, rendered = render_arm_points(renderer, dict(zip(names, q)), T, camera, p.max_points_per_frame)
                if np.isfinite(rendered).sum() >= p.min_arm_pixels:
                    views.append(ArmView(arm, *measured[i]))
            if not views:
                raise ValueError(f"{rec.path}: the arm covers fewer than {p.min_arm_pixels} pixels in every one of "
                                 f"{len(joints)} frames at the camera's pose: is it in view?")
            T = invert(align(views, invert(T), radius, p))

        def residuals(T_base_cam):
            stats = [depth_agreement(render_arm_points(renderer, dict(zip(names, q)), T_base_cam, camera, 1)[1],
                                     depth[i], p.agree_m) for i, q in joints.items()]
            med = [s[0] for s in stats if s[2]]
            return {"median_depth_error_mm": round(float(np.median(med)) * 1000, 2) if med else None,
                    "agreeing_share": round(float(np.mean([s[1] for s in stats if s[2]])), 4) if med else 0.0}

        report = {"start": residuals(start), "recorded": residuals(recorded), "result": residuals(T)}
    return {
        "T_base_cam": np.round(T, 9).tolist(), "T_world_cam": np.round(T_world_base @ T, 9).tolist(),
        "T_base_cam_start": np.round(start, 9).tolist(),
        "frames": sorted(joints), "frames_used": len(views), "residuals": report,
        "from_recorded": dict(zip(("cm", "deg"), np.round(pose_change(recorded, T), 4).tolist())),
        "start_from_recorded": dict(zip(("cm", "deg"), np.round(pose_change(recorded, start), 4).tolist())),
    }
