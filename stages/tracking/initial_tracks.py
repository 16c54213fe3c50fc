"""Initial per-frame pose tracks of each discovered object (the ``pose_init`` stage's work).

For each object and each recorded frame pair in which it has a mask: scene flow from the
back-projected flow and depth inside the mask, a robust least-squares rigid fit (RANSAC
Kabsch), refined by ICP (open3d) of the object's point model (the masked points gathered
so far, in the object frame) against its points in the next frame; the steps are chained
into a track of ``T_world_object``. ICP takes only the model points that the next depth image
would show at the flow's predicted pose: the hidden side of a roundish object, and its part
behind the pusher, otherwise pull the visible points round, turning the object in a pure
slide. Where the object's mask touches the image border, the flow's step is kept: ICP turns
the cut outline along the border. The object frame at the first frame: the centroid of the
first mask's points, axes aligned with the world.

Then each rest segment after the first is re-registered against the object's points from
before its first poke, its proposal's cluster measured again in the first rest's averaged
depth (``stages.tracking.rest_registration``, ``pose_init.rest_registration``): the chain
drifts during fast pushes, and a resting object is seen whole, sharp and for many frames,
whose depth is averaged (the robot's pixels left out). Last, the moving frames are smoothed
(``stages.tracking.smoothing``).

Units: metres and radians inside (degrees where a name says so); transforms (4, 4).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from pipeline.params import non_negative, positive
from stages.tracking.rest_registration import RestRegistrationParams
from stages.tracking.rest_views import RestView


@dataclass
class PoseInitParams:
    ransac_threshold_m: float = positive(0.003)  # RANSAC inlier distance of the flow's rigid fit
    icp_distance_m: float = positive(0.008)  # frame-to-model ICP correspondence radius
    min_correspondences: int = non_negative(30)  # fewer scene-flow correspondences: no step
    max_step_translation_m: float = positive(0.03)  # a larger step between two frames is rejected
    max_step_rotation_deg: float = positive(20.0)
    model_voxel_m: float = positive(0.003)  # the object's point model for frame-to-model ICP
    icp_point_to_plane: bool = True
    max_icp_slide_m: float = positive(0.003)  # ICP moving the flow's points this much more is not trusted
    # frame-to-model ICP uses only the model points the next depth image would show at the
    # flow's predicted pose (0 = the whole model): hidden ones pull the visible points off
    icp_visible_tolerance_m: float = non_negative(0.01)
    # the object's outline cut by the image border leaves ICP free to turn along the cut:
    # then the flow's step is kept
    icp_at_image_border: bool = False
    table_clearance_m: float = non_negative(0.004)  # scene points this close to the table plane are the table
    # each moving frame's pose becomes the Savitzky-Golay average of the kept frames within
    # this many kept frames of it (stages.tracking.smoothing; 0 = off): the chained steps are
    # noisy where the pusher covers a small object, the pushed object's motion is smooth
    motion_smoothing_frames: int = non_negative(2)
    motion_smoothing_order: int = non_negative(2)  # the fit's degree: 2 follows a push's acceleration
    # an object moving while another is poked (masks.track_bystanders: it tips or is pushed
    # along) has no flow worth chaining when it rocks: each such frame is registered by ICP of
    # its model against the frame's masked depth, from this radius down to a quarter of it
    # (0 = off, the flow chain alone)
    bystander_icp_m: float = non_negative(0.02)
    rest_registration: RestRegistrationParams = field(default_factory=RestRegistrationParams)


def register_to_depth(model_w, target_w, radius_m: float, point_to_plane: bool = True):
    """World-frame correction C (4, 4) taking an object's model points ``model_w`` (N, 3, world)
    onto its measured points ``target_w`` (M, 3, world), by ICP at ``radius_m``, then half and a
    quarter of it (a coarse start reaches an object that has turned by ~10 deg since the model
    was placed), and the final fitness."""
    from stages.geometry.registration import icp

    C, fitness = np.eye(4), 0.0
    if len(model_w) < 3 or len(target_w) < 3:
        return C, fitness
    for r in (radius_m, radius_m / 2, radius_m / 4):
        C, fitness, _ = icp(model_w, target_w, C, r, point_to_plane=point_to_plane)
    return C, float(fitness)


@dataclass
class Observations:
    """What the tracker reads of a recording: the camera (``camera``, a PinholeCamera at
    ``T_wc``), each kept frame's label image (``label_of``, 0 = none, k + 1 = object k), the
    depth images (metres, read once each), the robot masks (``robot_dir``, label PNGs) and the
    table plane (unit ``normal`` (3,), ``offset``: n . x + offset = 0, world)."""

    rec: Any  # stages.recording.reader.Recording
    camera: Any
    T_wc: np.ndarray
    label_of: dict[int, np.ndarray]
    robot_dir: Path
    normal: np.ndarray
    offset: float
    table_clearance_m: float
    _depth: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def T_cw(self) -> np.ndarray:
        return np.linalg.inv(self.T_wc)

    def depth_of(self, t: int) -> np.ndarray:
        """Frame ``t``'s depth (H, W) float64 metres, NaN = none."""
        if t not in self._depth:
            self._depth[t] = self.rec.frame(t).depth.astype(np.float64)
        return self._depth[t]

    def robot_mask(self, t: int) -> np.ndarray:
        import imageio.v3 as iio

        return iio.imread(self.robot_dir / f"{t:06d}.png") > 0

    def has_mask(self, t: int, obj: int) -> bool:
        return t in self.label_of and bool((self.label_of[t] == obj + 1).any())

    def masked_points(self, t: int, mask: np.ndarray) -> np.ndarray:
        """World points (N, 3) of frame ``t``'s valid depth pixels in ``mask`` (H, W) bool."""
        from stages.geometry.transforms import transform_points

        return transform_points(self.T_wc, self.camera.backproject(self.depth_of(t), mask)[0])

    def above_table(self, points_w: np.ndarray) -> np.ndarray:
        return points_w[points_w @ self.normal + self.offset > self.table_clearance_m]

    def rest_view(self, frames: list[int], min_share: float, colour_frames: int, colour_blur_px: float) -> RestView:
        """What the camera shows over ``frames`` of a rest: their depth averaged per pixel
        without the robot's pixels (where at least ``min_share`` of them measured it); its
        world points off the table, a visibility test, and the colour of ``colour_frames`` of
        them averaged the same way (read when first asked for: ``photometric.mean_colour_image``)."""
        from stages.geometry.registration import visible_in_depth
        from stages.geometry.transforms import transform_points
        from stages.tracking.photometric import colours_at, mean_colour_image
        from stages.tracking.rest_views import evenly_spaced, mean_depth

        d = mean_depth(np.stack([self.depth_of(t) for t in frames]), np.stack([self.robot_mask(t) for t in frames]),
                       min_share)
        T_cw, cam = np.linalg.inv(self.T_wc), self.camera
        image = {}

        def colour_of(points_w: np.ndarray) -> np.ndarray:
            if "rgb" not in image:
                picks = evenly_spaced(frames, colour_frames)
                image["rgb"] = mean_colour_image(np.stack([self.rec.frame(t).rgb for t in picks]),
                                                 np.stack([self.robot_mask(t) for t in picks]), colour_blur_px)
            return colours_at(cam, transform_points(T_cw, points_w), image["rgb"])

        return RestView(self.above_table(transform_points(self.T_wc, cam.backproject(d)[0])),
                        lambda points_w, tol: visible_in_depth(cam, transform_points(T_cw, points_w), d, tol),
                        colour_of)


