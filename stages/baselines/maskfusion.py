"""The MaskFusion-like baseline of the paper's evaluation (Sec. IV-B): ICP tracking and TSDF
fusion.

Given the same initial masks and pose tracks as the reconstruction, each object's masked
depth and colour are fused into a TSDF volume in the object's frame (open3d
ScalableTSDFVolume; the official code used 2 mm voxels), frame by frame at its
``pose_init`` pose, optionally re-tracked by ICP against the model fused so far (as
MaskFusion tracks against its model). The mesh is the volume's marching-cubes surface
with the fused colours, cleaned of small pieces.

Units: metres and degrees where a name says so; transforms (4, 4) T_world_object.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from pipeline.params import non_negative, positive, share


@dataclass
class BaselineTSDFParams:
    voxel_m: float = positive(0.002)  # the TSDF voxel (the official code's 2 mm)
    sdf_trunc_m: float = positive(0.01)  # the signed distance's truncation
    depth_max_m: float = positive(3.0)  # depth beyond this is not fused
    track_against_model: bool = True  # refine each frame's pose by ICP against the fused model
    icp_max_distance_m: float = positive(0.01)  # ICP correspondence radius
    icp_voxel_m: float = positive(0.004)  # the model's and the frame's points are thinned to this for ICP
    # an ICP step larger than this is a tracking failure (symmetric or flat views): rejected
    max_step_rot_deg: float = non_negative(5.0)
    max_step_trans_m: float = non_negative(0.02)
    min_mask_px: int = non_negative(50)  # a frame whose mask has fewer pixels is not fused
    # mesh pieces whose bounding-box diagonal is under this share of the largest piece's are dropped
    min_component_fraction: float = share(0.1)
    # stray mask pixels (table, pusher, a neighbour) fuse into pieces away from the object;
    # keep only the largest connected piece, as a segmenting tracker would
    keep_largest_component: bool = True


def fuse_object(frames, K, width, height, T_world_cam, poses, p: BaselineTSDFParams, log=None):
    """TSDF-fuse an object from ``frames`` [(index, rgb (H, W, 3) uint8, depth (H, W) metres,
    mask (H, W) bool)] at ``poses`` {index: T_world_object (4, 4)} (updated in place when
    tracking against the model), seen by a camera of intrinsics ``K`` (3, 3) and image size
    ``width`` x ``height`` at ``T_world_cam`` (4, 4). Returns the open3d triangle mesh in the
    object frame, and how many frames were fused."""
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
                if (reg.fitness > 0.3 and angle <= p.max_step_rot_deg
                        and np.linalg.norm(step[:3, 3]) <= p.max_step_trans_m):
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


def save_object_mesh(mesh_o3d, out: Path, obj: int, p: BaselineTSDFParams) -> int:
    """Clean the fused open3d mesh (small pieces dropped, optionally all but the largest) and
    save it as ``object_<obj>.ply`` / ``.glb`` with a turntable picture in ``out``; returns its
    face count."""
    import numpy as np
    import trimesh

    from stages.meshing.extraction import remove_small_components, render_turntable, save_mesh

    colours = (np.asarray(mesh_o3d.vertex_colors) * 255).round().astype(np.uint8)
    mesh = trimesh.Trimesh(np.asarray(mesh_o3d.vertices), np.asarray(mesh_o3d.triangles),
                           vertex_colors=colours, process=False)
    mesh = remove_small_components(mesh, p.min_component_fraction)
    if p.keep_largest_component:
        parts = mesh.split(only_watertight=False)
        if len(parts) > 1:
            mesh = max(parts, key=lambda m: len(m.faces))
    save_mesh(mesh, out / f"object_{obj}.ply", out / f"object_{obj}.glb")
    render_turntable(mesh, out / f"object_{obj}_turntable.png")
    return int(len(mesh.faces))


def track_and_fuse(rec, kept: list[int], tracks: dict, masks_dir: Path, out_meshes: Path, p: BaselineTSDFParams,
                   progress: Callable[..., Iterable], log: logging.Logger) -> tuple[dict, dict]:
    """The ``baseline_tsdf`` stage's work: every object of ``tracks`` ({id: (n, 4, 4)
    T_world_object, ``pose_init``'s}) fused from the kept frames of the recording ``rec`` (a
    ``stages.recording.reader.Recording``) inside its masks (``masks_dir``, label PNGs), its
    mesh saved in ``out_meshes``. Returns the re-tracked poses ({id: [T_world_object (4, 4)]
    for every recorded frame; a dropped frame holds the pose of the last kept frame before it})
    and per object (its id as a string) the frames fused and the mesh's faces."""
    import imageio.v3 as iio

    from stages.tracking.pose_tracks import last_kept_index

    w, h = rec.image_size
    frames = []
    for fr in progress(rec.frames(kept), total=len(kept), desc="baseline_tsdf: load frames", unit="frame"):
        frames.append((fr.index, fr.rgb, fr.depth, iio.imread(masks_dir / f"{fr.index:06d}.png")))
    refined, stats = {}, {}
    for obj in progress(sorted(tracks), desc="baseline_tsdf: fuse", unit="object"):
        poses = {t: tracks[obj][t].copy() for t in range(len(tracks[obj]))}
        mesh_o3d, fused = fuse_object([(t, rgb, d, m == obj + 1) for t, rgb, d, m in frames], rec.K, w, h,
                                      rec.T_world_cam, poses, p)
        # dropped frames (nothing moved) hold the pose of the last kept frame before them
        refined[obj] = [poses[kept[i]] for i in last_kept_index(kept, len(tracks[obj]))]
        if len(mesh_o3d.triangles) == 0:
            log.warning("object %s: the TSDF holds no surface", obj)
            stats[str(obj)] = {"frames_fused": fused, "faces": 0}
            continue
        stats[str(obj)] = {"frames_fused": fused, "faces": save_object_mesh(mesh_o3d, out_meshes, obj, p)}
    return refined, stats
