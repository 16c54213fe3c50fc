"""Offscreen rendering of vertex-coloured meshes (pyrender on EGL): colour, depth, each
object's full silhouette and the visible parts, for a camera of intrinsics K in the OpenCV
convention.

The vertex colours of the reconstructed meshes are the radiance the recording saw, shading
included, so the colour pass shows them as they are (``RenderFlags.FLAT``). A
:class:`DirectionalLight` adds Lambertian shading of a light from a direction as a
multiplicative factor on that radiance, from a second pass of the same meshes in white.

Poses are ``T_cam_obj`` (4, 4), metres, OpenCV camera axes (x right, y down, z forward). The
scene's world frame is that camera frame; the pyrender camera (looking down -z, y up) sits in
it at ``diag(1, -1, -1, 1)``. pyrender samples pixel i at window coordinate i + 0.5, so its
principal point is K's + 0.5 (OpenCV's pixel i is centred at u = i).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class DirectionalLight:
    """A light shining along ``direction`` (3,) in the camera frame (towards the scene; +z is
    the viewing direction), mixed as ``ambient + (1 - ambient) * n.l``-like shading, normalised
    so the object's mean brightness stays about the same."""

    direction: np.ndarray
    ambient: float = 0.6


@dataclass
class RenderResult:
    """One render of size S x S.

    ``colour`` (S, S, 3) uint8, premultiplied by ``alpha`` (nothing = black); ``alpha`` (S, S)
    float32 in [0, 1] (soft at the silhouettes' edges, from multisampling); ``depth`` (S, S)
    float32 metres along the optical axis, 0 where nothing; ``masks`` obj_id -> (S, S) bool,
    each object's full silhouette (as if alone); ``visible`` obj_id -> (S, S) bool, its
    visible part; ``labels`` (S, S) int32, the id of the object seen at each pixel, -1 none.
    Depth, masks and labels are sampled at the pixel centres; ``alpha`` > 0.5 agrees with
    them but at the edges.
    """

    colour: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    masks: dict[int, np.ndarray] = field(default_factory=dict)
    visible: dict[int, np.ndarray] = field(default_factory=dict)
    labels: np.ndarray | None = None


def _primitive_mesh(mesh, colours: np.ndarray | None):
    """A pyrender.Mesh of a trimesh mesh with per-vertex ``colours`` (V, 4) floats in [0, 1]
    (white if None) and an opaque, non-metallic, fully rough material."""
    import pyrender

    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0,
                                                  roughnessFactor=1.0, alphaMode="OPAQUE")
    if colours is None:
        colours = np.ones((len(mesh.vertices), 4))
    prim = pyrender.Primitive(positions=np.asarray(mesh.vertices, np.float32),
                              normals=np.asarray(mesh.vertex_normals, np.float32),
                              color_0=np.asarray(colours, np.float32), indices=np.asarray(mesh.faces, np.uint32),
                              material=material, mode=pyrender.constants.GLTF.TRIANGLES)
    return pyrender.Mesh([prim])


def vertex_colours(mesh) -> np.ndarray:
    """(V, 4) float RGBA in [0, 1] of a trimesh mesh's vertex colours (mid grey if it has none)."""
    visual = mesh.visual
    if visual is not None and visual.kind == "texture":
        visual = visual.to_color()
    if visual is None or visual.kind is None:
        grey = np.full((len(mesh.vertices), 4), 0.5)
        grey[:, 3] = 1.0
        return grey
    rgba = np.asarray(visual.vertex_colors, dtype=np.float64) / 255.0
    rgba[:, 3] = 1.0
    return rgba


