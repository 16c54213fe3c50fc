"""Stage ``pose_init``: initial per-frame pose tracks of each discovered object.

For each object and each recorded frame pair in which it has a mask: scene flow from the
back-projected flow and depth inside the mask, a robust least-squares rigid fit (RANSAC
Kabsch), refined by ICP (open3d) of the object's point model (the masked points gathered
so far, in the object frame) against its points in the next frame; the steps are chained
into a track of ``T_world_object``. The object frame at the first frame:
the centroid of the first mask's points, axes aligned with the world.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import Stage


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


def run(ctx) -> None:
    import json

    import imageio.v3 as iio
    import numpy as np

    from stages.camera import PinholeCamera
    from stages.flow import load_flow
    from stages.geometry import make_transform, rotation_angle, transform_points
    from stages.recording import Recording
    from stages.registration import icp, ransac_rigid, scene_flow_correspondences

    p: PoseInitParams = ctx.params.pose_init
    rec = Recording(ctx.inputs["recording"])
    width, height = rec.image_size
    cam = PinholeCamera(rec.K, width, height)
    T_wc = rec.T_world_cam
    masks_dir, flow_dir = ctx.inputs["masks"], ctx.inputs["flow"]
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    n = len(rec)
    label_of = {t: iio.imread(masks_dir / f"{t:06d}.png") for t in kept}
    objects = sorted({int(v) - 1 for m in label_of.values() for v in np.unique(m) if v > 0})
    if not objects:
        raise ValueError(f"no object has a mask in {masks_dir}: nothing moved when poked")
    depth = {}

    def depth_of(t):
        if t not in depth:
            depth[t] = rec.frame(t).depth.astype(np.float64)
        return depth[t]

    tracks, stats = {}, {}
    for obj in objects:
        first = next(t for t in kept if (label_of[t] == obj + 1).any())
        pts0, _ = cam.backproject(depth_of(first), label_of[first] == obj + 1)
        centroid = transform_points(T_wc, pts0).mean(axis=0)
        T = make_transform(None, centroid)
        model = _voxel_merge(np.zeros((0, 3)), transform_points(T_wc, pts0) - centroid, p.model_voxel_m)
        poses = {t: None for t in range(n)}
        for t in range(first):
            poses[t] = T.copy()
        steps = rejected = 0
        for t in ctx.progress(range(first, n), desc=f"object {obj}", unit="frame"):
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
                T_next, fitness, _ = icp(model_w, tgt_w, dT, p.icp_distance_m, point_to_plane=p.icp_point_to_plane)
                # ICP may slide along flat faces; the flow's correspondences pin the translation
                c_obj = pa_w[inl].mean(axis=0)
                slide = np.linalg.norm((T_next[:3, :3] @ c_obj + T_next[:3, 3]) - (dT[:3, :3] @ c_obj + dT[:3, 3]))
                if fitness > 0.3 and slide < p.max_icp_slide_m:
                    dT = T_next
            c = pa_w.mean(axis=0)
            step_t = float(np.linalg.norm(dT[:3, :3] @ c + dT[:3, 3] - c))
            if step_t > p.max_step_translation_m or np.degrees(rotation_angle(dT[:3, :3])) > p.max_step_rotation_deg:
                rejected += 1
                continue
            T = dT @ T
            steps += 1
            if target_mask is not None and (target_mask == obj + 1).sum() > 50:
                model = _voxel_merge(model, transform_points(np.linalg.inv(T), tgt_w), p.model_voxel_m)
        tracks[obj] = [poses[t] for t in range(n)]
        stats[str(obj)] = {"first_frame": first, "steps": steps, "rejected_steps": rejected}
    from stages.pose_tracks import write_pose_tracks

    write_pose_tracks(ctx.outputs["poses"], tracks, rec.stamps_ns(),
                      "T_world_object, metres; the object frame: first mask's centroid, world axes")
    ctx.metrics["objects"] = stats


def _voxel_merge(model, points, voxel: float):
    """``model`` (N, 3) plus ``points`` (M, 3), one point per ``voxel`` cube (the newest kept)."""
    import numpy as np

    allp = np.vstack([points, model]) if len(model) else np.asarray(points)
    keys = np.floor(allp / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return allp[np.sort(first)]


STAGE = Stage(
    name="pose_init",
    run=run,
    inputs={"recording": "poke.recording", "flow": "flow.flow", "masks": "masks.masks", "frames": "frames.frames"},
    params={"pose_init": PoseInitParams},
    outputs={"poses": "poses"},
    description="initial object pose tracks: scene flow + RANSAC least squares + ICP, chained (JSON and TUM)",
)
