"""Stage ``baseline_tsdf``: the MaskFusion-like baseline of the paper's evaluation (Sec. IV-B).

Given the same initial masks and pose tracks as the reconstruction, each object's masked
depth and colour are fused into a TSDF volume in the object's frame (open3d
ScalableTSDFVolume; the official code used 2 mm voxels), frame by frame at its
``pose_init`` pose, optionally re-tracked by ICP against the model fused so far (as
MaskFusion tracks against its model). The mesh is the volume's marching-cubes surface
with the fused colours. Outputs mirror ``mesh`` and ``reconstruct``'s poses, so
``evaluate`` scores it with the same metrics (the "MF" rows).
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import Stage


@dataclass
class BaselineTSDFParams:
    voxel_m: float = 0.002
    sdf_trunc_m: float = 0.01
    depth_max_m: float = 3.0
    track_against_model: bool = True  # refine each frame's pose by ICP against the fused model
    icp_max_distance_m: float = 0.01
    icp_voxel_m: float = 0.004
    # an ICP step larger than this is a tracking failure (symmetric or flat views): rejected
    max_step_rot_deg: float = 5.0
    max_step_trans_m: float = 0.02
    min_mask_px: int = 50
    min_component_fraction: float = 0.1
    # stray mask pixels (table, pusher, a neighbour) fuse into pieces away from the object;
    # keep only the largest connected piece, as a segmenting tracker would
    keep_largest_component: bool = True


def fuse_object(frames, K, width, height, T_world_cam, poses, p: BaselineTSDFParams, log=None):
    """TSDF-fuse an object from ``frames`` [(index, rgb (H, W, 3) uint8, depth (H, W) metres,
    mask (H, W) bool)] at ``poses`` {index: T_world_object (4, 4)} (updated in place when
    tracking against the model). Returns the open3d triangle mesh in the object frame."""
    import numpy as np
    import open3d as o3d

    from stages.geometry.camera import PinholeCamera

    camera = PinholeCamera(np.asarray(K, dtype=float), width, height)
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=p.voxel_m, sdf_trunc=p.sdf_trunc_m, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    intr = o3d.camera.PinholeCameraIntrinsic(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    T_cam_world = np.linalg.inv(T_world_cam)
    correction = np.eye(4)  # tracking: the latest ICP correction, carried to the next frames
    fused = 0
    for index, rgb, depth, mask in frames:
        if mask.sum() < p.min_mask_px:
            continue
        d = np.where(mask & np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        T_wo = poses[index] @ correction
        if p.track_against_model and fused > 0:
            model = vol.extract_point_cloud().voxel_down_sample(p.icp_voxel_m)
            if len(model.points) > 100:
                pts_cam, _ = camera.backproject(d)
                pts_obj = (pts_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3] - T_wo[:3, 3]) @ T_wo[:3, :3]
                src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_obj)).voxel_down_sample(p.icp_voxel_m)
                reg = o3d.pipelines.registration.registration_icp(
                    src, model, p.icp_max_distance_m, np.eye(4),
                    o3d.pipelines.registration.TransformationEstimationPointToPoint())
                step = reg.transformation
                angle = np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1) / 2, -1, 1)))
                if reg.fitness > 0.3 and angle <= p.max_step_rot_deg and np.linalg.norm(step[:3, 3]) <= p.max_step_trans_m:
                    # src points (object frame at T_wo) map onto the model by reg: the object
                    # frame really is at T_wo @ inv(reg)
                    correction = correction @ np.linalg.inv(reg.transformation)
                    T_wo = poses[index] @ correction
        poses[index] = T_wo
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(d), depth_scale=1.0,
            depth_trunc=p.depth_max_m, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, T_cam_world @ T_wo)
        fused += 1
    if log is not None:
        log.info("fused %d frames", fused)
    return vol.extract_triangle_mesh(), fused


def run(ctx) -> None:
    from stages.geometry.registration import one_openmp_thread

    with one_openmp_thread():  # byte-identical tracks from run to run
        track_and_fuse(ctx)


def track_and_fuse(ctx) -> None:
    import json

    import imageio.v3 as iio
    import numpy as np
    import trimesh

    from stages.meshing.extraction import remove_small_components, render_turntable, save_mesh
    from stages.tracking.pose_tracks import last_kept_index, read_pose_tracks, write_pose_tracks
    from stages.recording.mcap_io import Recording

    p: BaselineTSDFParams = ctx.params.baseline_tsdf
    rec = Recording(ctx.inputs["recording"])
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    tracks = read_pose_tracks(ctx.inputs["poses"])
    if not tracks:
        raise ValueError(f"{ctx.inputs['poses']}: no object pose tracks: nothing to fuse")
    w, h = rec.image_size
    frames = []
    for fr in ctx.progress(rec.frames(kept), total=len(kept), desc="baseline_tsdf: load frames", unit="frame"):
        frames.append((fr.index, fr.rgb, fr.depth, iio.imread(ctx.inputs["masks"] / f"{fr.index:06d}.png")))
    out_meshes = ctx.outputs["meshes"]
    out_meshes.mkdir()
    refined, stats = {}, {}
    for obj in ctx.progress(sorted(tracks), desc="baseline_tsdf: fuse", unit="object"):
        poses = {t: tracks[obj][t].copy() for t in range(len(tracks[obj]))}
        mesh_o3d, fused = fuse_object([(t, rgb, d, m == obj + 1) for t, rgb, d, m in frames], rec.K, w, h,
                                      rec.T_world_cam, poses, p)
        # dropped frames (nothing moved) hold the pose of the last kept frame before them
        refined[obj] = [poses[kept[i]] for i in last_kept_index(kept, len(tracks[obj]))]
        if len(mesh_o3d.triangles) == 0:
            ctx.log.warning("object %s: the TSDF holds no surface", obj)
            stats[str(obj)] = {"frames_fused": fused, "faces": 0}
            continue
        colours = (np.asarray(mesh_o3d.vertex_colors) * 255).round().astype(np.uint8)
        mesh = trimesh.Trimesh(np.asarray(mesh_o3d.vertices), np.asarray(mesh_o3d.triangles),
                               vertex_colors=colours, process=False)
        mesh = remove_small_components(mesh, p.min_component_fraction)
        if p.keep_largest_component:
            parts = mesh.split(only_watertight=False)
            if len(parts) > 1:
                mesh = max(parts, key=lambda m: len(m.faces))
        save_mesh(mesh, out_meshes / f"object_{obj}.ply", out_meshes / f"object_{obj}.glb")
        render_turntable(mesh, out_meshes / f"object_{obj}_turntable.png")
        stats[str(obj)] = {"frames_fused": fused, "faces": int(len(mesh.faces))}
    write_pose_tracks(ctx.outputs["poses"], refined, rec.stamps_ns(),
                      "T_world_object, metres; pose_init tracks" + (" re-tracked by ICP against the fused model"
                                                                    if p.track_against_model else ""))
    ctx.metrics["objects"] = stats


STAGE = Stage(
    name="baseline_tsdf",
    run=run,
    inputs={"recording": "poke.recording", "masks": "masks.masks", "poses": "pose_init.poses", "frames": "frames.frames"},
    params={"baseline_tsdf": BaselineTSDFParams},
    outputs={"meshes": "meshes", "poses": "poses"},
    description="MaskFusion-like baseline: TSDF fusion of the masked depth in each object's frame (open3d)",
)
