"""A family of generated table scenes (``scene.generator``): one seed draws the objects, where
they stand, the table's texture, the light and the camera.

With ``scene.generator.enabled`` the ``scene`` stage replaces ``scene.objects``, the camera's
position, the table texture and the light direction by what ``scene.generator.seed`` draws, so
``-s scene.generator.seed=N`` names scene N of the family. The objects come from a pool of
pybullet_data's meshes (duck, teddy, mug, lego, soccer ball, a sample of ``random_urdfs``) and
boxes and cylinders of random size, with their own or procedural textures; 1-5 of them movable,
0-2 fixed to the table; placements from touching to far apart. Nothing here reads the default
scene's objects: a generated scene is a new table.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pipeline.params import choice, non_negative, param, positive, share
from stages.sim.object_models import ObjectSpec, load_spec_mesh, pybullet_data_path

# pybullet_data meshes: the file, the rotation that stands it on its base (the duck and the
# teddy lie on their side in their files), whether its own texture is worth keeping, and the
# rolling friction's torque arm (m): a ball with the default 2 mm rolls off the table when poked
MESH_POOL: dict[str, tuple[str, tuple[float, float, float], bool, float]] = {
    "duck": ("duck.obj", (90.0, 0.0, 0.0), True, 0.002),
    "teddy": ("teddy2_VHACD_CHs.obj", (90.0, 0.0, 0.0), False, 0.002),
    "mug": ("objects/mug.obj", (0.0, 0.0, 0.0), False, 0.002),
    "lego": ("lego/lego.obj", (90.0, 0.0, 0.0), False, 0.002),
    "soccerball": ("soccerball.obj", (0.0, 0.0, 0.0), True, 0.02),
}
PRIMITIVES = ("box", "cylinder")
RANDOM_URDFS = "random_urdf"


@dataclass
class GeneratorParams:
    enabled: bool = False  # replace scene.objects, camera position, table texture and light by a drawn scene
    seed: int = non_negative(0)  # scene N of the family
    movable: tuple[int, int] = positive((1, 5))  # fewest, most movable objects (inclusive)
    fixed: tuple[int, int] = non_negative((0, 2))  # fewest, most objects fixed to the table (inclusive)
    # what objects are drawn from: MESH_POOL names, "box", "cylinder", "random_urdf"
    pool: list[str] = param(factory=lambda: [*MESH_POOL, *PRIMITIVES, RANDOM_URDFS],
                            choices=(*MESH_POOL, *PRIMITIVES, RANDOM_URDFS))
    random_urdfs: int = positive(40)  # how many of pybullet_data's 1,000 random_urdfs may be drawn (a fixed sample)
    size_m: tuple[float, float] = positive((0.06, 0.15))  # range of a drawn object's largest extent (m)
    min_extent_m: float = positive(0.03)  # no side thinner than this (m): the pusher must find a face
    model_texture: float = share(0.5)  # how often a mesh with its own texture keeps it (else procedural)
    gap_m: tuple[float, float] = non_negative((0.0, 0.08))  # range of the free space between footprints (m)
    # camera over the table: azimuth about the placement centre (0 deg: the default camera's
    # side, opposite the robot), elevation above the table, distance to the look-at point
    camera_azimuth_deg: tuple[float, float] = param((-45.0, 45.0), ge=-90.0, le=90.0)
    camera_elevation_deg: tuple[float, float] = param((35.0, 60.0), gt=0.0, lt=90.0)
    camera_distance_m: tuple[float, float] = positive((0.65, 0.95))
    light_elevation_deg: tuple[float, float] = param((35.0, 80.0), gt=0.0, le=90.0)
    fixed_shape: str = choice("cylinder", "cylinder", "box", "any")  # what a fixed object is drawn as
    # the most of the placement region the objects' footprint discs (grown by half the gap) may
    # cover; a denser draw loses its last movable objects (random placement jams near 0.5)
    max_cover: float = share(0.3)


@dataclass
class GeneratedScene:
    """What a generator seed draws: the objects (``ObjectSpec``), the camera position and
    look-at point (world, m), the free space between footprints (m), the table texture's
    seed and the light's direction (world, unit, towards the light)."""

    objects: list[ObjectSpec]
    camera_position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    gap_m: float
    table_texture_seed: int
    light_direction: tuple[float, float, float]
    kinds: list[str] = field(default_factory=list)


def _uniform(rng: np.random.Generator, bounds) -> float:
    lo, hi = float(min(bounds)), float(max(bounds))
    return float(rng.uniform(lo, hi)) if hi > lo else lo


