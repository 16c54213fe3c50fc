"""Object discovery: table plane, object proposals above it, and tracking a proposal's box.

The paper's Sec. III-A: plane segmentation (RANSAC), clustering of the points above the
plane (DBSCAN), oriented bounding boxes in bird's-eye view; after each poke the box is
updated by registering the foreground (pixels whose optical flow norm exceeds a
threshold): scene flow from back-projected flow, a robust least-squares rigid fit, ICP.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.params import non_negative, param, positive, share
from stages.geometry.camera import PinholeCamera
from stages.geometry.transforms import rotation_angle, transform_points
from stages.perception.optical_flow import FlowParams, dis_flow
from stages.geometry.registration import icp, ransac_rigid, scene_flow_correspondences


@dataclass
class ProposalParams:
    plane_distance_m: float = positive(0.006)  # RANSAC inlier distance to the table plane (m)
    plane_iterations: int = positive(1000)  # RANSAC iterations of the plane fit
    min_height_m: float = non_negative(0.008)  # points this far above the plane may belong to objects
    max_height_m: float = positive(0.35)  # points higher above the plane are not objects (m)
    region_min: tuple[float, float] = param((0.25, -0.4))  # bird's-eye-view search region (world x, y, m)
    region_max: tuple[float, float] = param((0.85, 0.4))
    voxel_m: float = positive(0.003)
    dbscan_eps_m: float = positive(0.012)  # DBSCAN neighbourhood radius (m)
    dbscan_min_points: int = positive(8)  # DBSCAN core point: this many neighbours
    min_cluster_points: int = non_negative(60)  # smaller clusters are not proposals
    seed: int = non_negative(0)  # open3d's random seed for the plane's RANSAC


@dataclass
class TrackParams:
    flow: FlowParams = field(default_factory=FlowParams)
    flow_threshold_px: float = non_negative(1.0)  # foreground: flow norm above this (pixels)
    min_moving_pixels: int = non_negative(40)  # fewer foreground pixels in a frame pair: no step
    static_overlap: float = share(0.8)  # this share of the points still in place after the poke: not moved
    ransac_threshold_m: float = positive(0.01)  # RANSAC inlier distance of the rigid fit (m)
    icp_distance_m: float = positive(0.01)  # ICP correspondence radius of the final refinement (m)
    mask_dilation_px: int = non_negative(6)  # the proposal's projected mask is grown by this (pixels)


@dataclass
class Plane:
    normal: np.ndarray  # (3,) unit, pointing up (towards the camera side)
    offset: float  # n . x + offset = 0
    corner_world: np.ndarray  # (3,) the plane's right-down corner as seen in the image
    inliers: int

    def height(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points) @ self.normal + self.offset

    def as_dict(self) -> dict:
        return {"normal": self.normal.tolist(), "offset": self.offset, "corner_world": self.corner_world.tolist(),
                "inliers": self.inliers}

    @classmethod
    def from_dict(cls, d: dict) -> "Plane":
        return cls(np.array(d["normal"]), float(d["offset"]), np.array(d["corner_world"]), int(d["inliers"]))


@dataclass
class Proposal:
    id: int
    points: np.ndarray  # (N, 3) world frame, metres
    corners: np.ndarray  # (4, 2) bird's-eye-view oriented box, world x, y
    height_m: float  # top above the plane

    @property
    def centre(self) -> np.ndarray:
        return self.corners.mean(axis=0)

    def as_dict(self) -> dict:
        return {"id": self.id, "corners": self.corners.tolist(), "centre": self.centre.tolist(),
                "height_m": self.height_m, "points": len(self.points)}


def world_points(depth: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of the valid depth pixels and their (u, v) pixels (N, 2)."""
    pts, uv = camera.backproject(depth)
    return transform_points(T_world_cam, pts), uv


def bev_box(points: np.ndarray) -> np.ndarray:
    """Minimum-area oriented rectangle (4, 2) around the x, y of ``points`` (N, 3)."""
    import cv2

    rect = cv2.minAreaRect(np.asarray(points[:, :2], dtype=np.float32))
    return cv2.boxPoints(rect).astype(np.float64)


