"""A rest registered again from turns all round the table normal.

In a fast push the chained track can lose most of a turn, or turn the other way. The rest
registration's ICP starts within a few degrees of the carried pose and trusts corrections up
to ``max_rotation_deg``, so such a rest ends in a wrong basin that still fits well: a mug's
body fits at any turn, only its handle tells. Here the rest is also fitted from turns of every
``step_deg`` about the table normal through the model's centroid, against the scene around the
model swept through those turns (the true place of a part such as the handle may lie outside
the crop around the predicted pose). A turned fit replaces the rest's registration only where
its inlier share beats it by ``min_gain`` and the object's colours agree better there by
``min_colour_gain``: a box turned half round fits its depth as well as the right pose, only its
texture tells, so an untextured object is never turned this way.

Objects found symmetric about the table normal (``stages.tracking.symmetry``) are not searched:
their turn is measured from the colour. Units: metres, degrees in the params.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.params import non_negative, share
from stages.geometry.transforms import rotation_angle, transform_points
from stages.tracking.rest_icp import keep_pinned_shift, register_rest_view
from stages.tracking.rest_views import crop_to_model
from stages.tracking.symmetry import turn_about


@dataclass
class WideTurnParams:
    # ICP also started at turns of this step about the table normal all round (deg; 0 = off)
    step_deg: float = non_negative(30.0)
    # a turned fit's inlier share must beat the rest's own registration by this much to replace it
    min_gain: float = share(0.01)
    # and the object's colours must correlate with the rest's by this much more there
    min_colour_gain: float = share(0.1)


def wide_turn_starts(step_deg: float, near_deg: float) -> tuple[float, ...]:
    """Turns (deg) every ``step_deg`` in (-180, 180], leaving out those within ``near_deg``
    of 0 (the near starts' range)."""
    if step_deg <= 0:
        return ()
    turns = np.arange(step_deg, 360.0 - 1e-9, step_deg)
    turns = np.where(turns > 180.0, turns - 360.0, turns)
    return tuple(float(t) for t in turns if abs(t) > near_deg)


def best_wide_turn(model_w: np.ndarray, view, up: np.ndarray, own_fitness: float, rest_p, q: WideTurnParams):
    """The fit of the predicted model ``model_w`` (N, 3, world) onto the rest's ``view`` (a
    ``RestView`` of the whole scene, uncropped) from the wide turns about ``up`` (3,), when
    its inlier share beats ``own_fitness`` (the rest's own registration; 0 if it had none) by
    ``q.min_gain`` and reaches ``rest_p.min_fitness``; else None. Returns (correction C
    (4, 4), its inlier share, the start's turn in degrees, its rotation in degrees) or None.
    ``rest_p``: the ``RestRegistrationParams``."""
    starts = wide_turn_starts(q.step_deg, max((abs(y) for y in rest_p.yaw_starts_deg), default=0.0))
    if not starts or len(model_w) < 3 or not len(view.points):
        return None
    c_w = model_w.mean(axis=0)
    swept = np.vstack([transform_points(turn_about(up, yaw, c_w), model_w) for yaw in (0.0, *starts)])
    target = crop_to_model(view, swept, rest_p.crop_m)
    if len(target.points) < 3:
        return None
    C, fitness, yaw = register_rest_view(model_w, target, up, dataclasses.replace(rest_p, yaw_starts_deg=starts))
    if fitness < max(rest_p.min_fitness, own_fitness + q.min_gain):
        return None
    return C, fitness, yaw, float(np.degrees(rotation_angle(C[:3, :3])))


def pose_colour_score(colours, T_world_object: np.ndarray, view, tolerance_m: float, min_points: int) -> float:
    """Colour correlation of the object's ``colours`` (``photometric.ColouredPoints``, object
    frame) placed at ``T_world_object`` (4, 4) with the ``view``'s colour where its depth shows
    them; -1 with fewer than ``min_points`` of them seen or no colour in the view."""
    from stages.tracking.photometric import seen_colour_correlation

    if view.colour_of is None or view.visible is None or not len(colours.points):
        return -1.0
    return seen_colour_correlation(colours.colours, transform_points(T_world_object, colours.points), view.visible,
                                   view.colour_of, tolerance_m, min_points)[0]


def turn_segment(res, C, model_w: np.ndarray, view, up: np.ndarray, guess: np.ndarray, colours, rest_p):
    """A rest segment's result ``res`` (``SegmentResult``) and correction ``C`` (4, 4, or None:
    unregistered), replaced by the best wide turn's (``best_wide_turn``, outcome "turned")
    where there is one and the object's first-rest ``colours`` (``ColouredPoints``) agree
    better with the view there (by ``min_colour_gain``: a box turned half round fits its depth
    as well, only its texture tells) than at the pose the rest had, ``C @ guess`` (``guess``:
    the predicted T_world_object); the shift it gives the centroid is checked as a
    registration's is. ``view``: the rest's whole ``RestView``. Returns (res, C)."""
    q, sym = rest_p.wide_turns, rest_p.symmetry
    wide = best_wide_turn(model_w, view, up, res.fitness if C is not None else 0.0, rest_p, q)
    if wide is None:
        return res, C
    before = pose_colour_score(colours, (np.eye(4) if C is None else C) @ guess, view, sym.tolerance_m,
                               sym.min_points)
    after = pose_colour_score(colours, wide[0] @ guess, view, sym.tolerance_m, sym.min_points)
    if after < before + q.min_colour_gain:
        return res, C
    C, res.fitness, res.yaw_start_deg, res.rotation_deg = wide
    res.outcome = "turned"
    c_w = model_w.mean(axis=0)
    res.shift_m = float(np.linalg.norm(C[:3, :3] @ c_w + C[:3, 3] - c_w))
    if res.shift_m > rest_p.max_shift_m:
        target = crop_to_model(view, transform_points(C, model_w), rest_p.crop_m)
        C, _ = keep_pinned_shift(C, c_w, transform_points(C, model_w), target.points, rest_p)
    return res, C