def flow_step(obs: Observations, flow_dir: Path, t: int, obj: int, T: np.ndarray, model: np.ndarray,
              p: PoseInitParams) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """The object's step (4, 4, world) from frame ``t`` to ``t + 1``: RANSAC Kabsch on the
    scene flow inside its mask, refined by ICP of its ``model`` (N, 3, object frame, at pose
    ``T``) against its masked points in frame ``t + 1`` where ICP is trusted. Returns (step,
    the centroid (3,) of the flow's points, the target points (M, 3, world) or None when the
    next frame shows too little of the object), or None with too few correspondences."""
    from stages.geometry.registration import icp, ransac_rigid, scene_flow_correspondences, visible_in_depth
    from stages.geometry.transforms import transform_points
    from stages.perception.motion_masks import touches_image_border
    from stages.perception.optical_flow import load_flow

    cam, T_wc = obs.camera, obs.T_wc
    mask = obs.label_of[t] == obj + 1
    pa, pb = scene_flow_correspondences(cam, obs.depth_of(t), obs.depth_of(t + 1), load_flow(flow_dir, t), mask)
    if len(pa) < p.min_correspondences:
        return None
    pa_w, pb_w = transform_points(T_wc, pa), transform_points(T_wc, pb)
    dT, inl = ransac_rigid(pa_w, pb_w, p.ransac_threshold_m, rng=np.random.default_rng(t))
    target_mask = obs.label_of.get(t + 1)
    tgt_w = None
    if target_mask is not None and (target_mask == obj + 1).sum() > 50:
        # frame-to-model: the points gathered so far (object frame) against the next frame
        tgt, _ = cam.backproject(obs.depth_of(t + 1), target_mask == obj + 1)
        tgt_w = transform_points(T_wc, tgt)
        model_w = transform_points(T, model)
        if p.icp_visible_tolerance_m > 0:
            seen = visible_in_depth(cam, transform_points(obs.T_cw @ dT @ T, model), obs.depth_of(t + 1),
                                    p.icp_visible_tolerance_m)
            if seen.sum() >= p.min_correspondences:
                model_w = model_w[seen]
        T_next, fitness, _ = icp(model_w, tgt_w, dT, p.icp_distance_m, point_to_plane=p.icp_point_to_plane)
        # ICP may slide along flat faces; the flow's correspondences pin the translation
        c_obj = pa_w[inl].mean(axis=0)
        slide = np.linalg.norm((T_next[:3, :3] @ c_obj + T_next[:3, 3]) - (dT[:3, :3] @ c_obj + dT[:3, 3]))
        whole_outline = p.icp_at_image_border or not touches_image_border(target_mask == obj + 1)
        if fitness > 0.3 and slide < p.max_icp_slide_m and whole_outline:
            dT = T_next
    return dT, pa_w.mean(axis=0), tgt_w