def fit_plane(points: np.ndarray, uv: np.ndarray, params: ProposalParams) -> tuple[Plane, np.ndarray]:
    """RANSAC table plane (open3d) on world points; returns the plane and its inlier mask."""
    import open3d as o3d

    o3d.utility.random.seed(params.seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    model, _ = pcd.segment_plane(params.plane_distance_m, 3, params.plane_iterations)
    n = np.array(model[:3])
    off = float(model[3])
    scale = np.linalg.norm(n)
    n, off = n / scale, off / scale
    if n[2] < 0:
        n, off = -n, -off
    inl = np.abs(points @ n + off) < params.plane_distance_m
    # least-squares refit on all inliers (deterministic, and better than the 3-point model)
    c = points[inl].mean(0)
    _, _, vt = np.linalg.svd(points[inl] - c, full_matrices=False)
    n2 = vt[2] if vt[2][2] > 0 else -vt[2]
    n, off = n2, float(-n2 @ c)
    inl = np.abs(points @ n + off) < params.plane_distance_m
    corner_idx = np.argmax(uv[inl, 0] + uv[inl, 1])  # right-down in the image
    return Plane(n, off, points[inl][corner_idx], int(inl.sum())), inl


def object_points(points: np.ndarray, plane: Plane, params: ProposalParams) -> np.ndarray:
    """Mask (N,) of points above the plane inside the search region."""
    h = plane.height(points)
    lo, hi = np.array(params.region_min), np.array(params.region_max)
    inside = np.all((points[:, :2] >= lo) & (points[:, :2] <= hi), axis=1)
    return (h > params.min_height_m) & (h < params.max_height_m) & inside


def cluster_points(points: np.ndarray, params: ProposalParams) -> list[np.ndarray]:
    """DBSCAN clusters (open3d) of ``points`` (N, 3); index arrays, largest first."""
    import open3d as o3d

    if len(points) == 0:
        return []
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(params.dbscan_eps_m, params.dbscan_min_points))
    clusters = [np.nonzero(labels == k)[0] for k in range(labels.max() + 1)] if labels.size else []
    clusters = [c for c in clusters if len(c) >= params.min_cluster_points]
    return sorted(clusters, key=lambda c: (-len(c), int(c[0])))


def detect_proposals(depth: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray,
                     params: ProposalParams) -> tuple[Plane, list[Proposal], np.ndarray]:
    """Plane, proposals and a label image (H, W) uint8 (0 = none, k+1 = proposal k)."""
    pts, uv = world_points(depth, camera, T_world_cam)
    if len(pts) < 100:
        raise ValueError(f"the depth image has only {len(pts)} valid pixels: cannot fit a table plane")
    plane, _ = fit_plane(pts, uv, params)
    above = object_points(pts, plane, params)
    cand, cand_uv = pts[above], uv[above]
    proposals = []
    labels = np.zeros(depth.shape, dtype=np.uint8)
    for k, idx in enumerate(cluster_points(cand, params)):
        p = cand[idx]
        proposals.append(Proposal(k, p, bev_box(p), float(plane.height(p).max())))
        labels[cand_uv[idx, 1], cand_uv[idx, 0]] = k + 1
    return plane, proposals, labels


# ----------------------------------------------------------------------------- tracking
@dataclass
class TrackResult:
    moved: bool
    T_world: np.ndarray  # (4, 4) motion of the proposal in the world frame (identity if none)
    moving_pixels: int
    translation_m: float
    rotation_deg: float
    points: np.ndarray  # the proposal's updated points (N, 3)
    corners: np.ndarray  # updated bird's-eye-view box (4, 2)
    flow_inliers: int = 0
    icp_fitness: float = 0.0


