"""Discovery geometry: Algorithm 1, the poking order, plane + proposals, the path check."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.camera import PinholeCamera, look_at
from stages.perception.discovery import ProposalParams, bev_box, detect_proposals
from stages.poking.policy import PokingParams, check_path_clear, poke_start_end, poking_order


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def test_algorithm1_long_side_b1_b3_and_r75():
    # x in [0, 2], y in [0, 1]: sorted by x, b1=(0,0) b2=(0,1) b3=(2,0); |b1b2| < |b1b3|
    g = poke_start_end(np.array([[2, 1], [0, 0], [0, 1], [2, 0.0]]), 0.5, 0.25)
    assert np.allclose(g.p1, [0, 0]) and np.allclose(g.p2, [2, 0]) and g.r_deg == 75.0
    d = np.array([2 * np.cos(np.radians(75)), 2 * np.sin(np.radians(75))])
    assert np.allclose(g.direction, d)
    assert np.allclose(g.contact, [2 / 3, 0])
    assert np.allclose(g.start, [2 / 3, 0] - 0.5 * d) and np.allclose(g.end, [2 / 3, 0] + 0.25 * d)
    assert g.start[1] < 0 < g.end[1]  # starts outside the box, ends inside: pushes into it


def test_algorithm1_else_branch_and_swap_to_r105():
    # a 2 x 1 box turned by 10 degrees: the smallest-x corner is the top-left one, its long
    # neighbour lies higher, so p1 and p2 swap and r becomes 105 degrees
    R = _rot(np.radians(10))
    corners = (R @ np.array([[0, 0], [2, 0], [2, 1], [0, 1.0]]).T).T
    g = poke_start_end(corners, 0.5, 0.5)
    top_left, top_right = corners[3], corners[2]
    assert g.r_deg == 105.0
    assert np.allclose(g.p1, top_right) and np.allclose(g.p2, top_left)
    a = np.radians(105)
    assert np.allclose(g.direction, _rot(a) @ (top_left - top_right))
    centre = corners.mean(0)
    # the push enters the box and its moment about the centre turns it clockwise
    lever = g.contact - centre
    assert lever[0] * g.direction[1] - lever[1] * g.direction[0] < 0
    # else branch: a box whose short side starts at b1 (|b1 - b2| >= |b1 - b3|)
    tall = np.array([[0, 0], [1, 0], [1, 2], [0, 2.0]])  # sorted: (0,0) (0,2) (1,0) (1,2)
    g2 = poke_start_end(tall, 0.5, 0.5)  # p1, p2 = b1, b2 = (0,0), (0,2), then swapped
    assert np.allclose(g2.p1, [0, 2]) and np.allclose(g2.p2, [0, 0]) and g2.r_deg == 105.0
    assert g2.direction[0] > 0  # into the box


def test_poking_order_by_distance_to_right_down_corner():
    centres = np.array([[0.5, 0.0], [0.7, 0.2], [0.4, -0.2], [0.65, 0.25]])
    assert poking_order(centres, np.array([0.72, 0.27])) == [3, 1, 0, 2]


def test_path_check_rejects_a_poke_through_another_object():
    target = np.array([[0.4, -0.05], [0.5, -0.05], [0.5, 0.05], [0.4, 0.05]])
    other = target + [0.0, 0.2]
    boxes = {0: target, 1: other}
    heights = {0: 0.06, 1: 0.06}
    params = PokingParams()
    ok, _ = check_path_clear(np.array([0.45, -0.12]), np.array([0.45, 0.0]), 0, boxes, heights, 0.012, 0.175, params)
    assert ok
    ok, why = check_path_clear(np.array([0.45, -0.12]), np.array([0.45, 0.2]), 0, boxes, heights, 0.012, 0.175, params)
    assert not ok and "proposal 1" in why
    ok, why = check_path_clear(np.array([0.45, 0.0]), np.array([0.45, 0.05]), 0, boxes, heights, 0.012, 0.175, params)
    assert not ok and "start point lies on proposal 0" in why
    # a tall neighbour keeps the wrist away too: clearance grows to the wrist radius
    heights[1] = 0.2
    ok, why = check_path_clear(np.array([0.45, -0.12]), np.array([0.45, 0.09]), 0, boxes, heights, 0.012, 0.175, params)
    assert not ok and "needs 7.5 cm" in why


def _render_depth(camera: PinholeCamera, T_world_cam: np.ndarray, meshes) -> np.ndarray:
    import trimesh

    scene = trimesh.util.concatenate(meshes)
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    rays = np.stack([(u.ravel() - camera.K[0, 2]) / camera.K[0, 0], (v.ravel() - camera.K[1, 2]) / camera.K[1, 1],
                     np.ones(u.size)], 1)
    dirs = rays @ T_world_cam[:3, :3].T
    origins = np.repeat(T_world_cam[:3, 3][None], len(dirs), 0)
    locs, idx, _ = scene.ray.intersects_location(origins, dirs / np.linalg.norm(dirs, axis=1, keepdims=True),
                                                  multiple_hits=False)
    depth = np.full(u.size, np.nan)
    cam = (locs - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    depth[idx] = cam[:, 2]
    return depth.reshape(camera.height, camera.width)


def test_plane_and_clusters_from_a_synthetic_depth_image():
    import trimesh

    camera = PinholeCamera.from_fov(160, 120, 150.0)
    T_world_cam = look_at([1.0, 0.0, 0.6], [0.5, 0.0, 0.0])
    table = trimesh.creation.box(extents=[1.2, 1.2, 0.02])
    table.apply_translation([0.5, 0, -0.01])
    a = trimesh.creation.box(extents=[0.10, 0.06, 0.05])
    a.apply_transform(trimesh.transformations.rotation_matrix(0.5, [0, 0, 1]))
    a.apply_translation([0.5, -0.12, 0.025])
    b = trimesh.creation.cylinder(radius=0.03, height=0.09)
    b.apply_translation([0.55, 0.12, 0.045])
    depth = _render_depth(camera, T_world_cam, [table, a, b])
    plane, proposals, labels = detect_proposals(depth, camera, T_world_cam, ProposalParams(min_cluster_points=20))
    assert plane.normal[2] > 0.999 and abs(plane.offset) < 0.002
    assert len(proposals) == 2
    centres = sorted((p.centre for p in proposals), key=lambda c: c[1])
    assert np.allclose(centres[0], [0.5, -0.12], atol=0.015) and np.allclose(centres[1], [0.55, 0.12], atol=0.015)
    heights = sorted(p.height_m for p in proposals)
    assert heights[0] == pytest.approx(0.05, abs=0.006) and heights[1] == pytest.approx(0.09, abs=0.006)
    assert set(np.unique(labels)) == {0, 1, 2}
    # the right-down corner of the plane, as seen in the image, is near the camera and to its right
    assert plane.corner_world[0] > 0.6 and plane.corner_world[1] > 0


def test_bev_box_of_a_rotated_rectangle():
    R = _rot(0.3)
    flat = np.random.default_rng(0).uniform([-0.05, -0.02], [0.05, 0.02], (500, 2))
    pts = np.c_[(R @ np.c_[flat].T).T, np.zeros(500)]
    box = bev_box(pts)
    sides = sorted(np.linalg.norm(box - np.roll(box, 1, axis=0), axis=1))
    assert sides[2] == pytest.approx(0.1, abs=0.004) and sides[0] == pytest.approx(0.04, abs=0.004)


def test_mirrored_and_shortened_pokes_turn_the_object_the_same_way():
    from stages.poking.policy import candidate_pokes

    corners = np.array([[0, 0], [2, 0], [2, 1], [0, 1.0]])
    g = poke_start_end(corners, 0.5, 0.5)
    cands = dict(candidate_pokes(g, corners, (0.5,)))
    assert list(cands) == ["algorithm1", "mirrored", "algorithm1-x0.5", "mirrored-x0.5"]
    centre = corners.mean(0)
    for mode, c in cands.items():
        lever = c.contact - centre
        assert lever[0] * c.direction[1] - lever[1] * c.direction[0] < 0, mode  # clockwise
    m = cands["mirrored"]
    assert np.allclose(m.start, 2 * centre - g.start) and np.allclose(m.end, 2 * centre - g.end)
    short = cands["algorithm1-x0.5"]
    assert np.allclose(short.start, g.start) and np.allclose(short.end, g.contact + 0.5 * (g.end - g.contact))


def test_obstacles_are_extended_to_their_unseen_far_side():
    from stages.poking.policy import obstacle_boxes

    # a cylinder 7 cm wide of which the camera (at +x) saw only the front 3 cm
    seen = np.array([[0.50, -0.035], [0.53, -0.035], [0.53, 0.035], [0.50, 0.035]])
    out = obstacle_boxes({0: seen, 1: seen + [0, 0.3]}, np.array([1.1, 0.0, 0.6]), keep=1)
    xs = out[0][:, 0]
    assert xs.min() == pytest.approx(0.46, abs=0.002) and xs.max() == pytest.approx(0.53, abs=0.002)
    assert np.allclose(out[1], seen + [0, 0.3])  # the poked proposal itself is left alone


def test_path_check_rejects_pushing_the_object_into_another():
    target = np.array([[0.4, -0.05], [0.5, -0.05], [0.5, 0.05], [0.4, 0.05]])
    other = target + [0.0, 0.13]  # 3 cm beyond the target's far side
    boxes, heights = {0: target, 1: other}, {0: 0.06, 1: 0.06}
    params = PokingParams()
    start, contact = np.array([0.47, -0.09]), np.array([0.47, -0.05])
    ok, _ = check_path_clear(start, np.array([0.47, -0.04]), 0, boxes, heights, 0.012, 0.175, params, contact)
    assert ok
    ok, why = check_path_clear(start, np.array([0.47, 0.03]), 0, boxes, heights, 0.012, 0.175, params, contact)
    assert not ok and "push proposal 0 into proposal 1" in why


def test_a_poke_that_would_push_the_object_out_of_the_image_is_refused():
    from stages.poking.policy import moved_box_in_view

    # a camera 1 m above the table looking straight down at (0.5, 0): 640 x 480 px, f = 500 px;
    # the image's u axis runs along the world's -y, so at the table it covers y in +-0.64 m
    camera = PinholeCamera.from_fov(640, 480, 500.0)
    T_world_cam = look_at(np.array([0.5, 0.0, 1.0]), np.array([0.5, 0.0, 0.0]), up=np.array([1.0, 0.0, 0.0]))
    box = np.array([[0.45, -0.05], [0.55, -0.05], [0.55, 0.05], [0.45, 0.05]])
    z = np.zeros(4)
    ok, why = moved_box_in_view(box, np.array([0.0, 0.1]), z, 0.06, camera, T_world_cam, 10.0)
    assert ok, why
    # its top, 6 cm nearer the camera, spreads wider than its base: find the shift at which
    # it leaves the image along y
    edges = []
    for dy in np.arange(0.0, 0.8, 0.005):
        ok, _ = moved_box_in_view(box, np.array([0.0, dy]), z, 0.06, camera, T_world_cam, 10.0)
        edges.append(ok)
    first_out = 0.005 * edges.index(False)
    # the top corner at y = 0.05 + dy, 0.94 m from the camera, reaches u = 629 (10 px margin)
    expected = (629 - 319.5) / 500.0 * 0.94 - 0.05
    assert first_out == pytest.approx(expected, abs=0.006)
    ok, why = moved_box_in_view(box, np.array([0.0, 0.6]), z, 0.06, camera, T_world_cam, 10.0)
    assert not ok and "out of the camera's view" in why
    # a larger margin refuses sooner; a box behind the camera is refused too
    assert not moved_box_in_view(box, np.array([0.0, expected - 0.03]), z, 0.06, camera, T_world_cam, 40.0)[0]
    ok, why = moved_box_in_view(box, np.zeros(2), z + 1.5, 0.06, camera, T_world_cam, 10.0)
    assert not ok and "behind the camera" in why
