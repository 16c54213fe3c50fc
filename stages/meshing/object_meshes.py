"""Each object's mesh from its trained VolSDF: marching cubes over its box, cut at the support
plane, small pieces removed, coloured by the radiance averaged over the input views.

Meshes are in each object's frame (the first kept frame defines it); metres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.meshing.params import MeshParams


def viewing_directions(T_world_object: np.ndarray, centre_object: np.ndarray, cam_position: np.ndarray,
                       count: int) -> np.ndarray:
    """(M, 3) unit directions, in the object frame, from the camera at ``cam_position`` (3,)
    (world, m) to the object's ``centre_object`` (3,) (object frame, m) in up to ``count`` of
    the frames (T_world_object (F, 4, 4), evenly picked)."""
    pick = np.unique(np.linspace(0, len(T_world_object) - 1, max(1, count)).round().astype(int))
    out = []
    for T in T_world_object[pick]:
        c_world = T[:3, :3] @ centre_object + T[:3, 3]
        d = T[:3, :3].T @ (c_world - cam_position)
        out.append(d / np.linalg.norm(d))
    return np.array(out)


def support_plane_in_object_frame(T_world_object, normal_world, offset_world: float) -> tuple[np.ndarray, float]:
    """The world plane n.x + offset = 0 as (unit normal (3,), offset m) in the object frame of
    the pose T_world_object (4, 4): n_o = R^T n, offset_o = n.p + offset."""
    T = np.asarray(T_world_object, dtype=np.float64)
    n = np.asarray(normal_world, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return T[:3, :3].T @ n, float(n @ T[:3, 3] + offset_world)


def mesh_objects(checkpoints: Path, plane: dict, out: Path, p: MeshParams, progress, log) -> dict:
    """Mesh every object of the ``reconstruct`` checkpoint folder ``checkpoints`` into ``out``
    (made here): ``object_<id>.ply`` and ``.glb`` and a turntable PNG each. ``plane``: the
    proposals' plane.json ({"normal": (3,), "offset": m}, world frame); ``progress`` wraps the
    marching cubes' chunks, ``log`` a ``logging.Logger``. Returns per object id its stats
    (vertices, faces, extent_cm, watertight, volume_cm3), or {"faces": 0} without a surface."""
    import torch

    from stages.neural.checkpoints import load_scene

    scene, meta = load_scene(checkpoints)
    cam = np.array(meta["T_world_cam"])[:3, 3]
    with torch.no_grad():
        poses = scene.object_poses().double().numpy()  # (K, F, 4, 4), kept frames
    out.mkdir()
    stats = {}
    for k, oid in enumerate(meta["object_ids"]):
        stats[str(oid)] = mesh_object(scene.objects[k], poses[k], cam, plane, out, oid, p, progress)
        if stats[str(oid)]["faces"] == 0:
            log.warning("object %s: its SDF has no zero level set in its box: no mesh", oid)
        else:
            log.info("object %s: %d faces, extent %s cm", oid, stats[str(oid)]["faces"], stats[str(oid)]["extent_cm"])
    return stats


def mesh_object(obj, poses: np.ndarray, cam: np.ndarray, plane: dict, out: Path, oid: int, p: MeshParams,
                progress) -> dict:
    """One object's mesh files in ``out`` from its ``ObjectSDF`` ``obj`` with its poses (F, 4, 4)
    T_world_object over the kept frames and the camera position ``cam`` (3,) (world, m); its
    stats (see ``mesh_objects``)."""
    import torch

    from stages.meshing.extraction import (average_radiance_colours, extract_isosurface, plane_sdf,
                                           remove_small_components, render_turntable, save_mesh)

    lo, hi = obj.lo.numpy(), obj.hi.numpy()

    def sdf(x):
        with torch.no_grad():
            return obj.sdf(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))).numpy()

    def radiance(x, d):
        with torch.no_grad():
            return obj(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)),
                       torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32)))[2].numpy()

    cut = None
    if p.clip_at_support_plane:
        cut = plane_sdf(*support_plane_in_object_frame(poses[0], plane["normal"], plane["offset"]))
    mesh = extract_isosurface(sdf, lo, hi, p.voxel_m, progress=progress, smoothing_m=p.sdf_smoothing_m, intersect=cut)
    if mesh is None or len(mesh.faces) == 0:
        return {"faces": 0}
    mesh = remove_small_components(mesh, p.min_component_fraction)
    dirs = viewing_directions(poses, (lo + hi) / 2, cam, p.colour_views)
    mesh.visual.vertex_colors = np.concatenate(
        [average_radiance_colours(mesh.vertices, dirs, radiance), np.full((len(mesh.vertices), 1), 255, np.uint8)], 1)
    save_mesh(mesh, out / f"object_{oid}.ply", out / f"object_{oid}.glb")
    render_turntable(mesh, out / f"object_{oid}_turntable.png", views=p.turntable_views)
    ext = mesh.bounds[1] - mesh.bounds[0]
    return {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            "extent_cm": [round(float(e) * 100, 2) for e in ext], "watertight": bool(mesh.is_watertight),
            "volume_cm3": round(float(mesh.volume) * 1e6, 2) if mesh.is_watertight else None}