def proposal_mask(points: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray, dilation_px: int) -> np.ndarray:
    """Image mask (H, W) bool of world ``points`` projected into the camera, dilated."""
    import cv2

    cam_pts = transform_points(np.linalg.inv(T_world_cam), points)
    cam_pts = cam_pts[cam_pts[:, 2] > 0]
    uv = np.rint(camera.project(cam_pts)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    mask = np.zeros((camera.height, camera.width), dtype=np.uint8)
    mask[uv[ok, 1], uv[ok, 0]] = 1
    k = 2 * dilation_px + 1
    mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return mask.astype(bool)


@dataclass
class TrackFrame:
    """One observation during a poke: images and where the pusher's tip was (world, m)."""

    rgb: np.ndarray
    depth: np.ndarray
    tool_xyz: np.ndarray | None = None


def track_proposal(proposal: Proposal, frames: list[TrackFrame], camera: PinholeCamera, T_world_cam: np.ndarray,
                   plane: Plane, proposal_params: ProposalParams, params: TrackParams,
                   tool_radius: float = 0.03) -> TrackResult:
    """How ``proposal`` moved over ``frames`` (the view before a poke, the frames recorded
    during it, the view after it).

    Consecutive frames are registered (small motions keep optical flow reliable): the
    foreground is the proposal's pixels whose flow norm exceeds the threshold; scene flow
    from back-projected flow gives 3D correspondences (those on the pusher or above the
    object, i.e. on the arm, are dropped) and a RANSAC least-squares rigid fit gives each
    step. The chained motion is refined by ICP against the points standing above the table
    in the last frame. A proposal whose points are all still in place there did not move.
    """
    identity = np.eye(4)
    T_total = identity.copy()
    n_fg, n_inl = 0, 0
    top = float(plane.height(proposal.points).max()) if len(proposal.points) else 0.0
    for a, b in zip(frames[:-1], frames[1:]):
        flow = dis_flow(a.rgb, b.rgb, params.flow)
        moving = np.linalg.norm(flow, axis=2) > params.flow_threshold_px
        region = proposal_mask(transform_points(T_total, proposal.points), camera, T_world_cam, params.mask_dilation_px)
        fg = moving & region
        if fg.sum() < params.min_moving_pixels:
            continue
        pa, pb = scene_flow_correspondences(camera, a.depth, b.depth, flow, fg)
        pa_w, pb_w = transform_points(T_world_cam, pa), transform_points(T_world_cam, pb)
        keep = (_on_object(pa_w, a.tool_xyz, plane, top, tool_radius)
                & _on_object(pb_w, b.tool_xyz, plane, top, tool_radius))
        pa_w, pb_w = pa_w[keep], pb_w[keep]
        if len(pa_w) < 30:
            continue
        T_step, inl = ransac_rigid(pa_w, pb_w, params.ransac_threshold_m, rng=np.random.default_rng(0))
        step_t = np.linalg.norm(T_step[:3, 3] + T_step[:3, :3] @ pa_w.mean(0) - pa_w.mean(0))
        if inl.sum() < 30 or inl.mean() < 0.3 or step_t > 0.03 or rotation_angle(T_step[:3, :3]) > np.radians(15):
            continue
        n_fg += int(fg.sum())
        n_inl += int(inl.sum())
        T_total = T_step @ T_total
    last = frames[-1]
    pts_b, _ = world_points(last.depth, camera, T_world_cam)
    cand = pts_b[object_points(pts_b, plane, proposal_params)]
    still = float(_near(proposal.points, cand, 0.004).mean()) if len(proposal.points) else 1.0
    if still > params.static_overlap:
        return TrackResult(False, identity, n_fg, 0.0, 0.0, proposal.points, proposal.corners, n_inl, still)
    T, fitness = T_total, 0.0
    for radius in (0.03, params.icp_distance_m):
        near = cand[_near(cand, transform_points(T, proposal.points), radius)]
        if len(near) < 20:
            break
        T, fitness, _ = icp(proposal.points, near, T, radius, point_to_plane=False)
    c0 = proposal.points.mean(0)
    translation = float(np.linalg.norm(transform_points(T, c0[None])[0] - c0))
    rotation = float(np.degrees(rotation_angle(T[:3, :3])))
    # the proposal's new points: the cluster after the poke that overlaps the moved points most
    new_points = transform_points(T, proposal.points)
    best, best_overlap = None, 0.0
    for idx in cluster_points(cand, proposal_params):
        overlap = float(_near(new_points, cand[idx], 0.01).mean())
        if overlap > best_overlap:
            best, best_overlap = cand[idx], overlap
    if best is not None and best_overlap > 0.5:
        new_points = best
    return TrackResult(True, T, n_fg, translation, rotation, new_points, bev_box(new_points), n_inl, fitness)


def _on_object(points: np.ndarray, tool_xyz, plane: Plane, top: float, tool_radius: float) -> np.ndarray:
    """Mask (N,) of points that can be on the object: not on the pusher, not above the object."""
    ok = plane.height(points) < top + 0.01
    if tool_xyz is not None:
        ok &= np.linalg.norm(points[:, :2] - np.asarray(tool_xyz)[:2], axis=1) > tool_radius
    return ok


def _above(depth: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray, plane: Plane,
           height: float) -> np.ndarray:
    """Pixels (H, W) bool whose 3D point is higher than ``height`` above the plane (the arm)."""
    pts, uv = world_points(depth, camera, T_world_cam)
    high = plane.height(pts) > height
    mask = np.zeros(depth.shape, dtype=bool)
    mask[uv[high, 1], uv[high, 0]] = True
    return mask


def _near(points: np.ndarray, reference: np.ndarray, radius: float) -> np.ndarray:
    """Mask (N,) of ``points`` within ``radius`` of any point of ``reference``."""
    from scipy.spatial import cKDTree

    if len(reference) == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    d, _ = cKDTree(reference).query(points, k=1, distance_upper_bound=radius)
    return np.isfinite(d)
