"""Stage ``pose_init``: initial per-frame pose tracks of each discovered object.

For each object and each recorded frame pair in which it has a mask: scene flow from the
back-projected flow and depth inside the mask, a robust least-squares rigid fit (RANSAC
Kabsch), refined by ICP (open3d) of the object's point model (the masked points gathered
so far, in the object frame) against its points in the next frame; the steps are chained
into a track of ``T_world_object``. ICP takes only the model points that the next depth image
would show at the flow's predicted pose: the hidden side of a roundish object, and its part
behind the pusher, otherwise pull the visible points round (the duck spun up to 8 deg a
frame in a pure slide). Where the object's mask touches the image border, the flow's step is
kept: ICP turns the cut outline along the border. The object frame at the first frame:
the centroid of the first mask's points, axes aligned with the world.

Then each rest segment after the first is re-registered against the object's points from
before its first poke, its proposal's cluster re-measured on the first rest's averaged depth
(``stages.tracking.rest_registration``, ``pose_init.rest_registration``): the chain drifts during fast
pushes, and a resting object is seen whole, sharp and for many frames, whose depth is
averaged (the robot's pixels left out).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline import Stage
from stages.tracking.rest_registration import RestRegistrationParams


@dataclass
class PoseInitParams:
    ransac_threshold_m: float = 0.003
    icp_distance_m: float = 0.008
    min_correspondences: int = 30
    max_step_translation_m: float = 0.03  # a larger step between two frames is rejected
    max_step_rotation_deg: float = 20.0
    model_voxel_m: float = 0.003  # the object's point model for frame-to-model ICP
    icp_point_to_plane: bool = True
    max_icp_slide_m: float = 0.003  # ICP moving the flow's points this much more is not trusted
    # frame-to-model ICP uses only the model points the next depth image would show at the
    # flow's predicted pose (0 = the whole model): hidden ones pull the visible points off
    icp_visible_tolerance_m: float = 0.01
    # the object's outline cut by the image border leaves ICP free to turn along the cut:
    # then the flow's step is kept
    icp_at_image_border: bool = False
    table_clearance_m: float = 0.004  # scene points this close to the table plane are the table
    # each moving frame's pose becomes the Savitzky-Golay average of the kept frames within
    # this many kept frames of it (stages.tracking.smoothing; 0 = off): the chained steps are
    # noisy where the pusher covers a small object, the pushed object's motion is smooth
    motion_smoothing_frames: int = 2
    motion_smoothing_order: int = 2  # the fit's degree: 2 follows a push's acceleration
    # an object moving while another is poked (masks.track_bystanders: it tips or is pushed
    # along) has no flow worth chaining when it rocks: each such frame is registered by ICP of
    # its model against the frame's masked depth, from this radius down to a quarter of it
    # (0 = off, the flow chain alone)
    bystander_icp_m: float = 0.02
    rest_registration: RestRegistrationParams = field(default_factory=RestRegistrationParams)


def register_to_depth(model_w, target_w, radius_m: float, point_to_plane: bool = True):
    """World-frame correction C (4, 4) taking an object's model points ``model_w`` (N, 3, world)
    onto its measured points ``target_w`` (M, 3, world), by ICP at ``radius_m``, then half and a
    quarter of it (a coarse start reaches an object that has turned by ~10 deg since the model
    was placed), and the final fitness."""
    import numpy as np

    from stages.geometry.registration import icp

    C, fitness = np.eye(4), 0.0
    if len(model_w) < 3 or len(target_w) < 3:
        return C, fitness
    for r in (radius_m, radius_m / 2, radius_m / 4):
        C, fitness, _ = icp(model_w, target_w, C, r, point_to_plane=point_to_plane)
    return C, float(fitness)


def run(ctx) -> None:
    from stages.geometry.registration import one_openmp_thread

    with one_openmp_thread():  # byte-identical tracks from run to run
        track_objects(ctx)


def track_objects(ctx) -> None:
    import json

    import imageio.v3 as iio
    import numpy as np

    from stages.geometry.camera import PinholeCamera
    from stages.perception.optical_flow import load_flow
    from stages.geometry.transforms import make_transform, rotation_angle, transform_points
    from stages.perception.motion_masks import poke_windows, poked_proposal, touches_image_border
    from stages.recording.mcap_io import Recording
    from stages.geometry.registration import icp, ransac_rigid, scene_flow_correspondences, visible_in_depth, voxel_merge
    from stages.tracking.rest_registration import RestView, mean_depth, register_rest_segments
    from stages.tracking.smoothing import smooth_motion_frames

    p: PoseInitParams = ctx.params.pose_init
    rec = Recording(ctx.inputs["recording"])
    width, height = rec.image_size
    cam = PinholeCamera(rec.K, width, height)
    T_wc = rec.T_world_cam
    T_cw = np.linalg.inv(T_wc)
    masks_dir, flow_dir = ctx.inputs["masks"], ctx.inputs["flow"]
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    n = len(rec)
    label_of = {t: iio.imread(masks_dir / f"{t:06d}.png") for t in kept}
    objects = sorted({int(v) - 1 for m in label_of.values() for v in np.unique(m) if v > 0})
    if not objects:
        raise ValueError(f"no object has a mask in {masks_dir}: nothing moved when poked")
    plane = json.loads((ctx.inputs["proposals"] / "plane.json").read_text())
    normal, offset = np.asarray(plane["normal"], dtype=np.float64), float(plane["offset"])
    robot_dir = ctx.inputs["robot_masks"]
    with np.load(ctx.inputs["proposals"] / "points.npz") as npz:
        proposal_points = {k: npz[k].astype(np.float64) for k in npz.files}
    depth = {}

    def depth_of(t):
        if t not in depth:
            depth[t] = rec.frame(t).depth.astype(np.float64)
        return depth[t]

    def robot_mask(t):
        return iio.imread(robot_dir / f"{t:06d}.png") > 0

    def above_table(points_w):
        return points_w[points_w @ normal + offset > p.table_clearance_m]

    def rest_view(frames, min_share):
        """What the camera shows over ``frames`` of a rest: their depth averaged per pixel
        without the robot's pixels (where at least ``min_share`` of them measured it); its
        world points off the table, and a visibility test."""
        d = mean_depth(np.stack([depth_of(t) for t in frames]), np.stack([robot_mask(t) for t in frames]), min_share)
        return RestView(above_table(transform_points(T_wc, cam.backproject(d)[0])),
                        lambda points_w, tol: visible_in_depth(cam, transform_points(T_cw, points_w), d, tol))

    stamps = rec.stamps_ns()
    windows = poke_windows(rec.poke_events())
    tracks, stats = {}, {}
    for obj in objects:
        first = next(t for t in kept if (label_of[t] == obj + 1).any())
        pts0, _ = cam.backproject(depth_of(first), label_of[first] == obj + 1)
        centroid = transform_points(T_wc, pts0).mean(axis=0)
        T = make_transform(None, centroid)
        model = voxel_merge(np.zeros((0, 3)), transform_points(T_wc, pts0) - centroid, p.model_voxel_m)
        poses = {t: None for t in range(n)}
        for t in range(first):
            poses[t] = T.copy()
        steps = rejected = registered = 0
        for t in ctx.progress(range(first, n), desc=f"object {obj}", unit="frame"):
            if p.bystander_icp_m > 0 and t > first and t in label_of and (label_of[t] == obj + 1).any() \
                    and poked_proposal(windows, stamps[t]) not in (None, obj):
                here = transform_points(T_wc, cam.backproject(depth_of(t), label_of[t] == obj + 1)[0])
                C, fitness = register_to_depth(transform_points(T, model), here, p.bystander_icp_m, p.icp_point_to_plane)
                if fitness > 0.3:
                    T = C @ T
                    registered += 1
            poses[t] = T.copy()
            if t + 1 >= n or t not in label_of or not (label_of[t] == obj + 1).any():
                continue
            mask = label_of[t] == obj + 1
            flow = load_flow(flow_dir, t)
            pa, pb = scene_flow_correspondences(cam, depth_of(t), depth_of(t + 1), flow, mask)
            if len(pa) < p.min_correspondences:
                continue
            pa_w, pb_w = transform_points(T_wc, pa), transform_points(T_wc, pb)
            dT, inl = ransac_rigid(pa_w, pb_w, p.ransac_threshold_m, rng=np.random.default_rng(t))
            target_mask = label_of.get(t + 1)
            if target_mask is not None and (target_mask == obj + 1).sum() > 50:
                # frame-to-model: the points gathered so far (object frame) against the next frame
                tgt, _ = cam.backproject(depth_of(t + 1), target_mask == obj + 1)
                tgt_w = transform_points(T_wc, tgt)
                model_w = transform_points(T, model)
                if p.icp_visible_tolerance_m > 0:
                    seen = visible_in_depth(cam, transform_points(T_cw @ dT @ T, model), depth_of(t + 1),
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
            c = pa_w.mean(axis=0)
            step_t = float(np.linalg.norm(dT[:3, :3] @ c + dT[:3, 3] - c))
            if step_t > p.max_step_translation_m or np.degrees(rotation_angle(dT[:3, :3])) > p.max_step_rotation_deg:
                rejected += 1
                continue
            T = dT @ T
            steps += 1
            if target_mask is not None and (target_mask == obj + 1).sum() > 50:
                model = voxel_merge(model, transform_points(np.linalg.inv(T), tgt_w), p.model_voxel_m)
        tracks[obj] = np.array([poses[t] for t in range(n)])
        stats[str(obj)] = {"first_frame": first, "steps": steps, "rejected_steps": rejected,
                           "bystander_frames_registered": registered}
        if p.rest_registration.enabled:
            # the object's points at its first pose: its proposal's points, clustered before the
            # first poke (the first masked frame may already show it moved: a tip on contact)
            model_w = proposal_points.get(f"proposal_{obj}")
            if model_w is None:
                at_first = [t for t in kept if np.array_equal(tracks[obj][t], tracks[obj][first])]
                t_model = max(at_first, key=lambda t: int((label_of[t] == obj + 1).sum()))
                seen = label_of[t_model] == obj + 1
                model_w = above_table(transform_points(T_wc, cam.backproject(depth_of(t_model), seen & ~robot_mask(t_model))[0]))
            result = register_rest_segments(tracks[obj], kept, transform_points(np.linalg.inv(tracks[obj][first]), model_w),
                                            rest_view, p.rest_registration, up=normal)
            tracks[obj] = result.track
            stats[str(obj)]["rest_segments"] = [r.as_dict() for r in result.segments]
            ctx.log.info("object %s: rest segments %s", obj, ", ".join(
                f"{r.first}-{r.last} {r.outcome} ({r.rotation_deg:.1f} deg)" for r in result.segments) or "none")
        tracks[obj] = smooth_motion_frames(tracks[obj], kept, p.motion_smoothing_frames, p.rest_registration.min_frames,
                                           p.motion_smoothing_order)
    from stages.tracking.pose_tracks import write_pose_tracks

    write_pose_tracks(ctx.outputs["poses"], tracks, rec.stamps_ns(),
                      "T_world_object, metres; the object frame: first mask's centroid, world axes")
    ctx.metrics["objects"] = stats


STAGE = Stage(
    name="pose_init",
    run=run,
    inputs={"recording": "poke.recording", "flow": "flow.flow", "masks": "masks.masks", "frames": "frames.frames",
            "robot_masks": "robot_masks.masks", "proposals": "proposals.proposals"},
    params={"pose_init": PoseInitParams},
    outputs={"poses": "poses"},
    description="initial object pose tracks: scene flow + RANSAC least squares + ICP, chained; rest segments re-registered (JSON and TUM)",
)
