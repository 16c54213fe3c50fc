"""The parallel-jaw gripper: the Schunk WSG 50-110 that pybullet_data ships (``gripper/``), its
own meshes as convex parts placed in the grasp frame.

Grasp frame G: origin at the grasp centre, midway between the finger pads' inner faces and
at the pads' middle; z the approach direction (from the palm towards the object); x the
closing axis (the left finger on -x, the right on +x); y = z x x. The WSG's frame W (its
SDF's ``base_link``, the flange at z = 0, the fingers along +z) is G moved back along z by
``PAD_CENTRE_Z_M``: ``T_G_W`` is a translation by (0, 0, -PAD_CENTRE_Z_M).

Each finger is its guide (``GUIDE_WSG50_110.stl``) and its finger (``WSG-FMF.stl``), the
finger cut at ``FINGER_CUT_Z_M`` into its slanted root and its pad so that each piece's
convex hull stays close to it. Collision tests use the parts' hulls as half-space
equations. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

# The SDF's (``wsg50_one_motor_gripper_new_free_base.sdf``) placement of the left finger
# link in W at its joint's zero, and of the guide and finger meshes in that link (m).
LEFT_FINGER_LINK_M = np.array([-0.055, 0.0, 0.06])
GUIDE_IN_LINK_Z_M = -0.06
FINGER_IN_LINK_Z_M = -0.037
MESH_SCALE = 0.001  # the finger meshes are in mm; the base mesh is in m
# W height (m) of the pads' middle: the pad spans W z 0.133-0.1535 (the finger's last 20 mm)
PAD_CENTRE_Z_M = 0.143
FINGER_CUT_Z_M = 0.1225  # W height between the finger's slanted root and its straight pad
STROKE_M = 0.110  # the WSG 50-110's stroke: the widest gap between the pads
MAX_OPEN_M = 0.124  # the widest the model's finger joints open (their SDF limit: 10 mm outwards each)


def wsg50_mesh_dir() -> Path:
    """pybullet_data's ``gripper/meshes`` folder (the WSG 50's STL files)."""
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / "gripper" / "meshes"
    if not (path / "WSG-FMF.stl").is_file():
        raise FileNotFoundError(f"the WSG 50 meshes are not in {path}: pybullet_data is incomplete")
    return path


@dataclass
class GripperPart:
    """One convex piece: ``vertices`` (N, 3) in G at the reference gap, ``side`` -1 (left
    finger), 0 (palm) or +1 (right finger), ``mesh`` the piece's own trimesh mesh (G, ref gap)."""

    name: str
    vertices: np.ndarray
    side: int
    mesh: object


@dataclass
class ParallelJawGripper:
    """The gripper's parts in G with the pads ``ref_gap_m`` apart; ``stroke_m`` the widest gap."""

    parts: list[GripperPart]
    ref_gap_m: float
    stroke_m: float
    _reference_hulls: dict = field(default_factory=dict, repr=False)  # sweep -> the hulls at the reference gap

    def shift_m(self, part: GripperPart, gap_m: float) -> np.ndarray:
        """(3,) the move of ``part`` from the reference gap to ``gap_m``."""
        return np.array([part.side * (gap_m - self.ref_gap_m) / 2.0, 0.0, 0.0])

    def part_vertices(self, gap_m: float, sweep_m: float = 0.0) -> list[np.ndarray]:
        """Each part's hull vertices (N, 3) in G with the pads ``gap_m`` apart; with
        ``sweep_m`` > 0 also the same vertices ``sweep_m`` back along -z: the volume the part
        passes through on its straight approach (the hull of both ends)."""
        out = []
        for part in self.parts:
            v = part.vertices + self.shift_m(part, gap_m)
            out.append(np.concatenate([v, v - [0.0, 0.0, sweep_m]]) if sweep_m > 0 else v)
        return out

    def halfspaces(self, gap_m: float, sweep_m: float = 0.0) -> list[np.ndarray]:
        """Each part's convex hull (swept ``sweep_m`` back, see :meth:`part_vertices`) as (F, 4)
        rows (n, d): a point x is inside when n.x + d <= 0 for every row (n unit). The hulls
        are computed once per sweep at the reference gap; another gap only moves each finger's
        hull along x, (n, d) -> (n, d - n.s)."""
        from scipy.spatial import ConvexHull

        key = float(sweep_m)
        if key not in self._reference_hulls:
            self._reference_hulls[key] = [ConvexHull(v).equations for v in self.part_vertices(self.ref_gap_m, key)]
        return [np.column_stack([eq[:, :3], eq[:, 3] - eq[:, :3] @ self.shift_m(part, gap_m)])
                for eq, part in zip(self._reference_hulls[key], self.parts)]

    def meshes(self, gap_m: float) -> list:
        """The parts' meshes (trimesh, G) with the pads ``gap_m`` apart, for pictures."""
        out = []
        for part in self.parts:
            m = part.mesh.copy()
            m.apply_translation(self.shift_m(part, gap_m))
            out.append(m)
        return out


