"""Stage ``mesh``: each object's surface from its trained VolSDF.

Marching cubes of the SDF over the object's box at ``voxel_m`` (the sampled SDF smoothed by a
Gaussian of ``sdf_smoothing_m`` first, against the grid encoding's facets), small disconnected pieces
removed (pymeshlab), vertex colours = the radiance averaged over the viewing directions of
the input frames (the paper). PLY and GLB in the object frame, a turntable preview each
(``stages.meshing.object_meshes``).

Not in the paper: the SDF is cut by the support plane (``clip_at_support_plane``). At the first
kept frame, which defines the object frame, the object stood on the table, so none of it lies
below the table plane there. The cameras never see an object's underside, and the sparsity
loss spares a band just below the table (``reconstruct.losses.sparsity_behind_band_m``), so
without the cut each bottom closes wherever the SDF happens to, often below the table.
"""

from __future__ import annotations

from pipeline import Stage
from stages.meshing.params import MeshParams


def run(ctx) -> None:
    import json

    from stages.meshing.object_meshes import mesh_objects

    p: MeshParams = ctx.params.mesh
    plane = json.loads((ctx.inputs["proposals"] / "plane.json").read_text())
    ctx.metrics["objects"] = mesh_objects(ctx.inputs["checkpoints"], plane, ctx.outputs["meshes"], p, ctx.progress,
                                          ctx.log)


STAGE = Stage(
    name="mesh",
    run=run,
    inputs={"checkpoints": "reconstruct.checkpoints", "proposals": "proposals.proposals"},
    params={"mesh": MeshParams},
    outputs={"meshes": "meshes"},
    description="per-object meshes (marching cubes of the VolSDF, cleaned, radiance-coloured; PLY + GLB + turntable)",
)
