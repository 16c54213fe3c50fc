"""From an implicit surface to a clean coloured mesh: marching cubes on a signed distance
function, removal of small floating pieces, vertex colours averaged from a radiance field,
a headless turntable preview, and export.

Units: metres. Signed distances are negative inside the object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pymeshlab
import trimesh
from PIL import Image
from scipy.ndimage import gaussian_filter
from skimage.measure import marching_cubes
from tqdm import tqdm

SdfFn = Callable[[np.ndarray], np.ndarray]
RadianceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

RENDER_MAX_FACES = 20_000
_PROGRESS_MIN_CHUNKS = 8  # below this the grid evaluates too fast for a progress bar to help
_RASTER_BATCH = 1 << 22  # candidate pixels per rasterizer batch, bounds its memory


def _as_numpy(values) -> np.ndarray:
    """A numpy array from a numpy array or a (possibly autograd-tracked, GPU) torch tensor."""
    if hasattr(values, "detach"):
        values = values.detach().cpu().numpy()
    return np.asarray(values)


def _grid_shape(bounds_min: np.ndarray, bounds_max: np.ndarray, voxel_m: float) -> tuple[int, int, int]:
    """Points per axis of a grid of step `voxel_m` from bounds_min that reaches bounds_max."""
    extent = bounds_max - bounds_min
    if voxel_m <= 0 or np.any(extent <= 0):
        raise ValueError(f"need voxel_m > 0 and bounds_max > bounds_min, got voxel_m={voxel_m}, "
                         f"bounds_min={bounds_min.tolist()}, bounds_max={bounds_max.tolist()}")
    counts = np.ceil(extent / voxel_m - 1e-6).astype(int) + 1
    return tuple(int(n) for n in np.maximum(counts, 2))


def plane_sdf(normal, offset: float) -> SdfFn:
    """The signed distance (m) to the half-space n.x + offset >= 0 that the unit ``normal``
    points into: -(n.x + offset), negative above the plane."""
    n = np.asarray(normal, dtype=np.float64).reshape(3)
    n = n / np.linalg.norm(n)

    def below(points: np.ndarray) -> np.ndarray:
        return -(points @ n.astype(points.dtype) + offset)

    return below


def extract_isosurface(sdf_fn: SdfFn, bounds_min, bounds_max, voxel_m: float,
                       chunk: int = 2**18, progress=None, smoothing_m: float = 0.0,
                       intersect: SdfFn | None = None) -> trimesh.Trimesh | None:
    """Zero level set of a signed distance function, by marching cubes on a regular grid.

    sdf_fn: points (N, 3) float32 metres -> signed distances (N,), negative inside.
    bounds_min, bounds_max: (3,) corners of the box to mesh, metres; the grid starts at
    bounds_min with step voxel_m and covers bounds_max. The function is evaluated `chunk`
    points at a time, so memory stays bounded by the (float32) grid itself. ``progress``
    (a tqdm-like callable: iterable, desc, unit) wraps the chunk loop; default: a plain tqdm bar.

    ``smoothing_m`` > 0: the sampled distances are filtered by a Gaussian of that standard
    deviation (metres) before the surface is extracted. A flat or linear stretch of the field
    keeps its zero level set; ripples and kinks shorter than the filter (a trilinear grid's
    cell-to-cell changes of gradient) are smoothed out, and convex edges round by about that
    much. ``intersect``: a second shape (e.g. ``plane_sdf``) the result is cut by, max(d, d2),
    after the filter, so the cut stays sharp.

    Returns a mesh with vertices in metres in the frame of the input points and faces wound
    so their normals point outwards (towards positive distance), or None when the grid holds
    no sign change (no surface inside the box).
    """
    bounds_min = np.asarray(bounds_min, dtype=np.float64).reshape(3)
    bounds_max = np.asarray(bounds_max, dtype=np.float64).reshape(3)
    shape = _grid_shape(bounds_min, bounds_max, voxel_m)
    total = int(np.prod(shape))
    volume = np.empty(total, dtype=np.float32)
    cut = np.empty(total, dtype=np.float32) if intersect is not None else None

    starts = range(0, total, chunk)
    if progress is not None and len(starts) >= _PROGRESS_MIN_CHUNKS:
        chunks = progress(starts, desc="marching cubes", unit="chunk")
    else:
        chunks = tqdm(starts, desc="marching cubes", unit="chunk", disable=len(starts) < _PROGRESS_MIN_CHUNKS,
                      leave=False)
    for start in chunks:
        stop = min(start + chunk, total)
        index = np.stack(np.unravel_index(np.arange(start, stop), shape), axis=1)
        points = (bounds_min + index * voxel_m).astype(np.float32)
        values = _as_numpy(sdf_fn(points)).reshape(-1)
        if values.shape[0] != stop - start:
            raise ValueError(f"sdf_fn returned {values.shape[0]} values for {stop - start} points; "
                             "it must map (N, 3) points to (N,) signed distances")
        volume[start:stop] = values
        if cut is not None:
            cut[start:stop] = _as_numpy(intersect(points)).reshape(-1)
    volume = volume.reshape(shape)

    if not np.all(np.isfinite(volume)):
        bad = int(np.count_nonzero(~np.isfinite(volume)))
        raise ValueError(f"sdf_fn returned {bad} non-finite values on the {shape} grid; "
                         "check the field for NaNs (e.g. a diverged training run)")
    if smoothing_m > 0:
        volume = gaussian_filter(volume, smoothing_m / voxel_m, mode="nearest")
    if cut is not None:
        volume = np.maximum(volume, cut.reshape(shape))
    if not (volume.min() < 0.0 < volume.max()):
        return None

    # skimage's "descent" winding puts face normals along the increasing field (outwards for an
    # SDF); tests/test_mesh_tools.py checks it, as the docs are ambiguous. Degenerate triangles
    # (grid points exactly on the surface) would leave the mesh non-manifold.
    vertices, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(voxel_m,) * 3,
                                           gradient_direction="descent", allow_degenerate=False)
    return trimesh.Trimesh(vertices=vertices + bounds_min, faces=faces)


def _component_diagonals(mesh: trimesh.Trimesh) -> np.ndarray:
    """Bounding-box diagonal (C,) of each edge-connected component of the mesh."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    triangles = mesh.vertices[mesh.faces]
    count = labels.max() + 1
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, labels, triangles.min(axis=1))
    np.maximum.at(hi, labels, triangles.max(axis=1))
    return np.linalg.norm(hi - lo, axis=1)