def simplified(mesh, max_faces: int):
    """``mesh`` (trimesh.Trimesh with vertex colours) with at most ``max_faces`` faces:
    MeshLab's quadric edge collapse (pymeshlab), the surviving vertices keeping their colours;
    the mesh itself if it has no more. A crop of a few hundred pixels shows no detail that
    finer meshes would add, and the renderer's time grows with the faces."""
    import pymeshlab
    import trimesh

    if len(mesh.faces) <= max_faces:
        return mesh
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices, np.float64),
                               face_matrix=np.asarray(mesh.faces, np.int32), v_color_matrix=vertex_colours(mesh)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(max_faces), preservenormal=True)
    small = ms.current_mesh()
    rgba = np.clip(small.vertex_color_matrix() * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgba[:, 3] = 255
    return trimesh.Trimesh(small.vertex_matrix(), small.face_matrix(), vertex_colors=rgba, process=False)


class MeshRenderer:
    """Renders any subset of ``meshes`` ({obj_id: trimesh.Trimesh}, object frame, metres,
    vertex colours) into ``size`` x ``size`` images. Use as a context manager, or call
    :meth:`delete` to free the OpenGL context."""

    def __init__(self, meshes: dict, size: int, znear: float = 0.01, zfar: float = 20.0):
        import pyrender

        self.size = int(size)
        self._renderer = pyrender.OffscreenRenderer(self.size, self.size)
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=znear, zfar=zfar)
        self._scene.add(self._camera, pose=_CV_TO_GL)
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4))
        self._nodes: dict[int, object] = {}
        self._white: dict[int, object] = {}
        for obj_id, mesh in meshes.items():
            self._nodes[int(obj_id)] = self._scene.add(_primitive_mesh(mesh, vertex_colours(mesh)))
            self._white[int(obj_id)] = self._scene.add(_primitive_mesh(mesh, None))

    # -- lifetime ------------------------------------------------------------------------

    def delete(self) -> None:
        """Free the OpenGL context (the renderer is unusable afterwards)."""
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> "MeshRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.delete()

    # -- passes --------------------------------------------------------------------------

    def _set_camera(self, K: np.ndarray) -> None:
        K = np.asarray(K, dtype=np.float64)
        self._camera.fx, self._camera.fy = float(K[0, 0]), float(K[1, 1])
        self._camera.cx, self._camera.cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5

    def _show(self, poses: dict, white: bool = False) -> None:
        """Only the objects of ``poses`` visible, at their poses (the coloured or the white copies)."""
        for obj_id in self._nodes:
            for nodes, on in ((self._nodes, not white), (self._white, white)):
                node = nodes[obj_id]
                node.mesh.is_visible = bool(on and obj_id in poses)
                if node.mesh.is_visible:
                    self._scene.set_pose(node, np.asarray(poses[obj_id], dtype=np.float64))

    def _segment(self, poses: dict) -> tuple[np.ndarray, np.ndarray]:
        """Labels (S, S) int (0 none, i + 1 = the i-th object of ``poses``) and depth (S, S) m
        (0 none) of the objects of ``poses``. pyrender's segmentation pass renders without
        multisampling, so each pixel is sampled at its centre, exactly."""
        import pyrender

        self._show(poses)
        seg_map = {self._nodes[k]: [i + 1, 0, 0] for i, k in enumerate(poses)}
        seg, depth = self._renderer.render(self._scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg_map)
        return seg[..., 0].astype(np.int32), np.asarray(depth, dtype=np.float32)

    def segment(self, K: np.ndarray, poses: dict) -> tuple[np.ndarray, np.ndarray]:
        """One pass without colour: the labels (S, S) int32 (the id of the object seen at each
        pixel, -1 none) and the depth (S, S) float32 m (0 none) of the objects of ``poses``
        ({obj_id: T_cam_obj (4, 4)}) seen with ``K`` (3, 3); cheaper than :meth:`render`."""
        self._check(poses)
        self._set_camera(K)
        index, depth = self._segment(poses)
        return np.array([-1] + list(poses), dtype=np.int32)[index], depth

    def _check(self, poses: dict) -> None:
        unknown = [k for k in poses if k not in self._nodes]
        if unknown:
            raise KeyError(f"no mesh for objects {unknown}; the renderer has {sorted(self._nodes)}")

    def _shading(self, poses: dict, light: DirectionalLight, mask: np.ndarray) -> np.ndarray:
        """(S, S) float32 multiplicative shading of ``light`` over the white meshes, mean 1 on ``mask``."""
        d = np.asarray(light.direction, dtype=np.float64)
        d = d / max(np.linalg.norm(d), 1e-12)
        # pyrender's directional light shines along its node's -z
        z = -d
        x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        self._light.intensity = 2.0
        self._scene.set_pose(self._light_node, pose)
        self._show(poses, white=True)
        grey, _ = self._renderer.render(self._scene)
        self._light.intensity = 0.0
        # undo pyrender's output gamma: linear Lambertian response
        lin = (grey[..., 0].astype(np.float32) / 255.0) ** 2.2
        mean = float(lin[mask].mean()) if mask.any() else 1.0
        diffuse = lin / max(mean, 1e-6)
        return (light.ambient + (1.0 - light.ambient) * diffuse).astype(np.float32)

    def render(self, K: np.ndarray, poses: dict, light: DirectionalLight | None = None) -> RenderResult:
        """Render the objects of ``poses`` ({obj_id: T_cam_obj (4, 4) m, OpenCV axes}) with
        intrinsics ``K`` (3, 3) px of the S x S image; ``light`` None = the vertex colours as
        they are. See :class:`RenderResult`."""
        import pyrender

        self._check(poses)
        self._set_camera(K)
        self._light.intensity = 0.0
        self._show(poses)
        rgba, _ = self._renderer.render(self._scene, flags=pyrender.RenderFlags.FLAT | pyrender.RenderFlags.RGBA)
        colour, alpha = rgba[..., :3].copy(), rgba[..., 3].astype(np.float32) / 255.0
        ids = list(poses)
        index, depth = self._segment(poses)
        lut = np.array([-1] + ids, dtype=np.int32)
        labels = lut[index]
        visible = {k: labels == k for k in ids}
        masks = dict(visible) if len(ids) == 1 else {k: self._segment({k: poses[k]})[0] > 0 for k in ids}
        if light is not None and ids:
            shade = self._shading(poses, light, labels >= 0)
            colour = np.clip(colour.astype(np.float32) * shade[..., None], 0, 255).astype(np.uint8)
        return RenderResult(colour=colour, alpha=alpha, depth=depth, masks=masks, visible=visible, labels=labels)
