"""Pictures of the planned grasps: each of the best grasps a row of turntable views of the
mesh with the gripper at the grasp (pads at their approach gap, contacts as red beads),
the world's up vertical."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.grasping.gripper import ParallelJawGripper
from stages.grasping.planner import Grasp

GRIPPER_RGBA = (70, 110, 200, 255)
CONTACT_RGBA = (220, 30, 30, 255)
CONTACT_RADIUS_M = 0.004


def _coloured(mesh, rgba) -> object:
    m = mesh.copy()
    m.visual.vertex_colors = np.tile(np.asarray(rgba, dtype=np.uint8), (len(m.vertices), 1))
    return m


def upright_rotation(up: np.ndarray) -> np.ndarray:
    """(4, 4) a rotation taking ``up`` (3,) unit to +z (the turntable's vertical)."""
    import trimesh

    return trimesh.geometry.align_vectors(np.asarray(up, dtype=np.float64), [0.0, 0.0, 1.0])


def grasp_scene_mesh(mesh, grasp: Grasp, gripper: ParallelJawGripper):
    """One mesh (object frame): ``mesh`` with the gripper's parts at ``grasp`` and its contacts."""
    import trimesh

    parts = [_coloured(m, GRIPPER_RGBA) for m in gripper.meshes(grasp.open_m)]
    for part in parts:
        part.apply_transform(grasp.T_object_grasp)
    beads = []
    for c in grasp.contacts:
        bead = _coloured(trimesh.creation.icosphere(subdivisions=1, radius=CONTACT_RADIUS_M), CONTACT_RGBA)
        bead.apply_translation(c)
        beads.append(bead)
    obj = mesh if mesh.visual.kind == "vertex" else _coloured(mesh, (160, 160, 160, 255))
    return trimesh.util.concatenate([obj, *parts, *beads])


def write_grasp_preview(mesh, grasps: list[Grasp], up: np.ndarray, gripper: ParallelJawGripper, path: Path,
                        views: int = 4, size: int = 200) -> None:
    """A PNG of ``grasps`` (the first rows of it) on ``mesh``: one row of ``views`` turntable
    views each; the bare mesh alone if there are none."""
    from PIL import Image

    from stages.meshing.extraction import turntable_strip

    R = upright_rotation(up)
    rows = []
    for grasp in grasps or [None]:
        scene = mesh.copy() if grasp is None else grasp_scene_mesh(mesh, grasp, gripper)
        scene.apply_transform(R)
        rows.append(turntable_strip(scene, views=views, size=size, elevation_deg=35.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)