def remove_small_components(mesh: trimesh.Trimesh, min_diameter_fraction: float = 0.1) -> trimesh.Trimesh:
    """The mesh without the connected pieces whose bounding-box diagonal is below
    `min_diameter_fraction` of the largest piece's diagonal (floaters from marching cubes).

    Vertex colours, when the mesh has them, are kept. Returns a new mesh.
    """
    if len(mesh.faces) == 0:
        return mesh.copy()
    threshold = min_diameter_fraction * float(_component_diagonals(mesh).max())
    colours = mesh.visual.vertex_colors if mesh.visual.kind == "vertex" else None

    mesh_set = pymeshlab.MeshSet()
    arguments = {"vertex_matrix": np.asarray(mesh.vertices, dtype=np.float64),
                 "face_matrix": np.asarray(mesh.faces, dtype=np.int32)}
    if colours is not None:
        arguments["v_color_matrix"] = np.asarray(colours, dtype=np.float64) / 255.0
    mesh_set.add_mesh(pymeshlab.Mesh(**arguments))
    # An absolute diameter: pymeshlab's percentage would be of the whole mesh's diagonal.
    mesh_set.meshing_remove_connected_component_by_diameter(
        mincomponentdiag=pymeshlab.PureValue(threshold), removeunref=True)
    kept = mesh_set.current_mesh()

    result = trimesh.Trimesh(vertices=kept.vertex_matrix(), faces=kept.face_matrix(), process=False)
    if colours is not None:
        result.visual.vertex_colors = np.round(kept.vertex_color_matrix() * 255.0).astype(np.uint8)
    return result


