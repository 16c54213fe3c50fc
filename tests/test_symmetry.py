"""Symmetric objects in the rest registration: the axis of a surface of revolution found from a
partial, noisy view of it (and none for shapes that are not one), ICP's twist about it dropped,
and the turn about it measured from the colour of a textured can."""

import numpy as np
import pytest

from stages.geometry.camera import PinholeCamera, look_at
from stages.geometry.transforms import invert, make_transform, rotation_angle, rotvec_to_matrix, transform_points
from stages.tracking.photometric import ColouredPoints, best_twist, colours_at
from stages.tracking.symmetry import drop_twist, revolution_axis, twist_angle

UP = np.array([0.0, 0.0, 1.0])
RADIUS, HEIGHT = 0.04, 0.09


def can_surface(n: int, rng, sides: tuple[float, float] = (-np.pi, np.pi)) -> np.ndarray:
    """Points (n, 3) on a can's side between the angles ``sides`` and on its lid, axis at the origin."""
    a = rng.uniform(*sides, n)
    side = np.stack([RADIUS * np.cos(a), RADIUS * np.sin(a), rng.uniform(0, HEIGHT, n)], 1)
    r, b = RADIUS * np.sqrt(rng.uniform(0, 1, n // 3)), rng.uniform(-np.pi, np.pi, n // 3)
    lid = np.stack([r * np.cos(b), r * np.sin(b), np.full(n // 3, HEIGHT)], 1)
    return np.concatenate([side, lid])


def box_surface(n: int, rng) -> np.ndarray:
    """Points on the two faces and the top of a 9 x 5 x 7 cm box that a camera on its corner sees."""
    sx, sy, sz = 0.09, 0.05, 0.07
    f1 = np.stack([rng.uniform(0, sx, n), np.zeros(n), rng.uniform(0, sz, n)], 1)
    f2 = np.stack([np.zeros(n), rng.uniform(0, sy, n), rng.uniform(0, sz, n)], 1)
    top = np.stack([rng.uniform(0, sx, n), rng.uniform(0, sy, n), np.full(n, sz)], 1)
    return np.concatenate([f1, f2, top])


def test_the_axis_of_a_half_seen_noisy_can_is_found_and_a_box_has_none():
    rng = np.random.default_rng(0)
    offset = np.array([0.011, -0.007, 0.0])  # the axis is not at the view's centroid
    can = can_surface(3000, rng, sides=(-np.pi / 2, np.pi / 2)) + offset + rng.normal(0, 0.0007, (4000, 3))
    axis = revolution_axis(can - can.mean(0), UP, min_share=0.9)
    assert axis is not None and axis.share >= 0.9
    found = axis.point + can.mean(0)
    assert np.linalg.norm((found - offset)[:2]) < 0.003, found
    assert abs(abs(axis.direction @ UP) - 1) < 1e-9
    box = box_surface(1500, rng) + rng.normal(0, 0.0007, (4500, 3))
    assert revolution_axis(box - box.mean(0), UP, min_share=0.9) is None
    assert revolution_axis(box - box.mean(0), UP, min_share=0.0).share < 0.8


def test_drop_twist_keeps_the_swing_and_the_axis_points_move():
    point, direction = np.array([0.3, 0.1, 0.05]), UP
    twist = rotvec_to_matrix(direction * np.radians(25.0))
    swing = rotvec_to_matrix(np.array([1.0, 0.0, 0.0]) * np.radians(3.0))
    C = make_transform(swing @ twist, np.zeros(3))
    C[:3, 3] = np.array([0.01, -0.02, 0.003]) + point - C[:3, :3] @ point  # the axis point moves by that shift
    out = drop_twist(C, point, direction)
    assert abs(np.degrees(twist_angle(out[:3, :3], direction))) < 1e-6
    assert np.degrees(rotation_angle(out[:3, :3] @ swing.T)) < 1e-6
    np.testing.assert_allclose(transform_points(out, point[None])[0], transform_points(C, point[None])[0], atol=1e-12)


def texture(points: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """A smooth random colour pattern (N, 3) in [0, 1] over a can's surface, fixed to the can."""
    a = np.arctan2(points[:, 1], points[:, 0])
    z = points[:, 2] / HEIGHT
    ch = [0.5 + 0.25 * np.sin(k * a + 7 * z * (i + 1) + phases[i]) + 0.2 * np.cos((k + 2) * a - phases[i + 3])
          for i, k in enumerate((3, 5, 7))]
    return np.clip(np.stack(ch, 1), 0, 1)


def splat(camera: PinholeCamera, points_cam: np.ndarray, colours: np.ndarray):
    """The nearest point's colour and depth per pixel: (H, W, 3) NaN where empty, (H, W) NaN."""
    uv = np.rint(camera.project(points_cam)).astype(np.int64)
    key = uv[:, 1] * camera.width + uv[:, 0]
    order = np.lexsort((points_cam[:, 2], key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    pick = order[first]
    image = np.full((camera.height, camera.width, 3), np.nan)
    depth = np.full((camera.height, camera.width), np.nan)
    image[uv[pick, 1], uv[pick, 0]] = colours[pick]
    depth[uv[pick, 1], uv[pick, 0]] = points_cam[pick, 2]
    return image, depth


@pytest.mark.parametrize("true_deg", [23.0, -41.0])
def test_the_turn_of_a_textured_can_about_its_axis_comes_from_its_colour(true_deg):
    from stages.geometry.registration import visible_in_depth

    rng = np.random.default_rng(1)
    phases = rng.uniform(0, 2 * np.pi, 6)
    camera = PinholeCamera(np.array([[525.0, 0, 160], [0, 525.0, 120], [0, 0, 1]]), 320, 240)
    T_cw = invert(look_at(np.array([0.0, -0.4, 0.35]), np.array([0.0, 0.0, 0.045])))
    dense = can_surface(400_000, rng)
    T_turned = make_transform(rotvec_to_matrix(UP * np.radians(true_deg)), np.zeros(3))
    image, depth = splat(camera, transform_points(T_cw @ T_turned, dense), texture(dense, phases))
    assert np.isfinite(depth).sum() > 2000  # the can fills part of the view
    model = can_surface(5000, rng)
    coloured = ColouredPoints(model, texture(model, phases))
    axis = revolution_axis(model, UP, min_share=0.9)
    assert axis is not None

    def visible(points_w, tol):
        return visible_in_depth(camera, transform_points(T_cw, points_w), depth, tol)

    def colour_of(points_w):
        return colours_at(camera, transform_points(T_cw, points_w), image)

    angle, corr, count = best_twist(coloured, np.eye(4), axis, visible, colour_of, 60.0, 2.0, 0.005, 200)
    assert abs(np.degrees(angle) - true_deg) < 1.0, np.degrees(angle)
    assert corr > 0.9 and count > 500


@pytest.mark.parametrize("first_rest_frames", [10, 1])
def test_a_cans_rests_and_pushes_take_their_turns_from_its_colour_where_the_chain_undershot(first_rest_frames):
    """A textured can rests (frames 0-9), is pushed and turned 35 deg (10-14), rests (15-24), is
    turned 30 deg more (25-29) and rests again (30-39); the chained track undershot the turns
    (by 15 and 25 deg). ICP cannot see the turn about the can's axis; the rest registration
    measures it from the colour, at the rests and in the pushes' frames. With one frame kept of
    the first rest (too short for a segment), that frame is the reference and the first push's
    turn is measured too."""
    from stages.geometry.registration import visible_in_depth
    from stages.tracking.rest_registration import RestRegistrationParams, register_rest_segments
    from stages.tracking.rest_views import RestView

    rng = np.random.default_rng(2)
    phases = rng.uniform(0, 2 * np.pi, 6)
    camera = PinholeCamera(np.array([[525.0, 0, 160], [0, 525.0, 120], [0, 0, 1]]), 320, 240)
    T_wc = look_at(np.array([0.6, -0.35, 0.4]), np.array([0.6, 0.02, 0.045]))
    T_cw = invert(T_wc)
    dense = can_surface(300_000, rng)
    colours = texture(dense, phases)

    def pose(yaw_deg: float, x: float, y: float) -> np.ndarray:
        return make_transform(rotvec_to_matrix(UP * np.radians(yaw_deg)), np.array([x, y, 0.0]))

    def between(a, b, share):
        return [a[i] + share * (b[i] - a[i]) for i in range(3)]

    rests, carried = [(0.0, 0.6, 0.0), (35.0, 0.62, 0.02), (65.0, 0.6, 0.04)], [(0.0, 0.6, 0.0), (20.0, 0.621, 0.021),
                                                                                 (40.0, 0.602, 0.041)]
    truth, track = [], []
    for k in range(3):
        if k:
            for i in range(1, 6):
                truth.append(pose(*between(rests[k - 1], rests[k], i / 6)))
                track.append(pose(*between(carried[k - 1], carried[k], i / 6)))
        truth += [pose(*rests[k])] * 10
        track += [pose(*carried[k])] * 10
    track = np.array(track)
    views = {}

    def view_of(frames, min_share):
        t = frames[len(frames) // 2]
        if t not in views:
            image, depth = splat(camera, transform_points(T_cw @ truth[t], dense), colours)
            views[t] = RestView(
                transform_points(T_wc, camera.backproject(depth)[0]),
                lambda p, tol, d=depth: visible_in_depth(camera, transform_points(T_cw, p), d, tol),
                lambda p, im=image: colours_at(camera, transform_points(T_cw, p), im))
        return views[t]

    def errors(out):
        return np.array([np.degrees(rotation_angle(out[t][:3, :3] @ truth[t][:3, :3].T)) for t in range(len(truth))])

    first = 10 - first_rest_frames
    kept = list(range(first, len(truth)))
    model = transform_points(invert(truth[first]), view_of([first], 0.3).points)
    result = register_rest_segments(track, kept, model, view_of, RestRegistrationParams(min_points=200), up=UP,
                                    first_frame=first)
    assert result.symmetry["symmetric"] and result.symmetry["axis_share"] > 0.95
    assert result.symmetry["moving_frames_turned"] == 10
    err = errors(result.track)[first:]
    assert err.max() < 1.5, err.round(1)
    for t in (15, 30):
        assert np.linalg.norm(result.track[t][:3, 3] - truth[t][:3, 3]) < 0.004
    # without the colour the turns stay as the chain carried them
    off = RestRegistrationParams(min_points=200)
    off.symmetry.enabled = False
    plain = errors(register_rest_segments(track, kept, model, view_of, off, up=UP, first_frame=first).track)
    assert plain[30:].min() > 10 and plain[10:15].max() > 5


def test_a_rolled_balls_rest_takes_its_roll_from_its_colour():
    """A textured ball rolls 30 deg about a horizontal axis between two rests; the chained track
    rolled it 12 deg. Depth sees no rotation of a sphere at all: the registration finds it a
    sphere and measures the whole rotation from the colour."""
    from stages.geometry.registration import visible_in_depth
    from stages.tracking.rest_registration import RestRegistrationParams, register_rest_segments
    from stages.tracking.rest_views import RestView

    rng = np.random.default_rng(3)
    r = 0.045
    dirs = rng.normal(size=(300_000, 3))
    dense = r * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    waves = rng.normal(size=(3, 3, 3)) * 40.0

    def paint(points):
        return np.clip(np.stack([0.5 + 0.2 * np.sin(points @ waves[i]).sum(1) / 3 for i in range(3)], 1), 0, 1)

    colours = paint(dense)
    camera = PinholeCamera(np.array([[525.0, 0, 160], [0, 525.0, 120], [0, 0, 1]]), 320, 240)
    T_wc = look_at(np.array([0.6, -0.35, 0.4]), np.array([0.6, 0.0, r]))
    T_cw = invert(T_wc)
    x_axis = np.array([1.0, 0.0, 0.0])

    def rolled(deg):
        return make_transform(rotvec_to_matrix(x_axis * np.radians(deg)), np.array([0.6, r * np.radians(deg), r]))

    truth = [rolled(0.0)] * 10 + [rolled(30.0)] * 10
    track = np.array([rolled(0.0)] * 10 + [rolled(12.0)] * 10)
    views = {}

    def view_of(frames, min_share):
        k = frames[0] // 10
        if k not in views:
            image, depth = splat(camera, transform_points(T_cw @ truth[10 * k], dense), colours)
            views[k] = RestView(
                transform_points(T_wc, camera.backproject(depth)[0]),
                lambda p, tol, d=depth: visible_in_depth(camera, transform_points(T_cw, p), d, tol),
                lambda p, im=image: colours_at(camera, transform_points(T_cw, p), im))
        return views[k]

    model = transform_points(invert(truth[0]), view_of([0], 0.3).points)
    result = register_rest_segments(track, list(range(20)), model, view_of, RestRegistrationParams(min_points=200),
                                    up=UP, first_frame=0)
    assert result.symmetry["symmetric"] and result.symmetry["spherical"]
    err = np.degrees(rotation_angle(result.track[10][:3, :3] @ truth[10][:3, :3].T))
    assert err < 2.0, (err, result.segments[0].as_dict())
    assert np.linalg.norm(result.track[10][:3, 3] - truth[10][:3, 3]) < 0.004