def chain_track(obs: Observations, flow_dir: Path, obj: int, kept: list[int], n: int,
                poked_other: Callable[[int], bool], p: PoseInitParams,
                progress: Callable[..., Iterable]) -> tuple[np.ndarray, dict]:
    """The chained track (n, 4, 4, T_world_object) of object ``obj`` over the ``n`` recorded
    frames, from its first masked kept frame on (constant before it), and its counts
    (first_frame, steps, rejected_steps, bystander_frames_registered). ``poked_other(t)``:
    whether another object is being poked at frame ``t`` (then a masked frame is registered to
    its depth first, ``bystander_icp_m``)."""
    from stages.geometry.registration import voxel_merge
    from stages.geometry.transforms import make_transform, rotation_angle, transform_points

    first = next(t for t in kept if (obs.label_of[t] == obj + 1).any())
    pts0 = transform_points(obs.T_wc, obs.camera.backproject(obs.depth_of(first), obs.label_of[first] == obj + 1)[0])
    centroid = pts0.mean(axis=0)
    T = make_transform(None, centroid)
    model = voxel_merge(np.zeros((0, 3)), pts0 - centroid, p.model_voxel_m)
    poses = {t: None for t in range(n)}
    for t in range(first):
        poses[t] = T.copy()
    steps = rejected = registered = 0
    for t in progress(range(first, n), desc=f"object {obj}", unit="frame"):
        if p.bystander_icp_m > 0 and t > first and obs.has_mask(t, obj) and poked_other(t):
            here = obs.masked_points(t, obs.label_of[t] == obj + 1)
            C, fitness = register_to_depth(transform_points(T, model), here, p.bystander_icp_m, p.icp_point_to_plane)
            if fitness > 0.3:
                T = C @ T
                registered += 1
        poses[t] = T.copy()
        if t + 1 >= n or not obs.has_mask(t, obj):
            continue
        step = flow_step(obs, flow_dir, t, obj, T, model, p)
        if step is None:
            continue
        dT, c, tgt_w = step
        step_t = float(np.linalg.norm(dT[:3, :3] @ c + dT[:3, 3] - c))
        if step_t > p.max_step_translation_m or np.degrees(rotation_angle(dT[:3, :3])) > p.max_step_rotation_deg:
            rejected += 1
            continue
        T = dT @ T
        steps += 1
        if tgt_w is not None:
            model = voxel_merge(model, transform_points(np.linalg.inv(T), tgt_w), p.model_voxel_m)
    stats = {"first_frame": first, "steps": steps, "rejected_steps": rejected,
             "bystander_frames_registered": registered}
    return np.array([poses[t] for t in range(n)]), stats