def average_radiance_colours(vertices: np.ndarray, view_dirs: np.ndarray, radiance_fn: RadianceFn,
                             chunk: int = 2**16) -> np.ndarray:
    """Vertex colours as the radiance at each vertex averaged over all viewing directions.

    vertices (V, 3) metres; view_dirs (M, 3) viewing directions (camera to scene; normalised
    here), e.g. one per input frame; radiance_fn: points (N, 3) float32, dirs (N, 3) float32
    -> colours (N, 3) in [0, 1], called with at most `chunk` (vertex, direction) pairs at a
    time. Returns (V, 3) uint8.
    """
    vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    view_dirs = np.asarray(view_dirs, dtype=np.float32).reshape(-1, 3)
    if len(view_dirs) == 0:
        raise ValueError("average_radiance_colours needs at least one view direction")
    view_dirs = view_dirs / np.linalg.norm(view_dirs, axis=1, keepdims=True).clip(1e-12)
    count_v, count_m = len(vertices), len(view_dirs)
    sums = np.zeros((count_v, 3), dtype=np.float64)

    # Pairs enumerated direction-major, so a chunk covers whole runs of vertices per direction.
    for start in range(0, count_v * count_m, chunk):
        pair = np.arange(start, min(start + chunk, count_v * count_m))
        vertex_index, dir_index = pair % count_v, pair // count_v
        rgb = _as_numpy(radiance_fn(vertices[vertex_index], view_dirs[dir_index])).reshape(-1, 3)
        for channel in range(3):
            sums[:, channel] += np.bincount(vertex_index, weights=rgb[:, channel], minlength=count_v)

    return np.round(np.clip(sums / count_m, 0.0, 1.0) * 255.0).astype(np.uint8)


