"""Mesh metrics and mesh extraction: unit tests on analytic shapes (spheres, boxes)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh
from PIL import Image

from stages.meshing.extraction import (
    average_radiance_colours,
    extract_isosurface,
    plane_sdf,
    remove_small_components,
    render_turntable,
    save_mesh,
)
from stages.evaluation.mesh_metrics import CHAMFER_SAMPLES, mesh_metrics, sample_surface

RADIUS = 0.05


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)


def shifted(mesh: trimesh.Trimesh, dx: float) -> trimesh.Trimesh:
    moved = mesh.copy()
    moved.apply_translation([dx, 0.0, 0.0])
    return moved


def distance_to_sphere(points: np.ndarray, centre, radius: float) -> np.ndarray:
    return np.abs(np.linalg.norm(points - np.asarray(centre), axis=1) - radius)


def test_sample_surface_is_seeded(sphere):
    a, na = sample_surface(sphere, 1000, seed=3)
    b, nb = sample_surface(sphere, 1000, seed=3)
    c, _ = sample_surface(sphere, 1000, seed=4)
    assert a.shape == na.shape == (1000, 3)
    assert np.array_equal(a, b) and np.array_equal(na, nb) and not np.array_equal(a, c)


def test_chamfer_of_a_shifted_sphere_matches_the_analytic_value(sphere):
    # For p uniform on a sphere of radius r, the squared distance to the same sphere shifted by s
    # has mean exactly s^2/3: with u = cos(theta) uniform on [-1, 1], E[sqrt(r^2+s^2-2rsu)] =
    # r + s^2/(3r). Nearest neighbours are taken among N samples of the other surface rather
    # than the surface itself, which adds the mean squared distance to the nearest point of a
    # planar Poisson process of density N / (4 pi r^2): 1/(pi density) = 4 r^2 / N.
    s = 0.003
    sampling = 4 * RADIUS**2 / CHAMFER_SAMPLES
    analytic = 2 * (s**2 / 3 + sampling) * 1000

    # The same quantity by another route: samples' analytic distances to the true spheres.
    on_est, _ = sample_surface(shifted(sphere, s), 200_000, seed=11)
    on_gt, _ = sample_surface(sphere, 200_000, seed=12)
    numeric = (np.mean(distance_to_sphere(on_est, [0, 0, 0], RADIUS) ** 2)
               + np.mean(distance_to_sphere(on_gt, [s, 0, 0], RADIUS) ** 2) + 2 * sampling) * 1000
    assert numeric == pytest.approx(analytic, rel=0.03)

    chamfer = mesh_metrics(shifted(sphere, s), sphere)["chamfer"]
    assert chamfer == pytest.approx(analytic, rel=0.10)
    assert chamfer == pytest.approx(numeric, rel=0.10)


def test_fscore_is_one_for_a_small_shift_and_matches_the_spherical_zone_for_a_large_one(sphere):
    small = mesh_metrics(shifted(sphere, 0.003), sphere)
    assert small["fscore"] == small["precision"] == small["recall"] == 1.0

    # Points of one sphere within tau of the other shifted by s form a zone between two planes
    # normal to the shift, and a zone's area is proportional to its height (Archimedes):
    # |sqrt(r^2+s^2-2rsu) - r| < tau  <=>  u in ((s^2-2r tau-tau^2)/(2rs), (s^2+2r tau-tau^2)/(2rs)).
    r, s, tau = RADIUS, 0.02, 0.01
    low = np.clip((s**2 - 2 * r * tau - tau**2) / (2 * r * s), -1, 1)
    high = np.clip((s**2 + 2 * r * tau - tau**2) / (2 * r * s), -1, 1)
    expected = (high - low) / 2  # precision = recall by symmetry, so F equals it too
    large = mesh_metrics(shifted(sphere, s), sphere)
    for key in ("fscore", "precision", "recall"):
        assert large[key] == pytest.approx(expected, abs=0.05)
    assert large["fscore"] < 0.6


def test_identical_spheres_are_consistent(sphere):
    metrics = mesh_metrics(sphere, sphere)
    assert metrics["normal_consistency"] == pytest.approx(1.0, abs=0.01)
    assert metrics["chamfer"] < 0.001 and metrics["fscore"] == 1.0
    # Blind to face orientation: a mesh with flipped faces is as consistent.
    flipped = sphere.copy()
    flipped.invert()
    assert mesh_metrics(flipped, sphere)["normal_consistency"] == pytest.approx(1.0, abs=0.01)


def sphere_sdf(centre, radius):
    centre = np.asarray(centre, dtype=np.float32)
    return lambda p: np.linalg.norm(p - centre, axis=1) - radius


def box_sdf(centre, half):
    centre, half = np.asarray(centre, dtype=np.float32), np.asarray(half, dtype=np.float32)

    def sdf(p):
        q = np.abs(p - centre) - half
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    return sdf


VOXEL = 0.002


def check_outward(mesh: trimesh.Trimesh, centre) -> None:
    assert mesh.volume > 0
    outward = np.sum(mesh.vertex_normals * (mesh.vertices - np.asarray(centre)), axis=1) > 0
    assert outward.mean() > 0.99


def test_isosurface_of_a_sphere():
    # The centre puts grid points exactly on the surface, which once left degenerate faces.
    centre = [0.01, 0.0, 0.0]
    mesh = extract_isosurface(sphere_sdf(centre, RADIUS), [-0.06, -0.06, -0.06], [0.08, 0.06, 0.06], VOXEL)
    assert distance_to_sphere(mesh.vertices, centre, RADIUS).max() < VOXEL
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.03)
    assert mesh.is_watertight
    check_outward(mesh, centre)
    # The chunked evaluation gives the same grid.
    small_chunks = extract_isosurface(sphere_sdf(centre, RADIUS), [-0.06, -0.06, -0.06],
                                      [0.08, 0.06, 0.06], VOXEL, chunk=5000)
    assert np.array_equal(small_chunks.vertices, mesh.vertices)
    assert np.array_equal(small_chunks.faces, mesh.faces)


def test_isosurface_of_a_box():
    centre, half = [0.003, -0.01, 0.02], [0.04, 0.03, 0.02]
    sdf = box_sdf(centre, half)
    mesh = extract_isosurface(sdf, [-0.05, -0.05, -0.01], [0.05, 0.03, 0.05], VOXEL)
    assert np.abs(sdf(mesh.vertices.astype(np.float32))).max() < VOXEL
    assert mesh.volume == pytest.approx(8 * np.prod(half), rel=0.03)
    check_outward(mesh, centre)


def test_a_sphere_cut_by_a_tilted_plane_keeps_the_cap_above_it_closed():
    centre, h = np.array([0.005, 0.0, 0.0]), 0.012  # the plane passes h below the centre
    n = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    offset = -float(n @ centre) + h  # n.x + offset = 0 at distance h below the centre, along -n
    mesh = extract_isosurface(sphere_sdf(centre, RADIUS), [-0.06, -0.06, -0.06], [0.08, 0.06, 0.06], VOXEL,
                              intersect=plane_sdf(n, offset))
    height = mesh.vertices @ n + offset
    assert height.min() > -VOXEL and height.min() < VOXEL  # flat on the plane, nothing below
    assert mesh.is_watertight
    cap = RADIUS + h  # the kept cap's height
    assert mesh.volume == pytest.approx(np.pi * cap**2 * (3 * RADIUS - cap) / 3, rel=0.03)
    on_plane = np.abs(height) < VOXEL / 2
    cut_radius = np.sqrt(RADIUS**2 - h**2)
    rim = np.linalg.norm(mesh.vertices[on_plane] - (centre - h * n), axis=1)
    assert rim.max() == pytest.approx(cut_radius, abs=VOXEL)


def test_smoothing_the_sdf_removes_grid_scale_ripples_and_keeps_the_cut_sharp():
    """A sphere whose SDF carries 0.4 mm ripples 3 mm long (a grid encoding's facets), cut by a
    plane: a 1 mm Gaussian filter of the sampled SDF brings the normals back to the sphere's,
    leaves the radius within 0.1 mm and the cut flat on the plane."""
    centre, h = np.array([0.004, -0.002, 0.0]), 0.0193
    n, offset = np.array([0.0, 0.0, 1.0]), h  # the plane z = -h

    def rippled(points):
        d = sphere_sdf(centre, RADIUS)(points)
        return d + 0.0004 * np.sin(2 * np.pi * points[:, 0] / 0.003) * np.sin(2 * np.pi * points[:, 1] / 0.003)

    lo, hi = [-0.06, -0.06, -0.03], [0.07, 0.06, 0.06]
    voxel = 0.0005
    meshes = {s: extract_isosurface(rippled, lo, hi, voxel, smoothing_m=s, intersect=plane_sdf(n, offset))
              for s in (0.0, 0.001)}
    for smoothing, mesh in meshes.items():
        height = mesh.vertices @ n + offset
        assert height.min() > -voxel / 10, smoothing  # nothing below the plane
    sphere_part = {s: m.vertices[m.vertices @ n + offset > 0.003] for s, m in meshes.items()}
    radial = {s: (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True) for s, v in sphere_part.items()}
    normals = {s: m.vertex_normals[m.vertices @ n + offset > 0.003] for s, m in meshes.items()}
    cosine = {s: np.abs(np.sum(radial[s] * normals[s], axis=1)).mean() for s in meshes}
    assert cosine[0.0] < 0.96 and cosine[0.001] > 0.995, cosine
    assert np.abs(np.linalg.norm(sphere_part[0.001] - centre, axis=1) - RADIUS).max() < 1e-4
    bottom = meshes[0.001].vertices[np.abs(meshes[0.001].vertices @ n + offset) < voxel / 2]
    cut_radius = np.sqrt(RADIUS**2 - h**2)
    assert np.linalg.norm(bottom[:, :2] - centre[:2], axis=1).max() == pytest.approx(cut_radius, abs=voxel + 2e-4)


def test_the_support_plane_moves_into_the_object_frame():
    from stages.geometry.transforms import rotvec_to_matrix
    from stages.meshing.object_meshes import support_plane_in_object_frame

    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(np.array([0.4, -0.3, 1.2]))
    T[:3, 3] = [0.5, -0.2, 0.03]
    n_w, d_w = np.array([0.0, 0.0, 1.0]), -0.01  # the table z = 1 cm
    n_o, d_o = support_plane_in_object_frame(T, n_w, d_w)
    x_o = np.array([[0.02, -0.01, 0.05], [-0.1, 0.2, 0.0]])
    x_w = x_o @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(x_o @ n_o + d_o, x_w @ n_w + d_w)  # the same heights above the table


def test_isosurface_is_none_without_a_surface():
    assert extract_isosurface(lambda p: np.linalg.norm(p, axis=1) + 0.01, [-0.05] * 3, [0.05] * 3, VOXEL) is None


def test_isosurface_says_when_the_field_returns_the_wrong_shape():
    with pytest.raises(ValueError, match=r"\(N,\) signed distances"):
        extract_isosurface(lambda p: np.zeros((len(p), 2)), [-0.05] * 3, [0.05] * 3, VOXEL)


def with_colours(mesh: trimesh.Trimesh, rgb) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.tile(np.array([*rgb, 255], dtype=np.uint8), (len(mesh.vertices), 1))
    return mesh


def test_remove_small_components_drops_the_small_sphere_only():
    big = with_colours(trimesh.creation.icosphere(3, radius=0.05), (200, 10, 10))
    medium = with_colours(trimesh.creation.icosphere(2, radius=0.015), (10, 200, 10))
    medium.apply_translation([0.1, 0.0, 0.0])
    small = with_colours(trimesh.creation.icosphere(2, radius=0.003), (10, 10, 200))
    # Far away, so that 10% of the whole mesh's diagonal would also remove the medium sphere.
    small.apply_translation([0.5, 0.0, 0.0])
    mesh = trimesh.util.concatenate([big, medium, small])

    cleaned = remove_small_components(mesh, min_diameter_fraction=0.1)
    kept = trimesh.util.concatenate([big, medium])
    assert np.allclose(cleaned.vertices, kept.vertices)
    assert np.array_equal(cleaned.faces, kept.faces)
    assert np.array_equal(cleaned.visual.vertex_colors, kept.visual.vertex_colors)


def test_average_radiance_colours_average_over_directions():
    rng = np.random.default_rng(0)
    vertices = rng.uniform(0, 1, (37, 3)).astype(np.float32)
    view_dirs = np.array([[1, 0, 0], [0, 2, 0], [0, 0, -1], [1, 1, 0]], dtype=np.float32)
    calls = []

    def radiance(points, dirs):
        calls.append(len(points))
        return np.clip(points * (dirs + 1) / 2, 0, 1)

    colours = average_radiance_colours(vertices, view_dirs, radiance, chunk=10)
    unit = view_dirs / np.linalg.norm(view_dirs, axis=1, keepdims=True)
    expected = np.mean([np.clip(vertices * (d + 1) / 2, 0, 1) for d in unit], axis=0)
    assert colours.dtype == np.uint8 and colours.shape == (37, 3)
    assert np.abs(colours.astype(int) - np.round(expected * 255)).max() <= 1
    assert max(calls) <= 10 and sum(calls) == 37 * 4


def test_render_turntable_writes_the_views_side_by_side(tmp_path):
    mesh = with_colours(trimesh.creation.box([0.1, 0.06, 0.04]), (220, 40, 40))
    path = tmp_path / "turntable.png"
    render_turntable(mesh, path, views=4, size=64)
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape == (64, 256, 3)
    for view in np.split(image, 4, axis=1):
        foreground = np.any(view != 255, axis=2)
        assert 0.1 < foreground.mean() < 0.9
        pixels = view[foreground].astype(int)
        assert np.all(pixels[:, 0] >= pixels[:, 1])  # red, shaded


def test_render_turntable_is_fast_on_a_large_mesh(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)  # 20480 faces: decimated
    path = tmp_path / "turntable.png"
    start = time.perf_counter()
    render_turntable(mesh, path)
    assert time.perf_counter() - start < 10.0  # about 1 s here; slack for a loaded machine
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape == (256, 8 * 256, 3)
    assert np.any(image != 255, axis=2).mean() > 0.3


def test_save_mesh_keeps_vertex_colours(tmp_path):
    mesh = with_colours(trimesh.creation.icosphere(2, radius=RADIUS), (12, 34, 56))
    save_mesh(mesh, tmp_path / "mesh" / "object.ply", tmp_path / "mesh" / "object.glb")
    ply = trimesh.load(tmp_path / "mesh" / "object.ply", process=False)
    assert np.array_equal(ply.visual.vertex_colors[:, :3], mesh.visual.vertex_colors[:, :3])
    glb = trimesh.load(tmp_path / "mesh" / "object.glb", force="mesh", process=False)
    assert len(glb.faces) == len(mesh.faces)


def two_overlapping_boxes() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """Two closed 12 x 10 x 10 cm boxes overlapping by 4 cm along x (one mesh, like a convex
    decomposition), and the single 20 x 10 x 10 cm box that is their outer surface."""
    left = trimesh.creation.box(extents=[0.12, 0.1, 0.1])
    left.apply_translation([-0.04, 0.0, 0.0])
    right = trimesh.creation.box(extents=[0.12, 0.1, 0.1])
    right.apply_translation([0.04, 0.0, 0.0])
    return trimesh.util.concatenate([left, right]), trimesh.creation.box(extents=[0.2, 0.1, 0.1])


def test_sample_surface_skips_faces_inside_other_closed_parts():
    # a 12 x 10 x 10 cm box and a 12 x 8 x 8 cm one overlapping it by 4 cm along x
    big = trimesh.creation.box(extents=[0.12, 0.1, 0.1])
    big.apply_translation([-0.04, 0.0, 0.0])
    thin = trimesh.creation.box(extents=[0.12, 0.08, 0.08])
    thin.apply_translation([0.04, 0.0, 0.0])
    parts = trimesh.util.concatenate([big, thin])
    points, normals = sample_surface(parts, 20_000, seed=5)
    assert points.shape == normals.shape == (20_000, 3)
    x, side = points[:, 0], np.abs(points[:, 1:]).max(axis=1)
    # no sample on the faces hidden inside the other box: the thin box's end at x = -2 cm, its
    # sides within the big box, and the middle of the big box's end at x = +2 cm
    hidden = np.isclose(x, -0.02) | ((x < 0.0199) & np.isclose(side, 0.04)) | (np.isclose(x, 0.02) & (side < 0.0399))
    assert not hidden.any()
    # the outer area is evenly covered: the big box's far end (1e-2 m²) has its share of
    # the outer area (0.068 - 0.0064 + 4 * 0.0064 + 0.0064 = 0.0936 m²)
    assert abs(np.isclose(x, -0.1).mean() - 0.01 / 0.0936) < 0.01
    again, _ = sample_surface(parts, 20_000, seed=5)
    assert np.array_equal(points, again)


def test_mesh_metrics_score_a_convex_decomposition_like_its_outer_surface():
    parts, union = two_overlapping_boxes()
    m = mesh_metrics(union, parts, seed=2)
    itself = mesh_metrics(union, union, seed=2)
    # as good as the union against itself (the sampling floor), even where the two parts'
    # side faces are coplanar (there both are kept, so that strip is sampled twice)
    assert m["fscore"] > 0.999 and m["chamfer"] < 1.1 * itself["chamfer"]
    assert m["normal_consistency"] > itself["normal_consistency"] - 0.005
    # an open part occludes nothing: a sheet through the box's middle stays part of the surface
    sheet = trimesh.Trimesh([[0, -0.05, -0.05], [0, 0.05, -0.05], [0, 0.05, 0.05], [0, -0.05, 0.05]],
                            [[0, 1, 2], [0, 2, 3]])
    with_sheet = trimesh.util.concatenate([union, sheet])
    points, _ = sample_surface(with_sheet, 20_000, seed=1)
    assert abs(np.mean(np.abs(points[:, 0]) < 1e-9) - 0.01 / 0.11) < 0.01


def test_sample_surface_skips_the_faces_of_a_crack_between_parts():
    # two 10 cm cubes 0.5 mm apart along x: their facing sides (x = 0 and x = 0.5 mm) are on
    # the union's boundary but in a crack that no camera sees into
    left = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    left.apply_translation([-0.05, 0.0, 0.0])
    right = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    right.apply_translation([0.0505, 0.0, 0.0])
    points, normals = sample_surface(trimesh.util.concatenate([left, right]), 20_000, seed=3)
    in_crack = (points[:, 0] > -1e-6) & (points[:, 0] < 0.0005 + 1e-6)
    # without the visibility test 2 of the 12 equal faces, 1/6 of the samples; only a rim at
    # the crack's mouth, where rays 75 deg off the normal escape (~2 mm wide), is left
    assert in_crack.mean() < 0.02
    # the ten outer faces share the rest evenly: the far end of the left cube has 1/10
    assert abs(np.isclose(points[:, 0], -0.1).mean() - 0.1) < 0.01
    # an open concavity stays visible: the inside of a U made of three boxes
    base = trimesh.creation.box(extents=[0.1, 0.02, 0.1])
    arm_a = trimesh.creation.box(extents=[0.02, 0.1, 0.1])
    arm_a.apply_translation([-0.04, 0.06, 0.0])
    arm_b = arm_a.copy()
    arm_b.apply_translation([0.08, 0.0, 0.0])
    u_points, u_normals = sample_surface(trimesh.util.concatenate([base, arm_a, arm_b]), 20_000, seed=4)
    inner_floor = np.isclose(u_points[:, 1], 0.01) & (np.abs(u_points[:, 0]) < 0.03)
    assert inner_floor.mean() > 0.03


def test_whole_mesh_figures_count_a_decompositions_inner_faces():
    """The plain definition samples every face: against a convex decomposition the union
    scores worse there (its inner faces have no counterpart), on the visible surface not."""
    parts, union = two_overlapping_boxes()
    visible = mesh_metrics(union, parts, seed=2)
    whole = mesh_metrics(union, parts, seed=2, whole=True)
    assert whole["chamfer"] > 2 * visible["chamfer"] and whole["fscore"] <= visible["fscore"]
    assert whole["normal_consistency"] < visible["normal_consistency"]
    # a single closed mesh: the two definitions sample the same surface
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    same = mesh_metrics(sphere, sphere, seed=3)
    assert mesh_metrics(sphere, sphere, seed=3, whole=True) == pytest.approx(same)