def register_rests(obs: Observations, obj: int, track: np.ndarray, kept: list[int], first: int,
                   proposal_w: np.ndarray | None, p: PoseInitParams, log: logging.Logger):
    """``track`` (n, 4, 4) with its rest segments re-registered
    (``rest_registration.register_rest_segments``) against the object's points at its first
    pose: its proposal's points ``proposal_w`` (N, 3, world, clustered before the first poke),
    or without them, its largest mask among the kept frames at the first pose. Returns (the
    track, the segments' results as dicts, what the symmetry test found)."""
    from stages.geometry.transforms import transform_points
    from stages.tracking.rest_registration import register_rest_segments

    # the object's points at its first pose: its proposal's points, clustered before the
    # first poke (the first masked frame may already show it moved: a tip on contact)
    model_w = proposal_w
    if model_w is None:
        at_first = [t for t in kept if np.array_equal(track[t], track[first])]
        t_model = max(at_first, key=lambda t: int((obs.label_of[t] == obj + 1).sum()))
        seen = obs.label_of[t_model] == obj + 1
        model_w = obs.above_table(obs.masked_points(t_model, seen & ~obs.robot_mask(t_model)))
    sym = p.rest_registration.symmetry
    last: dict = {}  # the last view: the first rest's is asked for again by the symmetry test

    def view_of(frames: list[int], min_share: float) -> RestView:
        key = (tuple(frames), min_share)
        if last.get("key") != key:
            last.update(key=key, view=obs.rest_view(frames, min_share, sym.colour_frames, sym.colour_blur_px))
        return last["view"]

    result = register_rest_segments(track, kept, transform_points(np.linalg.inv(track[first]), model_w),
                                    view_of, p.rest_registration, up=obs.normal, first_frame=first)
    log.info("object %s: rest segments %s; symmetry %s", obj, ", ".join(
        f"{r.first}-{r.last} {r.outcome} ({r.rotation_deg:.1f} deg)" for r in result.segments) or "none",
        result.symmetry)
    return result.track, [r.as_dict() for r in result.segments], result.symmetry


def track_objects(rec, masks_dir: Path, flow_dir: Path, robot_dir: Path, proposals_dir: Path, kept: list[int],
                  p: PoseInitParams, progress: Callable[..., Iterable],
                  log: logging.Logger) -> tuple[dict[int, np.ndarray], dict[str, dict]]:
    """The ``pose_init`` stage's work (see the module doc) on the recording ``rec`` (a
    ``stages.recording.reader.Recording``), the label PNGs of the kept frames (``masks_dir``),
    the ``flow`` stage's folder, the robot masks and the proposals' folder (``plane.json``,
    ``points.npz``). Returns object id -> track (n, 4, 4, T_world_object, metres) over every
    recorded frame, and per object (its id as a string) the tracking's counts.
    ``progress(iterable, desc=, unit=)`` wraps each object's frame loop."""
    import json

    import imageio.v3 as iio

    from stages.geometry.camera import PinholeCamera
    from stages.perception.motion_masks import poke_windows, poked_proposal
    from stages.tracking.smoothing import smooth_motion_frames

    width, height = rec.image_size
    n = len(rec)
    label_of = {t: iio.imread(masks_dir / f"{t:06d}.png") for t in kept}
    objects = sorted({int(v) - 1 for m in label_of.values() for v in np.unique(m) if v > 0})
    if not objects:
        raise ValueError(f"no object has a mask in {masks_dir}: nothing moved when poked")
    plane = json.loads((proposals_dir / "plane.json").read_text())
    obs = Observations(rec, PinholeCamera(rec.K, width, height), rec.T_world_cam, label_of, robot_dir,
                       np.asarray(plane["normal"], dtype=np.float64), float(plane["offset"]), p.table_clearance_m)
    with np.load(proposals_dir / "points.npz") as npz:
        proposal_points = {k: npz[k].astype(np.float64) for k in npz.files}
    stamps = rec.stamps_ns()
    windows = poke_windows(rec.poke_events())
    tracks, stats = {}, {}
    for obj in objects:
        def poked_other(t: int, obj: int = obj) -> bool:
            return poked_proposal(windows, stamps[t]) not in (None, obj)

        track, stats[str(obj)] = chain_track(obs, flow_dir, obj, kept, n, poked_other, p, progress)
        if p.rest_registration.enabled:
            first = stats[str(obj)]["first_frame"]
            track, stats[str(obj)]["rest_segments"], stats[str(obj)]["symmetry"] = register_rests(
                obs, obj, track, kept, first, proposal_points.get(f"proposal_{obj}"), p, log)
        tracks[obj] = smooth_motion_frames(track, kept, p.motion_smoothing_frames, p.rest_registration.min_frames,
                                           p.motion_smoothing_order)
    return tracks, stats
