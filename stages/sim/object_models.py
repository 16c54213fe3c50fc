"""Object models for the simulated table: textured meshes in their own frame, and URDFs.

Each object is prepared once by the ``scene`` stage: its mesh is rotated upright, centred
(the object frame's origin is the centre of its bounding box, which is also where the URDF
puts the centre of mass), given a texture (optical flow needs texture), and written as
OBJ + MTL + PNG with a URDF whose inertia comes from the mesh. The same OBJ is the
ground-truth model the evaluation compares reconstructions with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.params import choice, non_negative, positive
from stages.geometry.transforms import make_transform


@dataclass
class ObjectSpec:
    """One object of a scene (config ``scene.objects[i]``)."""

    name: str = "object"
    shape: Literal["mesh", "box", "cylinder"] = choice("mesh", "mesh", "box", "cylinder")
    mesh: str = ""  # OBJ path, absolute or relative to pybullet_data
    scale: float = positive(1.0)
    upright_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # makes the mesh stand on +z
    size: tuple[float, float, float] = positive((0.1, 0.1, 0.1))  # box extents, or cylinder (d, d, h), metres
    texture: Literal["model", "procedural"] = choice("procedural", "model", "procedural")
    texture_seed: int = non_negative(0)
    mass_kg: float = positive(0.15)
    friction: float = non_negative(0.5)
    # torque arms (m) of the contact's rolling and spinning friction, pybullet's. Too little
    # rolling friction leaves a round-bottomed object (the duck) rocking and turning at rest,
    # untouched, a drift no real object has and no tracker can see
    rolling_friction: float = non_negative(0.002)
    spinning_friction: float = non_negative(0.001)
    fixed: bool = False  # fixed to the table: poking must prune it


@dataclass
class PreparedObject:
    name: str
    urdf: Path
    visual_obj: Path
    fixed: bool
    half_height: float  # origin height above the table when standing, metres
    footprint_radius: float  # radius of the bird's-eye-view circle around the origin, metres
    extents: list[float] = field(default_factory=list)


def pybullet_data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def _rpy_matrix(rpy_deg) -> np.ndarray:
    r, p, y = np.radians(rpy_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def procedural_texture(seed: int, size: int = 512) -> np.ndarray:
    """A colourful, high-contrast RGB texture (size, size, 3) uint8: blobs, stripes, speckle."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    img = np.zeros((size, size, 3))
    base = rng.uniform(0.2, 0.8, 3)
    img[:] = base
    for _ in range(40):
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.02, 0.12)
        color = rng.uniform(0, 1, 3)
        w = np.exp(-(((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r**2)))
        img = img * (1 - w[..., None]) + color * w[..., None]
    freq, angle = rng.uniform(8, 20), rng.uniform(0, np.pi)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * freq * (xx * np.cos(angle) + yy * np.sin(angle)))
    img *= 0.75 + 0.25 * stripes[..., None]
    img += rng.normal(0, 0.06, img.shape)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _triplanar_uv(mesh):
    """Unmerge ``mesh`` and give each face UVs by projecting along its dominant normal axis."""
    import trimesh

    mesh = mesh.copy()
    mesh.unmerge_vertices()
    verts = mesh.vertices
    lo, hi = verts.min(0), verts.max(0)
    ext = np.maximum(hi - lo, 1e-6)
    uv = np.zeros((len(verts), 2))
    axes = np.argmax(np.abs(mesh.face_normals), axis=1)
    for f, axis in zip(mesh.faces, axes):
        a, b = [i for i in range(3) if i != axis]
        uv[f, 0] = (verts[f, a] - lo[a]) / ext[a]
        uv[f, 1] = (verts[f, b] - lo[b]) / ext[b]
    return trimesh.Trimesh(vertices=verts, faces=mesh.faces, process=False), uv


