"""Ranked parallel-jaw grasps on one object's mesh, in the object frame.

Antipodal contact pairs (``stages.grasping.antipodal``) within the stroke are scored by their
epsilon quality (``stages.grasping.grasp_quality``) and taken best first. For each pair the
gripper is turned about its closing axis through ``approaches`` directions; those within
``max_tilt_deg`` of straight down (the world's down in the object frame, from the object's
first tracked pose) are tried most downward first, and the first whose gripper (pads opened
``clearance_m`` beyond the contacts, palm and fingers swept along the last ``approach_m``
of the approach) holds none of the object's surface points and stays above the table is the
pair's grasp (the paper picks the one orienting downward). A grasp too like one already
kept (``distinct_m``, ``distinct_deg``) is dropped. An object with no grasp gets the reason.

The table is the plane through the mesh's lowest point along up: the meshes are cut at the
support plane, where the object stood at its first tracked frame.

Units: metres; angles in degrees in the output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.grasping.antipodal import antipodal_pairs, narrowest_width_m
from stages.grasping.grasp_quality import mass_centre, pair_qualities
from stages.grasping.gripper import ParallelJawGripper, points_inside
from stages.grasping.params import GraspPlanParams


@dataclass(eq=False)  # compared by identity: its arrays have no single truth value
class Grasp:
    """``T_object_grasp`` (4, 4) the grasp frame G (``stages.grasping.gripper``) in the object
    frame; ``width_m`` the contacts' distance, ``open_m`` the pads' gap on approach, ``quality``
    the epsilon quality, ``tilt_deg`` the approach's angle from straight down, ``contacts``
    (2, 3) the contact points (object frame)."""

    T_object_grasp: np.ndarray
    width_m: float
    open_m: float
    quality: float
    tilt_deg: float
    contacts: np.ndarray

    def to_json(self) -> dict:
        return {"T_object_grasp": np.round(self.T_object_grasp, 6).tolist(), "width_m": round(self.width_m, 5),
                "open_m": round(self.open_m, 5), "quality": round(self.quality, 5),
                "tilt_deg": round(self.tilt_deg, 2), "contacts": np.round(self.contacts, 5).tolist()}


@dataclass
class GraspPlan:
    """An object's grasps (best first), the counts each test left, and why there is none."""

    grasps: list[Grasp]
    counts: dict
    up: np.ndarray
    table_height_m: float
    reason: str | None = None
    pairs_tried: int = 0


