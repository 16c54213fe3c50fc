"""The adaptive poking policy's geometry: pushes that widen the gap to a touching neighbour,
and the spread of viewing directions that asks for more pokes."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.transforms import rotation_about_z
from stages.poking.policy import (PokingParams, _boxes_distance, candidate_pokes, check_path_clear,
                                  clearance_pokes, poke_start_end, view_spread_deg)


def _box(cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.array([[cx - sx / 2, cy - sy / 2], [cx + sx / 2, cy - sy / 2], [cx + sx / 2, cy + sy / 2],
                     [cx - sx / 2, cy + sy / 2]])


def test_when_a_neighbour_touches_every_algorithm1_poke_is_unsafe_but_a_clearance_push_is_not():
    p = PokingParams()
    target = _box(0.5, 0.0, 0.12, 0.08)
    # a fixed cylinder's box touching the target's +y side along its whole length
    boxes = {0: target, 1: _box(0.5, 0.07, 0.14, 0.06)}
    heights = {0: 0.06, 1: 0.1}
    geom = poke_start_end(target, p.start_distance, p.poke_distance)
    verdicts = [check_path_clear(g.start, g.end, 0, boxes, heights, 0.012, 0.175, p, g.contact)[0]
                for _, g in candidate_pokes(geom, target, p.shortened_pokes)]
    assert not any(verdicts)
    pushes = clearance_pokes(target, [boxes[1]], p)
    assert pushes, "no push widens the gap"
    gains = [gain for _, _, gain in pushes]
    assert gains == sorted(gains, reverse=True) and min(gains) >= p.min_clearance_gain_m
    safe = []
    for mode, g, gain in pushes:
        ok, _ = check_path_clear(g.start, g.end, 0, boxes, heights, 0.012, 0.175, p, g.contact)
        moved = target + (g.end - g.contact)
        # the object ends farther from its neighbour by the claimed gain
        assert _boxes_distance(moved, boxes[1]) == pytest.approx(_boxes_distance(target, boxes[1]) + gain, abs=1e-9)
        # the tool starts off the target, behind the face it pushes, and pushes along the direction
        assert np.dot(g.end - g.start, g.direction) > 0
        if ok:
            safe.append((mode, g))
    assert safe, "every clearance push is unsafe"
    mode, g = safe[0]
    assert g.end[1] - g.contact[1] < 0  # it pushes away from the neighbour (-y)


def test_a_box_with_nothing_near_gets_no_clearance_push_that_gains_nothing():
    p = PokingParams()
    target = _box(0.5, 0.0, 0.12, 0.08)
    far = _box(0.5, 0.5, 0.1, 0.1)
    pushes = clearance_pokes(target, [far], p)
    assert all(gain >= p.min_clearance_gain_m for _, _, gain in pushes)
    assert all(g.end[1] - g.contact[1] < 0 for _, g, _ in pushes)  # only pushes away from it
    assert clearance_pokes(target, [], p) == []  # no neighbour: nothing to widen
    # near the region's edge with nothing near: pushes towards the middle, the most direct first
    inward = clearance_pokes(target, [], p, centre_xy=np.array([0.5, -0.3]))
    assert inward and all(mode.startswith("recentre") for mode, _, _ in inward)
    heading = [np.degrees(np.arccos(np.dot(g.end - g.contact, [0, -1]) / np.linalg.norm(g.end - g.contact)))
               for _, g, _ in inward]
    assert max(heading) <= 45 + 1e-6 and heading[0] == pytest.approx(0, abs=1e-6)
    assert np.all(np.diff(heading) >= -1e-6)


def test_view_spread_of_turns_about_the_vertical_seen_from_45_degrees_up():
    view = np.array([np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))])
    assert view_spread_deg([np.eye(3)], view) == pytest.approx(0.0, abs=1e-6)
    # a 45 deg turn seen from 45 deg up: cos(theta) = sin^2(45) + cos^2(45) cos(45)
    expect = np.degrees(np.arccos(0.5 + 0.5 * np.cos(np.radians(45))))
    assert view_spread_deg([np.eye(3), rotation_about_z(np.radians(45))], view) == pytest.approx(expect, abs=1e-6)
    # turns back and forth spread no wider than the largest pair
    rests = [rotation_about_z(np.radians(a)) for a in (0, 30, -20, 10)]
    assert view_spread_deg(rests, view) == pytest.approx(
        np.degrees(np.arccos(0.5 + 0.5 * np.cos(np.radians(50)))), abs=1e-6)
    # a half turn about the vertical, seen from straight above, changes nothing
    assert view_spread_deg([np.eye(3), rotation_about_z(np.pi)], np.array([0, 0, 1.0])) == pytest.approx(0, abs=1e-6)


def test_an_obstacle_is_not_extended_over_an_object_the_camera_sees_behind_it():
    from stages.poking.policy import obstacle_boxes

    camera = np.array([1.2, 0.0, 0.6])
    front = _box(0.6, 0.0, 0.04, 0.12)  # seen thin: 4 cm deep along the view, 12 cm across
    behind = _box(0.5, 0.0, 0.06, 0.06)  # 7 cm farther from the camera
    lone = obstacle_boxes({0: front}, camera, keep=-1)[0]
    assert np.ptp(lone[:, 0]) == pytest.approx(0.12, abs=1e-3)  # extended to as deep as wide
    both = obstacle_boxes({0: front, 1: behind}, camera, keep=-1)
    assert both[0][:, 0].min() > 0.5  # stops short of the centre of the object seen behind it
    assert np.ptp(both[0][:, 0]) > 0.04 + 1e-3  # but still reaches past the seen side
    assert np.allclose(np.sort(both[1], axis=0), np.sort(obstacle_boxes({1: behind}, camera, keep=-1)[1], axis=0))
