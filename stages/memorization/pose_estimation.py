"""A memorized object's pose in a new RGB-D image: PVNet finds the objects in the whole image
(its segmentation), looks again at a crop around each (the crop its training images show),
votes for the keypoints, solves PnP (OpenCV's EPnP, refined by Levenberg-Marquardt), and
refines the pose by ICP of the depth inside the predicted mask against the model (open3d)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.params import choice, non_negative, param, positive, share
from stages.memorization.voting import VotingParams


@dataclass
class EstimateParams:
    voting: VotingParams = field(default_factory=VotingParams)
    detect_scale: float = param(1.0, gt=0, le=2)  # the whole image is resized by this for the detection pass
    min_cells: int = positive(25)  # an object covering fewer output cells of the whole image is not found
    crop_margin: float = positive(1.35)  # crop side / the detected box's longer side (training: 1.1 .. 1.6)
    min_crop_cells: int = positive(20)  # fewer cells of the object in the crop: not found
    icp: bool = True
    # before ICP, move the PnP pose onto the masked depth (ICP's basin is a few cm): "ray" slides it
    # along its ray to the depth's median, "centroid" also shifts it onto the depth points' median
    icp_align_depth: str = choice("ray", "ray", "centroid", "none")
    # when ICP from the aligned pose fits fewer than icp_turn_below of the points, also try it from
    # that pose turned 180 deg about each axis that is no symmetry of the model's shape; a turned
    # start wins with icp_turn_margin more of the points fitted
    icp_turned_starts: bool = True
    icp_turn_below: float = share(0.9)
    icp_turn_margin: float = share(0.05)
    icp_symmetry_mm: float = positive(3.0)  # a turn moving the model's surface less (mean, mm) is a symmetry
    icp_max_points: int = positive(800)  # depth points ICP uses (a random subset of larger masks)
    # ICP's correspondence distances, coarse to fine (m)
    icp_distances_m: list[float] = param(factory=lambda: [0.02, 0.01, 0.005], gt=0)
    icp_iterations: int = positive(30)  # per distance
    icp_min_points: int = positive(60)  # fewer valid depth pixels in the mask: ICP skipped
    icp_max_shift_m: float = positive(0.05)  # an ICP result moving the object further is rejected
    icp_min_fitness: float = share(0.5)  # share of depth points within the finest distance, else rejected
    model_points: int = positive(3000)  # surface samples of the model for ICP
    threads: int = non_negative(2)  # torch CPU threads (0 = torch's default)
    device: str = choice("cpu", "cpu", "cuda")


@dataclass
class Detection:
    """One object found in one image: its class, the crop it was looked at in, the crop's
    mask (size, size) bool, and the segmentation's mean probability over that mask."""

    cls: int
    crop: object
    mask: np.ndarray
    score: float


def _forward(model, rgb: np.ndarray, device) -> tuple[np.ndarray, np.ndarray]:
    """(probabilities (1 + K, h, w), vectors (K * P * 2, h, w)) for ``rgb`` (H, W, 3) uint8,
    H and W multiples of 8."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float().to(device) / 255.0
    with torch.no_grad():
        seg, vertex = model(x)
    return torch.softmax(seg[0], 0).cpu().numpy(), vertex[0].cpu().numpy()


def detect_objects(model, rgb: np.ndarray, p: EstimateParams, device) -> dict[int, np.ndarray]:
    """{class: (4,) box x, y, w, h in full-image pixels} of the largest connected region of
    each class in the segmentation of the whole image (resized by ``detect_scale``, padded to a
    multiple of 8); a class with fewer than ``min_cells`` cells there is left out."""
    import cv2

    h, w = rgb.shape[:2]
    sh, sw = int(round(h * p.detect_scale)), int(round(w * p.detect_scale))
    img = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA) if (sh, sw) != (h, w) else rgb
    pad = np.zeros((-(-sh // 8) * 8, -(-sw // 8) * 8, 3), np.uint8)
    pad[:sh, :sw] = img
    prob, _ = _forward(model, pad, device)
    stride = model.OUTPUT_STRIDE
    cls = prob.argmax(0)[: -(-sh // stride), : -(-sw // stride)]
    boxes = {}
    for c in range(1, prob.shape[0]):
        n, comp, stats, _ = cv2.connectedComponentsWithStats((cls == c).astype(np.uint8), connectivity=8)
        if n < 2:
            continue
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, bw, bh, area = stats[best]
        if area >= p.min_cells:
            boxes[c] = np.array([x, y, bw, bh], float) * stride / p.detect_scale
    return boxes


def look_closer(model, rgb: np.ndarray, cls: int, box: np.ndarray, size: int, p: EstimateParams, device):
    """PVNet on the crop around ``box``: (Detection, cell pixels (N, 2) in crop pixels, their
    vectors (N, P, 2)), or None when the crop holds fewer than ``min_crop_cells`` cells of
    the class."""
    import cv2

    from stages.memorization.crops import crop_around_box, crop_image

    crop = crop_around_box(box, p.crop_margin, size)
    prob, vertex = _forward(model, crop_image(rgb, crop, cv2.INTER_LINEAR), device)
    mask = prob.argmax(0) == cls
    if mask.sum() < p.min_crop_cells:
        return None
    stride = model.OUTPUT_STRIDE
    rows, cols = np.nonzero(mask)
    pixels = np.stack([cols, rows], 1) * stride + (stride - 1) / 2.0
    n_kp = vertex.shape[0] // (2 * (prob.shape[0] - 1))
    base = (cls - 1) * n_kp * 2
    vec = vertex[base:base + 2 * n_kp][:, rows, cols].T.reshape(-1, n_kp, 2)
    full_mask = cv2.resize(mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
    return Detection(cls, crop, full_mask, float(prob[cls][mask].mean())), pixels, vec


def solve_pnp(points_obj: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """T_cam_obj (4, 4) from 2D-3D keypoint pairs, ``points_obj`` (P, 3) m and ``uv`` (P, 2) px:
    EPnP, then Levenberg-Marquardt on the reprojection error; None when it fails or puts the
    object behind the camera."""
    import cv2

    obj = np.ascontiguousarray(points_obj, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, np.float64), None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, np.asarray(K, np.float64), None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T if T[2, 3] > 0 else None


def mask_in_image(det: Detection, shape: tuple[int, int]) -> np.ndarray:
    """The detection's crop mask carried back into the full image (H, W) bool."""
    import cv2

    from stages.memorization.crops import crop_affine

    h, w = shape
    out = cv2.warpAffine(det.mask.astype(np.uint8), crop_affine(det.crop), (w, h),
                         flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0)
    return out.astype(bool)


