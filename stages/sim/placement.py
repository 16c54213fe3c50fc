"""Where the scene's objects stand: each object's resting pose on a flat table (found by
letting it settle in pybullet), and seeded non-overlapping positions and yaws inside the
placement region (world x, y in metres, yaw in radians)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from stages.geometry.transforms import rotation_about_z
from stages.sim.object_models import PreparedObject
from stages.sim.world import SceneParams


def place_objects(footprints: list[float], params: SceneParams) -> list[tuple[float, float, float]]:
    """Seeded non-overlapping (x, y, yaw) for objects with the given footprint radii (m)."""
    rng = np.random.default_rng(params.seed)
    lo, hi = np.array(params.placement.region_min), np.array(params.placement.region_max)
    placed: list[tuple[float, float, float]] = []
    for i, radius in enumerate(footprints):
        for _ in range(params.placement.max_tries):
            xy = rng.uniform(lo + radius, hi - radius) if np.all(hi - lo > 2 * radius) else (lo + hi) / 2
            if all(np.hypot(*(xy - np.array(q[:2]))) >= radius + footprints[j] + params.placement.min_gap_m
                   for j, q in enumerate(placed)):
                placed.append((float(xy[0]), float(xy[1]), float(rng.uniform(-np.pi, np.pi))))
                break
        else:
            raise ValueError(
                f"cannot place object {i} (footprint radius {radius:.3f} m) without overlap inside "
                f"scene.placement region {lo.tolist()}..{hi.tolist()} after {params.placement.max_tries} tries; "
                f"enlarge the region, reduce scene.placement.min_gap_m or use fewer objects"
            )
    return placed


def resting_pose(prepared: PreparedObject, timestep_s: float, seconds: float = 2.0) -> tuple[np.ndarray, float, float]:
    """How an object comes to rest on its own on a flat table: (rotation (3, 3), height of
    its origin (m), bird's-eye-view radius around its origin in that pose (m)). Placing
    objects in a resting pose keeps a tipping object from falling onto its neighbour."""
    import pybullet as pb
    import trimesh

    from stages.geometry.transforms import quat_to_matrix

    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=timestep_s, physicsClientId=cid)
        ground = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        pb.createMultiBody(0, ground, physicsClientId=cid)
        uid = pb.loadURDF(str(prepared.urdf), [0, 0, prepared.half_height + 0.001], useFixedBase=prepared.fixed,
                          physicsClientId=cid)
        for _ in range(int(seconds / timestep_s)):
            pb.stepSimulation(physicsClientId=cid)
        pos, quat = pb.getBasePositionAndOrientation(uid, physicsClientId=cid)
    finally:
        pb.disconnect(cid)
    R = quat_to_matrix(np.array(quat))
    R = rotation_about_z(-np.arctan2(R[1, 0], R[0, 0])) @ R  # keep the tilt, drop the yaw
    verts = trimesh.load(prepared.visual_obj, force="mesh", process=False).vertices @ R.T
    return R, float(pos[2]), float(np.max(np.linalg.norm(verts[:, :2], axis=1)))



def place_scene_objects(p: SceneParams, out: Path, progress: Callable[..., Any]) -> list[dict]:
    """Prepare every object of ``p.objects`` under ``out/objects`` (models, URDFs), bring it to
    rest and place it: the ``objects`` entries of ``world.json`` (paths relative to ``out``,
    extents and footprint radius in metres, pose as position and xyzw quaternion)."""
    from stages.geometry.transforms import make_transform
    from stages.sim.object_models import prepare_object
    from stages.sim.world import object_pose_dict

    prepared = [prepare_object(spec, out / "objects") for spec in progress(p.objects, desc="object models", unit="obj")]
    rests = [resting_pose(prep, p.physics.timestep_s) for prep in prepared]
    poses = place_objects([r[2] for r in rests], p)
    objects = []
    for spec, prep, (x, y, yaw), (R_rest, z_rest, _) in zip(p.objects, prepared, poses, rests):
        T = make_transform(rotation_about_z(yaw) @ R_rest, [x, y, z_rest + 0.001])
        objects.append({
            "name": spec.name,
            "urdf": str(prep.urdf.relative_to(out)),
            "model": str(prep.visual_obj.relative_to(out)),
            "fixed": spec.fixed,
            "extents_m": prep.extents,
            "footprint_radius_m": prep.footprint_radius,
            **object_pose_dict(T),
        })
    return objects


def place_world_objects(scene: SceneParams, out: Path, progress: Callable[..., Any],
                        log) -> tuple[SceneParams, list[dict]]:
    """``place_scene_objects``; for a generated scene (``scene.generator.enabled``) it drops
    the last movable object while they cannot be placed (never below ``generator.movable``'s
    fewest, never a fixed one). (The scene as placed, its ``world.json`` objects); placement's
    error when even the fewest do not fit."""
    import dataclasses
    import shutil

    if not scene.generator.enabled:
        return scene, place_scene_objects(scene, out, progress)
    log.info("generated scene %d: %s", scene.generator.seed, ", ".join(o.name for o in scene.objects))
    fewest = min(scene.generator.movable)
    while True:
        try:
            return scene, place_scene_objects(scene, out, progress)
        except ValueError as exc:
            movable = [i for i, o in enumerate(scene.objects) if not o.fixed]
            if len(movable) <= fewest:
                raise ValueError(f"generated scene {scene.generator.seed}: {exc}") from exc
            dropped = scene.objects[movable[-1]]
            log.warning("generated scene %d: %s does not fit, dropped (%s)", scene.generator.seed, dropped.name, exc)
            shutil.rmtree(out / "objects" / dropped.name, ignore_errors=True)
            scene = dataclasses.replace(scene, objects=[o for o in scene.objects if o is not dropped])