def load_spec_mesh(spec: ObjectSpec):
    """The spec's mesh, upright and centred on its bounding box (trimesh.Trimesh)."""
    import trimesh

    if spec.shape == "box":
        mesh = trimesh.creation.box(extents=spec.size)
    elif spec.shape == "cylinder":
        mesh = trimesh.creation.cylinder(radius=spec.size[0] / 2, height=spec.size[2], sections=48)
    else:
        path = Path(spec.mesh)
        if not path.is_absolute():
            path = pybullet_data_path() / path
        if not path.is_file():
            raise FileNotFoundError(f"object '{spec.name}': mesh file {path} does not exist")
        mesh = trimesh.load(path, force="mesh", process=False)
        mesh.apply_scale(spec.scale)
    mesh.apply_transform(make_transform(_rpy_matrix(spec.upright_rpy_deg)))
    centre = (mesh.bounds[0] + mesh.bounds[1]) / 2
    mesh.apply_translation(-centre)
    return mesh


def prepare_object(spec: ObjectSpec, out_dir: Path) -> PreparedObject:
    """Write ``<out_dir>/<name>/{model.obj, model.mtl, texture.png, model.urdf}``."""
    import trimesh

    d = Path(out_dir) / spec.name
    d.mkdir(parents=True, exist_ok=True)
    mesh = load_spec_mesh(spec)
    if (spec.texture == "model" and isinstance(mesh.visual, trimesh.visual.TextureVisuals)
            and mesh.visual.uv is not None):
        image = mesh.visual.material.image
        textured = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        uv = np.asarray(mesh.visual.uv)
        texture = np.asarray(image.convert("RGB"))
    else:
        textured, uv = _triplanar_uv(mesh)
        texture = procedural_texture(spec.texture_seed)
    _write_textured_obj(d, textured.vertices, textured.faces, uv, texture)
    hull = trimesh.Trimesh(mesh.vertices, mesh.faces).convex_hull
    inertia = hull.moment_inertia / max(hull.mass, 1e-12) * spec.mass_kg if hull.volume > 0 else np.eye(3) * 1e-4
    (d / "model.urdf").write_text(_object_urdf(spec, inertia))
    ext = (mesh.bounds[1] - mesh.bounds[0]).tolist()
    radius = float(np.max(np.linalg.norm(mesh.vertices[:, :2], axis=1)))
    return PreparedObject(spec.name, d / "model.urdf", d / "model.obj", spec.fixed, float(-mesh.bounds[0][2]), radius,
                          ext)


def _write_textured_obj(d: Path, vertices, faces, uv, texture: np.ndarray) -> None:
    """OBJ with one UV per vertex (faces reference both by the same index), MTL and PNG."""
    from PIL import Image

    Image.fromarray(texture).save(d / "texture.png")
    (d / "model.mtl").write_text("newmtl textured\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd texture.png\n")
    lines = ["# object model in its own frame (metres)", "mtllib model.mtl", "o model"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines.append("usemtl textured")
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    (d / "model.obj").write_text("\n".join(lines) + "\n")


def _object_urdf(spec: ObjectSpec, inertia: np.ndarray) -> str:
    m = inertia
    moments = (f'ixx="{m[0, 0]:.6g}" ixy="{m[0, 1]:.6g}" ixz="{m[0, 2]:.6g}" '
               f'iyy="{m[1, 1]:.6g}" iyz="{m[1, 2]:.6g}" izz="{m[2, 2]:.6g}"')
    if spec.shape == "box":
        collision = f'<box size="{spec.size[0]} {spec.size[1]} {spec.size[2]}"/>'
    elif spec.shape == "cylinder":
        collision = f'<cylinder radius="{spec.size[0] / 2}" length="{spec.size[2]}"/>'
    else:
        collision = '<mesh filename="model.obj" scale="1 1 1"/>'
    return f"""<?xml version="1.0"?>
<robot name="{spec.name}">
  <link name="base">
    <contact>
      <lateral_friction value="{spec.friction}"/>
      <rolling_friction value="{spec.rolling_friction}"/>
      <spinning_friction value="{spec.spinning_friction}"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{spec.mass_kg}"/>
      <inertia {moments}/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="model.obj" scale="1 1 1"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>{collision}</geometry>
    </collision>
  </link>
</robot>
"""