def _decimated(mesh: trimesh.Trimesh, max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (V, 3), faces (F, 3) and RGB vertex colours (V, 3) uint8 of the mesh, reduced
    to about `max_faces` faces by quadric edge collapse when it has more."""
    if mesh.visual.kind == "vertex":
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    else:
        colours = np.full((len(mesh.vertices), 3), 180, dtype=np.uint8)
    if len(mesh.faces) <= max_faces:
        return np.asarray(mesh.vertices), np.asarray(mesh.faces), colours
    mesh_set = pymeshlab.MeshSet()
    rgba = np.concatenate([colours / 255.0, np.ones((len(colours), 1))], axis=1)
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices, dtype=np.float64),
                                     face_matrix=np.asarray(mesh.faces, dtype=np.int32),
                                     v_color_matrix=rgba))
    mesh_set.meshing_decimation_quadric_edge_collapse(targetfacenum=max_faces, preservenormal=True)
    small = mesh_set.current_mesh()
    colours = np.round(small.vertex_color_matrix()[:, :3] * 255.0).astype(np.uint8)
    return small.vertex_matrix(), small.face_matrix(), colours


def _rasterize(xy: np.ndarray, depth: np.ndarray, faces: np.ndarray,
               size: int) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer of triangles under orthographic projection, sampled at pixel centres.

    xy (V, 2) pixel coordinates (column, row), depth (V,) (smaller is nearer), faces (F, 3).
    Returns the nearest face per pixel (size, size) int, -1 where empty, and the barycentric
    weights of that pixel in that face (size, size, 3).
    """
    tri = xy[faces]
    edge_ab, edge_ac = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = edge_ab[:, 0] * edge_ac[:, 1] - edge_ab[:, 1] * edge_ac[:, 0]
    # Pixel i is covered when its centre i + 0.5 lies inside the triangle's bounding box.
    x0 = np.maximum(np.ceil(tri[:, :, 0].min(axis=1) - 0.5), 0).astype(np.int64)
    x1 = np.minimum(np.floor(tri[:, :, 0].max(axis=1) - 0.5), size - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(tri[:, :, 1].min(axis=1) - 0.5), 0).astype(np.int64)
    y1 = np.minimum(np.floor(tri[:, :, 1].max(axis=1) - 0.5), size - 1).astype(np.int64)
    width, height = x1 - x0 + 1, y1 - y0 + 1
    visible = np.flatnonzero((width > 0) & (height > 0) & (np.abs(area) > 1e-12))

    zbuffer = np.full(size * size, np.inf)
    face_id = np.full(size * size, -1, dtype=np.int64)
    weights = np.zeros((size * size, 3))
    counts = width[visible] * height[visible]
    batch_of = np.cumsum(counts) // _RASTER_BATCH
    for batch in np.unique(batch_of):
        faces_in = visible[batch_of == batch]
        n = counts[batch_of == batch]
        f = np.repeat(faces_in, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px, py = x0[f] + local % width[f], y0[f] + local // width[f]
        p = np.stack([px + 0.5, py + 0.5], axis=1)
        a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
        w_a = ((c[:, 0] - b[:, 0]) * (p[:, 1] - b[:, 1]) - (c[:, 1] - b[:, 1]) * (p[:, 0] - b[:, 0])) / area[f]
        w_b = ((a[:, 0] - c[:, 0]) * (p[:, 1] - c[:, 1]) - (a[:, 1] - c[:, 1]) * (p[:, 0] - c[:, 0])) / area[f]
        w = np.stack([w_a, w_b, 1.0 - w_a - w_b], axis=1)
        inside = np.all(w >= -1e-7, axis=1)
        f, w, pixel = f[inside], w[inside], (py * size + px)[inside]
        z = np.sum(w * depth[faces[f]], axis=1)
        # Nearest fragment per pixel in this batch, then against the z-buffer so far.
        order = np.lexsort((z, pixel))
        first = order[np.r_[True, pixel[order][1:] != pixel[order][:-1]]]
        pixel, z, f, w = pixel[first], z[first], f[first], w[first]
        nearer = z < zbuffer[pixel]
        pixel = pixel[nearer]
        zbuffer[pixel], face_id[pixel], weights[pixel] = z[nearer], f[nearer], w[nearer]
    return face_id.reshape(size, size), weights.reshape(size, size, 3)


def render_turntable(mesh: trimesh.Trimesh, path, views: int = 8, size: int = 256,
                     elevation_deg: float = 20.0) -> None:
    """Write :func:`turntable_strip` of the mesh as a PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(turntable_strip(mesh, views, size, elevation_deg)).save(path)


def turntable_strip(mesh: trimesh.Trimesh, views: int = 8, size: int = 256, elevation_deg: float = 20.0) -> np.ndarray:
    """(size, views * size, 3) uint8: `views` orthographic renders of the mesh side by side,
    turned about the vertical (z) axis through its bounding-box centre in equal steps and seen
    from `elevation_deg` above the horizon.

    Vertex colours (grey without them) with two-sided Lambertian shading, white background.
    A numpy z-buffer rasterizer, so it needs no OpenGL; meshes above 20k faces are decimated
    first.
    """
    strip = np.full((size, views * size, 3), 255, dtype=np.uint8)
    if len(mesh.faces) > 0:
        vertices, faces, colours = _decimated(mesh, RENDER_MAX_FACES)
        centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0
        local = vertices - centre
        radius = max(float(np.linalg.norm(local, axis=1).max()), 1e-9) * 1.05
        elevation = np.radians(elevation_deg)
        right = np.array([1.0, 0.0, 0.0])
        up = np.array([0.0, np.sin(elevation), np.cos(elevation)])
        forward = np.array([0.0, np.cos(elevation), -np.sin(elevation)])  # camera looks along it
        light = -forward + 0.6 * up + 0.3 * right
        light /= np.linalg.norm(light)
        for view in range(views):
            angle = 2.0 * np.pi * view / views
            turn = np.array([[np.cos(angle), -np.sin(angle), 0.0],
                             [np.sin(angle), np.cos(angle), 0.0],
                             [0.0, 0.0, 1.0]])
            turned = local @ turn.T
            xy = np.stack([(turned @ right / radius + 1.0) * size / 2.0,
                           (1.0 - turned @ up / radius) * size / 2.0], axis=1)
            face_id, weights = _rasterize(xy, turned @ forward, faces, size)

            tri = turned[faces]
            normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-20)
            shade = 0.25 + 0.75 * np.abs(normals @ light)  # two-sided: open meshes show their inside

            covered = face_id >= 0
            f = face_id[covered]
            rgb = np.einsum("nk,nkc->nc", weights[covered], colours[faces[f]].astype(np.float64))
            image = strip[:, view * size:(view + 1) * size]
            image[covered] = np.clip(rgb * shade[f, None], 0, 255).astype(np.uint8)
    return strip


def save_mesh(mesh: trimesh.Trimesh, ply_path, glb_path) -> None:
    """Write the mesh as PLY (with its vertex colours) and as binary glTF (GLB)."""
    for path in (Path(ply_path), Path(glb_path)):
        path.parent.mkdir(parents=True, exist_ok=True)
        mesh.export(str(path))