def approach_frames(axis: np.ndarray, down: np.ndarray, count: int, max_tilt_deg: float) -> np.ndarray:
    """(K, 3, 3) rotations [x y z] with x = ``axis`` (3,) unit and z an approach direction
    perpendicular to it: the most downward one (towards ``down`` (3,) unit) and ``count``
    evenly spaced about the axis, those within ``max_tilt_deg`` of ``down``, most downward first."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(axis, helper)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(axis, b1)
    angles = 2 * np.pi * np.arange(count) / count
    z = np.cos(angles)[:, None] * b1 + np.sin(angles)[:, None] * b2
    best = down - (down @ axis) * axis
    if np.linalg.norm(best) > 1e-9:
        z = np.vstack([best / np.linalg.norm(best), z])
    cos_tilt = z @ down
    keep = np.flatnonzero(cos_tilt >= np.cos(np.radians(max_tilt_deg)) - 1e-12)
    keep = keep[np.argsort(-cos_tilt[keep])]
    z = z[keep]
    x = np.broadcast_to(axis, z.shape)
    return np.stack([x, np.cross(z, x), z], axis=2)


class _Checker:
    """The gripper against one object: its surface points and the table, in the object frame."""

    def __init__(self, mesh, gripper: ParallelJawGripper, up: np.ndarray, p: GraspPlanParams):
        import trimesh

        self.gripper, self.p, self.up = gripper, p, up
        pts, _ = trimesh.sample.sample_surface(mesh, int(p.collision_points), seed=int(p.seed) + 1)
        self.points = np.vstack([pts, np.asarray(mesh.vertices)[:: max(1, len(mesh.vertices) // 500)]])
        self.table_height = float((np.asarray(mesh.vertices) @ up).min())

    def first_free(self, frames: np.ndarray, centre: np.ndarray, open_m: float) -> int:
        """The index of the first of ``frames`` (K, 3, 3) at which the gripper, centred at
        ``centre`` (3,) with the pads ``open_m`` apart, is clear of the object and the table; -1 if none."""
        halfspaces = self.gripper.halfspaces(open_m, self.p.approach_m)
        final = np.vstack(self.gripper.part_vertices(open_m))
        for k, R in enumerate(frames):
            lowest = float((final @ R.T @ self.up).min()) + float(centre @ self.up)
            if lowest < self.table_height + self.p.table_clearance_m:
                continue
            if not points_inside((self.points - centre) @ R, halfspaces, self.p.collision_margin_m).any():
                return k
        return -1


def _distinct(grasp: Grasp, kept: list[Grasp], p: GraspPlanParams) -> bool:
    for other in kept:
        near = np.linalg.norm(grasp.T_object_grasp[:3, 3] - other.T_object_grasp[:3, 3]) < p.distinct_m
        cos = abs(float(grasp.T_object_grasp[:3, 0] @ other.T_object_grasp[:3, 0]))
        if near and cos > np.cos(np.radians(p.distinct_deg)):
            return False
    return True


def no_grasp_reason(mesh, pairs, counts: dict, max_width_m: float) -> str:
    """Why ``mesh`` has no grasp, from the counts the tests left."""
    if counts.get("in_stroke", 0) == 0:
        narrowest = narrowest_width_m(mesh)
        if narrowest > max_width_m:
            return (f"too wide for the gripper: {narrowest * 100:.1f} cm across at its narrowest, the stroke less "
                    f"the clearance is {max_width_m * 100:.1f} cm")
        return f"no antipodal contact pair within the friction cone and the stroke ({counts})"
    if counts.get("force_closure", 0) == 0:
        return f"no contact pair in force closure of {len(pairs)} antipodal ones"
    return (f"every approach within the tilt limit collides with the object or the table "
            f"({counts['force_closure']} force-closure pairs tried)")


def plan_grasps(mesh, up: np.ndarray, gripper: ParallelJawGripper, p: GraspPlanParams) -> GraspPlan:
    """The ranked grasps of ``mesh`` (trimesh.Trimesh, object frame, metres) for ``gripper``,
    the world's up being ``up`` (3,) in the object frame. See the module's docstring."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    max_width = min(p.stroke_m, gripper.stroke_m) - 2 * p.clearance_m
    pairs = antipodal_pairs(mesh, p.samples, p.friction, p.min_width_m, max_width, p.seed, p.cone_rays, p.max_pairs)
    counts = dict(pairs.counts)
    centre = mass_centre(mesh)
    scale = float(np.linalg.norm(np.asarray(mesh.vertices) - centre, axis=1).max())
    quality = pair_qualities(pairs.p, pairs.q, pairs.normal_p, pairs.normal_q, centre, p.friction, p.cone_edges,
                             p.torsion_m, scale)
    counts["force_closure"] = int((quality > 0).sum())
    checker = _Checker(mesh, gripper, up, p)
    kept: list[Grasp] = []
    tried = 0
    for i in np.argsort(-quality, kind="stable"):
        if quality[i] <= 0 or len(kept) >= p.max_grasps:
            break
        tried += 1
        axis, c = pairs.axis[i], (pairs.p[i] + pairs.q[i]) / 2
        frames = approach_frames(axis, -up, p.approaches, p.max_tilt_deg)
        open_m = min(float(pairs.width_m[i]) + 2 * p.clearance_m, gripper.stroke_m)
        k = checker.first_free(frames, c, open_m) if len(frames) else -1
        if k < 0:
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = frames[k], c
        tilt = float(np.degrees(np.arccos(np.clip(frames[k][:, 2] @ -up, -1.0, 1.0))))
        grasp = Grasp(T, float(pairs.width_m[i]), open_m, float(quality[i]), tilt, np.stack([pairs.p[i], pairs.q[i]]))
        if _distinct(grasp, kept, p):
            kept.append(grasp)
    counts["collision_free"] = len(kept)
    reason = None if kept else no_grasp_reason(mesh, pairs, counts, max_width)
    return GraspPlan(grasps=kept, counts=counts, up=up, table_height_m=checker.table_height, reason=reason,
                     pairs_tried=tried)
