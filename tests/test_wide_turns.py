"""A rest registered again from turns all round (stages/tracking/wide_turns.py): a mug whose
chained track turned the wrong way in a push, in rendered depth and colour."""

from __future__ import annotations

import numpy as np
import pytest
from test_symmetry import RADIUS, UP, can_surface, splat, texture

from stages.geometry.camera import PinholeCamera, look_at
from stages.geometry.registration import visible_in_depth
from stages.geometry.transforms import invert, make_transform, rotation_angle, rotvec_to_matrix, transform_points
from stages.tracking.photometric import colours_at
from stages.tracking.rest_registration import RestRegistrationParams, register_rest_segments
from stages.tracking.rest_views import RestView
from stages.tracking.wide_turns import wide_turn_starts


def mug_surface(n: int, rng) -> np.ndarray:
    """A can (``test_symmetry``'s) with a 2.5 x 2 x 5 cm handle on its +x side: only the
    handle tells its turn about the vertical."""
    body = can_surface(n, rng)
    m = n // 4
    handle = np.stack([rng.uniform(RADIUS, RADIUS + 0.025, m), rng.uniform(-0.01, 0.01, m),
                       rng.uniform(0.02, 0.07, m)], 1)
    return np.concatenate([body, handle])


def test_wide_starts_go_all_round_but_the_near_ones():
    assert wide_turn_starts(30.0, 6.0) == (30.0, 60.0, 90.0, 120.0, 150.0, 180.0, -150.0, -120.0, -90.0, -60.0,
                                           -30.0)
    assert wide_turn_starts(90.0, 90.0) == (180.0,) and wide_turn_starts(0.0, 6.0) == ()


@pytest.mark.parametrize("textured", [True, False])
def test_a_mug_the_chain_turned_the_wrong_way_is_turned_back_where_its_colour_agrees(textured):
    """The mug rests (frames 0-9), is pushed (10-14) and turned -70 deg, and rests (15-24); the
    chain turned it +10 deg. Near starts and the 15 deg limit cannot mend 80 deg; the turns all
    round find the handle, and the textured mug's colour confirms it. An untextured mug's
    colour cannot, and its rest keeps the near registration."""
    rng = np.random.default_rng(4)
    camera = PinholeCamera(np.array([[525.0, 0, 160], [0, 525.0, 120], [0, 0, 1]]), 320, 240)
    T_wc = look_at(np.array([0.6, -0.35, 0.4]), np.array([0.6, 0.0, 0.045]))
    T_cw = invert(T_wc)
    dense = mug_surface(300_000, rng)
    colours = texture(dense, rng.uniform(0, 2 * np.pi, 6)) if textured else np.full((len(dense), 3), 0.6)
    table = np.stack([rng.uniform(0.4, 0.8, 400_000), rng.uniform(-0.2, 0.2, 400_000), np.zeros(400_000)], 1)
    uv = camera.project(transform_points(T_cw, table))
    table = table[(uv[:, 0] > 0) & (uv[:, 0] < camera.width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < camera.height - 1)]

    def pose(yaw_deg: float) -> np.ndarray:
        return make_transform(rotvec_to_matrix(UP * np.radians(yaw_deg)), np.array([0.6, 0.0, 0.0]))

    truth = [pose(0.0)] * 10 + [pose(-70.0 * i / 6) for i in range(1, 6)] + [pose(-70.0)] * 10
    track = np.array([pose(0.0)] * 10 + [pose(10.0 * i / 6) for i in range(1, 6)] + [pose(10.0)] * 10)
    views = {}

    def view_of(frames, min_share):
        t = frames[len(frames) // 2]
        if t not in views:
            scene = np.concatenate([transform_points(truth[t], dense), table])
            grey = np.full((len(table), 3), 0.3)
            image, depth = splat(camera, transform_points(T_cw, scene), np.concatenate([colours, grey]))
            points = transform_points(T_wc, camera.backproject(depth)[0])
            views[t] = RestView(points[points[:, 2] > 0.002],  # the table's points removed, as pose_init does
                                lambda p, tol, d=depth: visible_in_depth(camera, transform_points(T_cw, p), d, tol),
                                lambda p, im=image: colours_at(camera, transform_points(T_cw, p), im))
        return views[t]

    model = transform_points(invert(truth[0]), view_of([0], 0.3).points)
    result = register_rest_segments(track, list(range(25)), model, view_of, RestRegistrationParams(), up=UP)
    assert result.symmetry.get("symmetric") is False  # the handle breaks the can's symmetry
    err = np.degrees(rotation_angle(result.track[20][:3, :3] @ truth[20][:3, :3].T))
    seg = result.segments[0]
    if textured:
        assert seg.outcome == "turned" and err < 2.0, (seg, err)
        assert abs(seg.rotation_deg - 80.0) < 2.0
    else:
        assert seg.outcome != "turned" and err > 60.0, (seg, err)