def _random_urdf_meshes(count: int) -> list[str]:
    """``count`` of pybullet_data's ``random_urdfs`` meshes, the same sample on every machine."""
    root = pybullet_data_path() / "random_urdfs"
    names = sorted(d.name for d in root.iterdir() if (d / f"{d.name}.obj").is_file())
    picks = np.random.default_rng(20261222).permutation(len(names))[:count]
    return [f"random_urdfs/{names[i]}/{names[i]}.obj" for i in sorted(picks)]


def lying_flat_rpy_deg(mesh: str) -> tuple[float, float, float]:
    """The roll, pitch, yaw (deg) that turns ``mesh``'s thinnest bounding-box axis upright: a
    random_urdfs shape has no base, and one set on its narrow edge rolls off the table."""
    ext = load_spec_mesh(ObjectSpec(name="probe", shape="mesh", mesh=mesh)).extents
    return {0: (0.0, 90.0, 0.0), 1: (90.0, 0.0, 0.0), 2: (0.0, 0.0, 0.0)}[int(np.argmin(ext))]


def _primitive(kind: str, name: str, rng: np.random.Generator, p: GeneratorParams, fixed: bool) -> ObjectSpec:
    big = _uniform(rng, p.size_m)
    if kind == "box":
        size = (big, _uniform(rng, (p.min_extent_m, big)), _uniform(rng, (p.min_extent_m, big)))
    else:
        d = _uniform(rng, (max(p.min_extent_m, 0.4 * big), big))
        size = (d, d, _uniform(rng, (max(p.min_extent_m, 0.6 * d), max(big, 0.6 * d))))
    return ObjectSpec(name=name, shape=kind, size=tuple(round(s, 4) for s in size), texture="procedural",
                      texture_seed=int(rng.integers(0, 10_000)), mass_kg=round(_uniform(rng, (0.1, 0.3)), 3),
                      fixed=fixed)


def _mesh_object(mesh: str, upright, own_texture: bool, rolling: float, name: str, rng: np.random.Generator,
                 p: GeneratorParams) -> ObjectSpec:
    """A movable mesh object scaled so its largest extent is drawn from ``p.size_m`` (and its
    thinnest is at least ``p.min_extent_m`` where the size range allows)."""
    probe = ObjectSpec(name=name, shape="mesh", mesh=mesh, scale=1.0, upright_rpy_deg=upright)
    ext = np.asarray(load_spec_mesh(probe).extents, dtype=float)
    target = _uniform(rng, p.size_m)
    scale = target / float(ext.max())
    if ext.min() * scale < p.min_extent_m:
        scale = min(max(scale, p.min_extent_m / float(ext.min())), max(p.size_m) / float(ext.max()))
    texture = "model" if own_texture and rng.uniform() < p.model_texture else "procedural"
    return ObjectSpec(name=name, shape="mesh", mesh=mesh, scale=round(scale, 5), upright_rpy_deg=upright,
                      texture=texture, texture_seed=int(rng.integers(0, 10_000)),
                      mass_kg=round(_uniform(rng, (0.08, 0.25)), 3), rolling_friction=rolling)


def _draw_movable(kind: str, name: str, rng: np.random.Generator, p: GeneratorParams, urdfs: list[str]) -> ObjectSpec:
    if kind in PRIMITIVES:
        return _primitive(kind, name, rng, p, fixed=False)
    if kind == RANDOM_URDFS:
        mesh = urdfs[int(rng.integers(len(urdfs)))]
        return _mesh_object(mesh, lying_flat_rpy_deg(mesh), False, 0.002, name, rng, p)
    return _mesh_object(*MESH_POOL[kind], name, rng, p)


def region_in_view(position, look_at_xyz, camera, region_min, region_max, top_m: float = 0.1,
                   margin_px: float = 5.0) -> bool:
    """Whether the placement region (world x, y, m), from the table up to ``top_m``, projects
    inside the image of ``camera`` (CameraParams) at ``position`` looking at ``look_at_xyz``."""
    from stages.geometry.camera import PinholeCamera, look_at

    cam = PinholeCamera.from_fov(camera.width, camera.height, camera.fx, camera.fy)
    T_cam_world = np.linalg.inv(look_at(np.asarray(position, float), np.asarray(look_at_xyz, float)))
    corners = np.array([[x, y, z] for x in (region_min[0], region_max[0]) for y in (region_min[1], region_max[1])
                        for z in (0.0, top_m)])
    pts = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    if np.any(pts[:, 2] <= 0):
        return False
    uv = cam.project(pts)
    return bool(np.all(uv >= margin_px) and np.all(uv[:, 0] <= camera.width - margin_px)
                and np.all(uv[:, 1] <= camera.height - margin_px))


