"""Stage ``mesh``: each object's surface from its trained VolSDF.

Marching cubes of the SDF over the object's box at ``voxel_m`` (the sampled SDF smoothed by a
Gaussian of ``sdf_smoothing_m`` first, against the grid encoding's facets), small disconnected pieces
removed (pymeshlab), vertex colours = the radiance averaged over the viewing directions of
the input frames (the paper). PLY and GLB in the object frame, a turntable preview each.

Not in the paper: the SDF is cut by the support plane (``clip_at_support_plane``). At the first
kept frame, which defines the object frame, the object stood on the table, so none of it lies
below the table plane there. The cameras never see an object's underside, and the sparsity
loss spares a band just below the table (``reconstruct.losses.sparsity_behind_band_m``), so
without the cut each bottom closes wherever the SDF happens to: on the default scene, the
box's bottom closed 1 cm below the table.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import Stage


@dataclass
class MeshParams:
    voxel_m: float = 0.001
    min_component_fraction: float = 0.1  # pieces smaller than this share of the largest's diagonal go
    colour_views: int = 32  # viewing directions (input frames) averaged for the vertex colours
    turntable_views: int = 8
    # cut the SDF at the table plane (proposals' plane.json) as it lies in the object frame at
    # the first kept frame: nothing of an object standing on the table is below it
    clip_at_support_plane: bool = True
    # standard deviation (m) of a Gaussian filter of the sampled SDF before marching cubes
    # (0 = none, the paper's). The default grids' finest cells are 2 mm and their trilinear
    # interpolation changes the SDF's gradient from cell to cell, so a well-seen flat face
    # came out faceted: the box's top face, 0.5 mm flat (std), had normals 15 deg off (median).
    # Measured on the default scene's checkpoint (reconstruct 723c14502842), N.C. box / duck /
    # cat: 0.900 / 0.911 / 0.835 unfiltered, 0.936 / 0.922 / 0.851 at 1 mm, 0.942 / 0.925 /
    # 0.855 at 2 mm (C.D. up by 0.0004 and 0.0014 at most); 1 mm is half a finest cell
    sdf_smoothing_m: float = 0.001


def viewing_directions(T_world_object, centre_object, cam_position, count: int):
    """(M, 3) unit directions, in the object frame, from the camera to the object's ``centre``
    in up to ``count`` of the frames (T_world_object (F, 4, 4), evenly picked)."""
    import numpy as np

    pick = np.unique(np.linspace(0, len(T_world_object) - 1, max(1, count)).round().astype(int))
    out = []
    for T in T_world_object[pick]:
        c_world = T[:3, :3] @ centre_object + T[:3, 3]
        d = T[:3, :3].T @ (c_world - cam_position)
        out.append(d / np.linalg.norm(d))
    return np.array(out)


def support_plane_in_object_frame(T_world_object, normal_world, offset_world: float):
    """The world plane n.x + offset = 0 as (unit normal (3,), offset m) in the object frame of
    the pose T_world_object (4, 4): n_o = R^T n, offset_o = n.p + offset."""
    import numpy as np

    T = np.asarray(T_world_object, dtype=np.float64)
    n = np.asarray(normal_world, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return T[:3, :3].T @ n, float(n @ T[:3, 3] + offset_world)


def run(ctx) -> None:
    import json

    import numpy as np
    import torch

    from stages.meshing.extraction import (average_radiance_colours, extract_isosurface, plane_sdf,
                                        remove_small_components, render_turntable, save_mesh)
    from stages.neural.training import load_scene

    p: MeshParams = ctx.params.mesh
    scene, meta = load_scene(ctx.inputs["checkpoints"])
    cam = np.array(meta["T_world_cam"])[:3, 3]
    with torch.no_grad():
        poses = scene.object_poses().double().numpy()  # (K, F, 4, 4), kept frames
    plane = json.loads((ctx.inputs["proposals"] / "plane.json").read_text())
    out = ctx.outputs["meshes"]
    out.mkdir()
    stats = {}
    for k, oid in enumerate(meta["object_ids"]):
        obj = scene.objects[k]
        lo, hi = obj.lo.numpy(), obj.hi.numpy()

        def sdf(x, obj=obj):
            with torch.no_grad():
                return obj.sdf(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))).numpy()

        def radiance(x, d, obj=obj):
            with torch.no_grad():
                return obj(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)),
                           torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32)))[2].numpy()

        cut = None
        if p.clip_at_support_plane:
            cut = plane_sdf(*support_plane_in_object_frame(poses[k][0], plane["normal"], plane["offset"]))
        mesh = extract_isosurface(sdf, lo, hi, p.voxel_m, progress=ctx.progress, smoothing_m=p.sdf_smoothing_m,
                                  intersect=cut)
        if mesh is None or len(mesh.faces) == 0:
            ctx.log.warning("object %s: its SDF has no zero level set in its box: no mesh", oid)
            stats[str(oid)] = {"faces": 0}
            continue
        mesh = remove_small_components(mesh, p.min_component_fraction)
        dirs = viewing_directions(poses[k], (lo + hi) / 2, cam, p.colour_views)
        mesh.visual.vertex_colors = np.concatenate(
            [average_radiance_colours(mesh.vertices, dirs, radiance), np.full((len(mesh.vertices), 1), 255, np.uint8)], 1)
        save_mesh(mesh, out / f"object_{oid}.ply", out / f"object_{oid}.glb")
        render_turntable(mesh, out / f"object_{oid}_turntable.png", views=p.turntable_views)
        ext = mesh.bounds[1] - mesh.bounds[0]
        stats[str(oid)] = {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
                           "extent_cm": [round(float(e) * 100, 2) for e in ext], "watertight": bool(mesh.is_watertight),
                           "volume_cm3": round(float(mesh.volume) * 1e6, 2) if mesh.is_watertight else None}
        ctx.log.info("object %s: %d faces, extent %s cm", oid, len(mesh.faces), stats[str(oid)]["extent_cm"])
    ctx.metrics["objects"] = stats


STAGE = Stage(
    name="mesh",
    run=run,
    inputs={"checkpoints": "reconstruct.checkpoints", "proposals": "proposals.proposals"},
    params={"mesh": MeshParams},
    outputs={"meshes": "meshes"},
    description="per-object meshes (marching cubes of the VolSDF, cleaned, radiance-coloured; PLY + GLB + turntable)",
)