def visible_points(T_cam_obj: np.ndarray, points_obj: np.ndarray, K: np.ndarray, cell_px: float = 3.0) -> np.ndarray:
    """The model points (N, 3) m (object frame) the camera sees at ``T_cam_obj``: a z-buffer of
    ``cell_px`` pixel cells keeps the nearest point of each cell; (M, 3) in the camera frame."""
    from stages.geometry.transforms import transform_points

    pc = transform_points(T_cam_obj, points_obj)
    pc = pc[pc[:, 2] > 1e-3]
    uv = (pc[:, :2] / pc[:, 2:3]) * np.diag(K)[:2] + np.asarray(K)[:2, 2]
    cells = np.floor(uv / cell_px).astype(np.int64)
    cells -= cells.min(axis=0)
    key = cells[:, 1] * (cells[:, 0].max() + 1) + cells[:, 0]
    order = np.lexsort((pc[:, 2], key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    return pc[order[first]]


def align_to_depth(T_cam_obj: np.ndarray, observed: np.ndarray, model_points: np.ndarray, K: np.ndarray,
                   centroid: bool = True) -> np.ndarray:
    """``T_cam_obj`` moved onto the ``observed`` depth points (N, 3) camera frame: first slid
    along the ray through its origin until the model's visible points' median depth is the
    observed median, then (``centroid``) shifted by the difference of the two point sets'
    per-axis medians.
    RGB-only PnP pins an object's direction well and its distance poorly (a scale error of a
    few per cent is centimetres at a metre), which ICP's correspondence distances cannot span."""
    vis = visible_points(T_cam_obj, model_points, K)
    if len(vis) == 0 or len(observed) == 0:
        return T_cam_obj
    offset = float(np.median(vis[:, 2])) - T_cam_obj[2, 3]
    scale = (float(np.median(observed[:, 2])) - offset) / T_cam_obj[2, 3]
    T = T_cam_obj.copy()
    T[:3, 3] *= max(scale, 1e-3)
    vis = visible_points(T, model_points, K)
    if len(vis) and centroid:
        T[:3, 3] += np.median(observed, axis=0) - np.median(vis, axis=0)
    return T


def turned_starts(T_cam_obj: np.ndarray, model_points: np.ndarray, symmetry_mm: float) -> list[np.ndarray]:
    """``T_cam_obj`` turned by 180 deg about each principal axis of ``model_points`` (N, 3) m
    through their centroid, leaving out each turn that maps the model onto itself within
    ``symmetry_mm`` (mean distance to the nearest model point: a box's turns), which depth
    cannot tell from the unturned pose. PnP on the keypoints of an object seen end-on can
    agree with the pose turned round, which ICP from there does not leave."""
    from scipy.spatial import cKDTree

    centre = model_points.mean(0)
    _, _, axes = np.linalg.svd(model_points - centre, full_matrices=False)
    tree = cKDTree(model_points)
    out = []
    for a in axes:
        R = 2.0 * np.outer(a, a) - np.eye(3)  # the rotation by pi about a
        F = np.eye(4)
        F[:3, :3], F[:3, 3] = R, centre - R @ centre
        moved = model_points[::4] @ R.T + F[:3, 3]
        if tree.query(moved)[0].mean() * 1000.0 > symmetry_mm:
            out.append(T_cam_obj @ F)
    return out


def _icp_from(T_start: np.ndarray, pts: np.ndarray, model_points: np.ndarray, p: EstimateParams,
              distances: list[float]):
    """(T_cam_obj, fitness, rmse) of ICP of the depth points onto the model, at each of the
    correspondence ``distances`` (m) in turn."""
    from stages.geometry.registration import icp, one_openmp_thread
    from stages.geometry.transforms import invert

    T_obj_cam = invert(T_start)
    with one_openmp_thread():
        for dist in distances:
            T_obj_cam, fitness, rmse = icp(pts, model_points, T_obj_cam, dist, iterations=p.icp_iterations,
                                           normal_radius=0.01)
    return invert(T_obj_cam), fitness, rmse


def refine_by_icp(T_cam_obj: np.ndarray, model_points: np.ndarray, depth: np.ndarray, mask: np.ndarray,
                  K: np.ndarray, p: EstimateParams) -> tuple[np.ndarray, dict]:
    """ICP of the depth (H, W) m inside ``mask`` (H, W) against the model's surface samples
    ``model_points`` (N, 3) m (object frame), from ``T_cam_obj`` first moved onto the depth
    (:func:`align_to_depth`, as ``icp_align_depth`` says): (the refined T_cam_obj, a report
    {"used", "points", "fitness", "rmse_m", "shift_m", "depth_shift_m", "reason"}). The depth
    points are registered to the model (every seen point has a model point, not the other way
    round); points farther than the model's radius from the aligned estimate's centre are
    dropped first. ``depth_shift_m`` is the alignment's move, ``shift_m`` ICP's from there; a
    rejected ICP result gives the aligned pose."""
    from stages.geometry.camera import PinholeCamera
    from stages.geometry.transforms import transform_points

    cam = PinholeCamera(np.asarray(K, float), depth.shape[1], depth.shape[0])
    pts, _ = cam.backproject(depth, mask)
    report = {"used": False, "points": int(len(pts)), "fitness": None, "rmse_m": None, "shift_m": None,
              "depth_shift_m": None}
    if len(pts) < p.icp_min_points:
        return T_cam_obj, {**report, "reason": f"{len(pts)} depth points in the mask (< {p.icp_min_points})"}
    T_start = T_cam_obj
    if p.icp_align_depth != "none":
        T_start = align_to_depth(T_cam_obj, pts, model_points, K, p.icp_align_depth == "centroid")
    radius = float(np.linalg.norm(model_points - model_points.mean(0), axis=1).max())
    centre = transform_points(T_start, model_points.mean(0)[None])[0]
    pts = pts[np.linalg.norm(pts - centre, axis=1) < radius * 1.2]
    depth_shift = float(np.linalg.norm(T_start[:3, 3] - T_cam_obj[:3, 3]))
    report.update(points=int(len(pts)), depth_shift_m=round(depth_shift, 5))
    fallback = T_start  # a rejected ICP still leaves the pose at the measured distance
    if len(pts) < p.icp_min_points:
        return fallback, {**report, "reason": f"{len(pts)} depth points near the estimate (< {p.icp_min_points})"}
    if len(pts) > p.icp_max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), p.icp_max_points, replace=False)]
    T_new, fitness, rmse = _icp_from(T_start, pts, model_points, p, p.icp_distances_m)
    report["turned"] = False
    if p.icp_turned_starts and fitness < p.icp_turn_below:
        for T_turn in turned_starts(T_start, model_points, p.icp_symmetry_mm):
            T_t, fit_t, rmse_t = _icp_from(T_turn, pts, model_points, p, p.icp_distances_m)
            if fit_t > fitness + p.icp_turn_margin:
                T_new, fitness, rmse, report["turned"] = T_t, fit_t, rmse_t, True
    shift = float(np.linalg.norm(T_new[:3, 3] - T_start[:3, 3]))
    report.update(fitness=round(fitness, 4), rmse_m=round(rmse, 5), shift_m=round(shift, 5))
    if shift > p.icp_max_shift_m or fitness < p.icp_min_fitness:
        return fallback, {**report, "reason": f"rejected: shift {shift:.3f} m, fitness {fitness:.2f}"}
    return T_new, {**report, "used": True, "reason": "ok"}
