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


def refine_by_icp(T_cam_obj: np.ndarray, model_points: np.ndarray, depth: np.ndarray, mask: np.ndarray,
                  K: np.ndarray, p: EstimateParams) -> tuple[np.ndarray, dict]:
    """ICP of the depth (H, W) m inside ``mask`` (H, W) against the model's surface samples
    ``model_points`` (N, 3) m (object frame), from ``T_cam_obj``: (the refined T_cam_obj, a
    report {"used", "points", "fitness", "rmse_m", "shift_m", "reason"}). The depth points are
    registered to the model (every seen point has a model point, not the other way round);
    points farther than the model's radius from the estimate's centre are dropped first."""
    from stages.geometry.camera import PinholeCamera
    from stages.geometry.registration import icp, one_openmp_thread
    from stages.geometry.transforms import invert, transform_points

    cam = PinholeCamera(np.asarray(K, float), depth.shape[1], depth.shape[0])
    pts, _ = cam.backproject(depth, mask)
    radius = float(np.linalg.norm(model_points - model_points.mean(0), axis=1).max())
    centre = transform_points(T_cam_obj, model_points.mean(0)[None])[0]
    pts = pts[np.linalg.norm(pts - centre, axis=1) < radius * 1.2]
    report = {"used": False, "points": int(len(pts)), "fitness": None, "rmse_m": None, "shift_m": None}
    if len(pts) < p.icp_min_points:
        return T_cam_obj, {**report, "reason": f"{len(pts)} depth points in the mask (< {p.icp_min_points})"}
    T_obj_cam = invert(T_cam_obj)
    with one_openmp_thread():
        for dist in p.icp_distances_m:
            T_obj_cam, fitness, rmse = icp(pts, model_points, T_obj_cam, dist, iterations=p.icp_iterations,
                                           normal_radius=0.01)
    T_new = invert(T_obj_cam)
    shift = float(np.linalg.norm(T_new[:3, 3] - T_cam_obj[:3, 3]))
    report.update(fitness=round(fitness, 4), rmse_m=round(rmse, 5), shift_m=round(shift, 5))
    if shift > p.icp_max_shift_m or fitness < p.icp_min_fitness:
        return T_cam_obj, {**report, "reason": f"rejected: shift {shift:.3f} m, fitness {fitness:.2f}"}
    return T_new, {**report, "used": True, "reason": "ok"}