def _draw_camera(rng: np.random.Generator, p: GeneratorParams, camera, region_min, region_max) -> tuple[tuple, tuple]:
    """(position, look_at) in the world (m): on the far side of the table from the robot (+x),
    turned by the drawn azimuth about the placement centre, and moved back along its ray (5 %
    at a time) until the whole placement region is in view."""
    az, el = np.radians(_uniform(rng, p.camera_azimuth_deg)), np.radians(_uniform(rng, p.camera_elevation_deg))
    dist = _uniform(rng, p.camera_distance_m)
    centre = np.add(region_min, region_max) / 2
    look = np.array([centre[0], centre[1], 0.0])
    ray = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    for _ in range(40):
        if region_in_view(look + dist * ray, look, camera, region_min, region_max):
            break
        dist *= 1.05
    return tuple(np.round(look + dist * ray, 4).tolist()), tuple(np.round(look, 4).tolist())


def footprint_radius(spec: ObjectSpec) -> float:
    """Radius (m) of the bird's-eye-view disc about the object's centre standing upright."""
    verts = np.asarray(load_spec_mesh(spec).vertices)
    return float(np.max(np.linalg.norm(verts[:, :2], axis=1)))


def _thin_to_fit(objects: list[ObjectSpec], kinds: list[str], gap: float, area_m2: float, p: GeneratorParams,
                 fewest_movable: int) -> tuple[list[ObjectSpec], list[str]]:
    """Drop the last drawn movable objects while the footprints would cover more than
    ``p.max_cover`` of ``area_m2`` (never below ``fewest_movable``, never a fixed one)."""
    radii = [footprint_radius(o) for o in objects]
    while True:
        cover = sum(np.pi * (r + gap / 2) ** 2 for r in radii) / area_m2
        movable = [i for i, o in enumerate(objects) if not o.fixed]
        if cover <= p.max_cover or len(movable) <= fewest_movable:
            return objects, kinds
        i = movable[-1]
        del objects[i], kinds[i], radii[i]


def draw_scene(p: GeneratorParams, camera, region_min=(0.35, -0.3), region_max=(0.75, 0.3)) -> GeneratedScene:
    """Scene ``p.seed`` of the family inside the placement region (world x, y, m), seen by
    ``camera`` (CameraParams: its intrinsics); deterministic: the same seed, the same scene."""
    if not p.pool:
        raise ValueError("scene.generator.pool is empty: name at least one kind of object to draw")
    lo_m, hi_m = sorted(p.movable)
    lo_f, hi_f = sorted(p.fixed)
    rng = np.random.default_rng(p.seed)
    urdfs = _random_urdf_meshes(p.random_urdfs) if RANDOM_URDFS in p.pool else []
    kinds = [str(k) for k in rng.choice(p.pool, size=int(rng.integers(lo_m, hi_m + 1)), replace=True)]
    objects = [_draw_movable(k, f"{k}_{i}", rng, p, urdfs) for i, k in enumerate(kinds)]
    for j in range(int(rng.integers(lo_f, hi_f + 1))):
        shape = p.fixed_shape if p.fixed_shape != "any" else str(rng.choice(PRIMITIVES))
        objects.append(_primitive(shape, f"fixed_{j}", rng, p, fixed=True))
        kinds.append(f"fixed {shape}")
    gap = _uniform(rng, p.gap_m)
    area = float(np.prod(np.subtract(region_max, region_min)))
    objects, kinds = _thin_to_fit(objects, kinds, gap, area, p, min(lo_m, len(kinds)))
    position, look_at = _draw_camera(rng, p, camera, region_min, region_max)
    el = np.radians(_uniform(rng, p.light_elevation_deg))
    az = rng.uniform(-np.pi, np.pi)
    light = (np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el))
    return GeneratedScene(objects, position, look_at, gap, int(rng.integers(0, 10_000)),
                          tuple(round(float(x), 4) for x in light), kinds)


def apply_generator(scene):
    """``scene`` (SceneParams) with the generated objects, camera, gap, table texture and light
    when ``scene.generator.enabled``; ``scene`` itself otherwise."""
    g: GeneratorParams = scene.generator
    if not g.enabled:
        return scene
    pl = scene.placement
    drawn = draw_scene(g, scene.camera, pl.region_min, pl.region_max)
    return dataclasses.replace(
        scene, objects=drawn.objects,
        camera=dataclasses.replace(scene.camera, position=drawn.camera_position, look_at=drawn.look_at),
        placement=dataclasses.replace(pl, min_gap_m=drawn.gap_m),
        table=dataclasses.replace(scene.table, texture_seed=drawn.table_texture_seed),
        light_direction=drawn.light_direction, seed=scene.seed + 7919 * g.seed,
    )

