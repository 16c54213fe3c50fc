"""The meshing's params (config key ``mesh``): marching cubes, clean-up, colours and the cut
at the support plane. Units: metres."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.params import non_negative, positive, share


@dataclass
class MeshParams:
    """``stages.meshing.object_meshes.mesh_objects``: one mesh per object of the trained scene."""

    voxel_m: float = positive(0.001)  # marching-cubes grid step (m)
    min_component_fraction: float = share(0.1)  # pieces smaller than this share of the largest's diagonal go
    colour_views: int = positive(32)  # viewing directions (input frames) averaged for the vertex colours
    turntable_views: int = positive(8)  # renders side by side in each object's turntable preview
    # cut the SDF at the table plane (proposals' plane.json) as it lies in the object frame at
    # the first kept frame: nothing of an object standing on the table is below it
    clip_at_support_plane: bool = True
    # standard deviation (m) of a Gaussian filter of the sampled SDF before marching cubes
    # (0 = none, the paper's). The grids' trilinear interpolation changes the SDF's gradient
    # from cell to cell, which facets flat faces; 1 mm is half the default grids' finest cell
    sdf_smoothing_m: float = non_negative(0.001)