def points_inside(points: np.ndarray, halfspaces: list[np.ndarray], margin_m: float = 0.0) -> np.ndarray:
    """(..., N) bool: which of ``points`` (..., N, 3) lie inside any of the convex ``halfspaces``
    (each (F, 4), see :meth:`ParallelJawGripper.halfspaces`) grown by ``margin_m``."""
    inside = np.zeros(points.shape[:-1], dtype=bool)
    for eq in halfspaces:
        inside |= np.all(points @ eq[:, :3].T + eq[:, 3] <= margin_m, axis=-1)
    return inside


def _pieces(mesh, cut_z: float | None) -> list:
    """``mesh``'s faces split by whether their centre lies below or above height ``cut_z``
    (None: whole), each side a mesh of its own (open along the cut: the hulls close them)."""
    if cut_z is None:
        return [mesh]
    below = mesh.triangles_center[:, 2] < cut_z
    return [mesh.submesh([np.flatnonzero(side)], append=True) for side in (below, ~below) if side.any()]


@lru_cache(maxsize=4)
def load_wsg50(stroke_m: float = STROKE_M) -> ParallelJawGripper:
    """The WSG 50-110 from pybullet_data's meshes, in G (see the module's docstring), the
    reference gap that of the SDF's finger joints at zero. Loaded once per stroke and shared:
    treat it as read-only."""
    import trimesh

    if not 0.0 < stroke_m <= MAX_OPEN_M:
        raise ValueError(f"a WSG 50 stroke of {stroke_m} m is outside (0, {MAX_OPEN_M}]")
    d = wsg50_mesh_dir()
    to_g = np.array([0.0, 0.0, -PAD_CENTRE_Z_M])
    left = []
    for name, z_in_link, cut in (("guide", GUIDE_IN_LINK_Z_M, None), ("finger", FINGER_IN_LINK_Z_M, FINGER_CUT_Z_M)):
        m = trimesh.load(d / ("GUIDE_WSG50_110.stl" if name == "guide" else "WSG-FMF.stl"), force="mesh")
        m.apply_scale(MESH_SCALE)
        m.apply_translation(LEFT_FINGER_LINK_M + [0.0, 0.0, z_in_link])
        left += [(f"{name}_{i}", piece) for i, piece in enumerate(_pieces(m, cut))]
    ref_gap = -2.0 * max(float(p.vertices[:, 0].max()) for _, p in left)
    palm = trimesh.load(d / "WSG50_110.stl", force="mesh")
    parts = [GripperPart("palm", np.asarray(palm.convex_hull.vertices) + to_g, 0, palm.copy())]
    parts[0].mesh.apply_translation(to_g)
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    for side, label in ((-1, "left"), (1, "right")):
        for name, piece in left:
            m = piece.copy()
            if side > 0:
                m.apply_transform(mirror)
                m.invert()
            m.apply_translation(to_g)
            parts.append(GripperPart(f"{label}_{name}", np.asarray(m.convex_hull.vertices), side, m))
    return ParallelJawGripper(parts=parts, ref_gap_m=ref_gap, stroke_m=float(stroke_m))
