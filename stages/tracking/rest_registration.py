"""Re-registration of resting objects.

A chained track (``pose_init``) drifts during each push: fast motion blurs the flow, and the
steps undershoot the rotation. While an object rests, though, the camera sees it still and
whole, and for many frames. So each rest segment after the first is registered by ICP: the
object's points at its first rest (the caller's model, e.g. its proposal cluster from before
any poke, measured again in the first segment's averaged depth) against the scene points around
the object's predicted place, starting from the previous registered segment's correction
(carried in the world frame). Each registered segment's points join the model.

What makes a rest's registration accurate (``bench/rest_registration.py`` takes each out in turn):
- the depth of up to ``view_frames`` of the segment's frames, averaged per pixel (the robot's
  pixels left out: the pusher may still cover the object as it lifts away), for the target
  and for the first segment's model: a Kinect-like sensor's noise (1-2 mm, in depth steps of
  about as much) is independent from frame to frame, and a partial view's noise turns the fit;
- a pixel kept in that average where at least ``view_min_share`` (``model_min_share`` for the
  model's view) of the frames measured it, not half of them: the sensor drops a pixel beside a
  depth jump in most frames, and at half the averaged outline loses its last pixel wherever the
  object meets the table behind it but not where a turn has brought a face into view, a bias
  that slides a box along its long side at every later rest;
- only the model points that the segment's depth would show at the current estimate take
  part (``visible_tolerance_m``): the side of the object turned away from the camera since
  the model was seen otherwise pulls the visible points round, leaving the rest under-turned;
- ICP from ``icp_radii_m`` down to 2.5 mm, started at the carried pose and at turns of
  ``yaw_starts_deg`` about the table normal from it, the fit with the highest inlier share at
  the last radius kept: a roundish object's partial view has more than one basin in yaw.
A segment that cannot be registered (too few points, a poor fit) falls back on the table: an
object pushed across a table keeps its support face unless it topples, so its pose relative to
the first segment is a turn about the table normal and a slide along the table. The carried
pose's tilt is removed, and its centroid put back at its first height, when the tilt is at most
``max_tilt_deg`` (beyond, the object may have toppled and the pose is left as it was). The
corrections are object-frame transforms ``D`` (``T_world_object_new = T_world_object @ D``),
constant over a rest segment and interpolated over the motion between two segments.

Units: metres and radians; transforms (4, 4).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pipeline.params import non_negative, param, positive, share
from stages.geometry.registration import voxel_merge
from stages.geometry.transforms import (invert, matrix_to_quat, matrix_to_rotvec, quat_to_matrix, rotation_angle,
                                        rotvec_to_matrix, transform_points)
from stages.tracking.photometric import ColouredPoints, SymmetricRests
from stages.tracking.rest_icp import keep_pinned_shift, register_rest_view
from stages.tracking.rest_views import RestView, crop_to_model, evenly_spaced
from stages.tracking.symmetry import revolution_axis, sphere_axes
from stages.tracking.wide_turns import WideTurnParams, turn_segment


@dataclass
class SymmetryParams:
    """An object whose first rest's points are a surface of revolution about the table normal
    (``stages.tracking.symmetry``) has each rest's turn about that axis measured from its
    colour (``stages.tracking.photometric``), ICP's part of it dropped."""

    enabled: bool = True
    # the points turned by each of these angles (one way or the other) must land within
    # tolerance_m of the surface, at least min_share of them, for the axis to count
    test_angles_deg: tuple[float, ...] = positive((30.0, 45.0, 60.0))
    tolerance_m: float = positive(0.0025)
    min_share: float = share(0.95)
    search_deg: float = positive(60.0)  # the colour search's range about the carried turn, either way
    search_step_deg: float = positive(2.0)  # its coarse grid; the fine grid is a tenth of it
    min_correlation: float = share(0.75)  # a weaker colour agreement keeps the carried turn
    min_points: int = positive(200)  # fewer coloured points seen: the carried turn is kept
    max_points: int = positive(6000)  # coloured points kept of the object (thinned evenly)
    # each moving frame between two rests is turned too, by its own colour, within this of its
    # interpolated pose (deg; 0 = the interpolation alone): the chain undershoots during a push
    moving_search_deg: float = non_negative(20.0)
    colour_frames: int = positive(5)  # frames of a rest whose colour is averaged (evenly spaced)
    # Gaussian blur of that colour (pixels): texture finer than the points' spacing is not compared
    colour_blur_px: float = non_negative(1.0)


@dataclass
class RestRegistrationParams:
    enabled: bool = True
    min_frames: int = positive(5)  # kept frames at one pose that make a rest segment
    crop_m: float = positive(0.015)  # scene points this close to the predicted model are the target
    # fewer target points than min_points, and than min_points_share of what the first rest
    # showed of the object (a small object's whole view may be below min_points; never below
    # min_points_floor): the segment keeps its correction from before
    min_points: int = non_negative(800)
    min_points_share: float = share(0.6)
    min_points_floor: int = non_negative(150)
    # ICP's correspondence radii, coarse to fine; the inlier share at the last one is the fit
    icp_radii_m: tuple[float, ...] = positive((0.01, 0.005, 0.0025))
    # ICP inlier share (of the visible model, at the last radius) below which the result is dropped
    min_fitness: float = share(0.4)
    max_rotation_deg: float = non_negative(15.0)  # a larger correction is not trusted
    # ICP moving the model's centroid more is checked for sliding: the shift is kept along the
    # directions the target's normals pin (eigenvalue of their mean n n^T at least
    # slide_ratio of the largest, registration.translation_constraint) and dropped along the
    # rest (all three dropped: "rotation only", about the centroid)
    max_shift_m: float = non_negative(0.01)
    slide_ratio: float = share(0.1)
    model_voxel_m: float = positive(0.003)
    normal_radius_m: float = positive(0.01)  # the target's normals for point-to-plane ICP
    # frames of a segment whose depth is averaged into its view (evenly spaced; 1 = its
    # middle frame alone); also the first segment's, which measures the model again
    view_frames: int = positive(30)
    # a pixel of a rest's averaged view is kept where at least this share of its frames
    # measured it; for the first segment's view, which measures the model again, model_min_share
    view_min_share: float = share(0.3)
    model_min_share: float = share(0.3)
    # only model points the view's depth would show (at most this far behind it) take part
    # in each ICP round (0 = the whole model)
    visible_tolerance_m: float = non_negative(0.005)
    # ICP is also started turned by these angles about the table normal (the carried pose is
    # 0); the start whose fit is best is kept. Without a table normal: the carried pose only
    yaw_starts_deg: tuple[float, ...] = param((0.0, -6.0, 6.0), ge=-180, le=180)
    upright_fallback: bool = True  # an unregistered segment keeps its support face on the table
    max_tilt_deg: float = non_negative(20.0)  # a carried tilt above this may be a topple: no fallback
    symmetry: SymmetryParams = field(default_factory=SymmetryParams)
    wide_turns: WideTurnParams = field(default_factory=WideTurnParams)  # stages.tracking.wide_turns


@dataclass
class SegmentResult:
    """What happened to one rest segment: its first and last frame, the target size, ICP's
    fitness, the correction's rotation (degrees) and centroid shift (m), and the outcome."""

    first: int
    last: int
    target_points: int
    min_points: int = 0  # fewer target points than this: "too few points"
    fitness: float = 0.0
    rotation_deg: float = 0.0
    shift_m: float = 0.0
    # registered | slide removed | rotation only | turned (stages.tracking.wide_turns) | too few
    # points | poor fit | too large
    outcome: str = "registered"
    views: int = 0  # frames whose depth was averaged into its view
    yaw_start_deg: float = 0.0  # the start (turn about the table normal) ICP's kept fit began at
    tilt_removed_deg: float = 0.0  # the upright fallback's correction (0: not applied)
    twist_deg: float | None = None  # a symmetric object's turn about its axis found from its colour
    colour_correlation: float | None = None  # that turn's colour agreement

    def as_dict(self) -> dict:
        out = {"frames": [self.first, self.last], "views": self.views, "yaw_start_deg": self.yaw_start_deg,
                "target_points": self.target_points, "min_points": self.min_points,
                "fitness": round(self.fitness, 3), "rotation_deg": round(self.rotation_deg, 2),
                "shift_cm": round(self.shift_m * 100, 2), "outcome": self.outcome,
                "tilt_removed_deg": round(self.tilt_removed_deg, 2)}
        if self.colour_correlation is not None:
            out.update(twist_deg=round(float(self.twist_deg or 0.0), 2),
                       colour_correlation=round(self.colour_correlation, 3))
        return out


@dataclass
class RestRegistration:
    """Corrected track (n, 4, 4), the per-segment results and what the symmetry test found."""

    track: np.ndarray
    segments: list[SegmentResult] = field(default_factory=list)
    symmetry: dict = field(default_factory=dict)


def rest_segments(track: np.ndarray, kept: list[int], min_frames: int) -> list[list[int]]:
    """Runs of consecutive kept frames at one pose in ``track`` (n, 4, 4), at least
    ``min_frames`` long, in time order."""
    runs, current = [], [kept[0]]
    for a, b in zip(kept, kept[1:]):
        if np.array_equal(track[a], track[b]):
            current.append(b)
        else:
            runs.append(current)
            current = [b]
    runs.append(current)
    return [r for r in runs if len(r) >= min_frames]


def upright_pose(T: np.ndarray, T_ref: np.ndarray, up: np.ndarray, centroid: np.ndarray) -> tuple[np.ndarray, float]:
    """``T`` (4, 4, T_world_object) made a planar motion of ``T_ref``: its rotation relative to
    ``T_ref`` reduced to the twist about ``up`` (unit table normal, world), and its
    ``centroid`` (3, object frame) moved along ``up`` to its height at ``T_ref``; the tilt
    removed (radians) beside it."""
    R_rel = T[:3, :3] @ T_ref[:3, :3].T
    q = matrix_to_quat(R_rel)
    twist = np.append(up * float(q[:3] @ up), q[3])
    if np.linalg.norm(twist) < 1e-9:  # a half turn about a horizontal axis: no twist is defined
        return T.copy(), float(np.pi)
    R_twist = quat_to_matrix(twist / np.linalg.norm(twist))
    tilt = rotation_angle(R_rel @ R_twist.T)
    out = np.eye(4)
    out[:3, :3] = R_twist @ T_ref[:3, :3]
    c = transform_points(T, centroid[None])[0]
    c_ref = transform_points(T_ref, centroid[None])[0]
    c = c - up * float((c - c_ref) @ up)
    out[:3, 3] = c - out[:3, :3] @ centroid
    return out, float(tilt)


def first_rest_model(model: np.ndarray, track: np.ndarray, segments: list[list[int]],
                     view_of: Callable[[list[int], float], RestView], p: RestRegistrationParams) -> np.ndarray:
    """The object's model (N, 3, object frame) measured again in the first rest segment's view
    (``p.model_min_share``): the view's points within the finest ICP radius of ``model`` placed
    at the segment's pose in ``track`` (n, 4, 4), when there are at least ``p.min_points``;
    else ``model`` as it is."""
    from scipy.spatial import cKDTree

    if segments and len(model):
        first = view_of(evenly_spaced(segments[0], p.view_frames), p.model_min_share).points
        T0 = track[segments[0][0]]
        near = first[cKDTree(transform_points(T0, model)).query(first)[0] < min(p.icp_radii_m)] if len(first) else first
        if len(near) >= p.min_points:
            model = voxel_merge(np.zeros((0, 3)), transform_points(invert(T0), near), p.model_voxel_m)
    return model


def min_target_points(first_view_points: int, p: RestRegistrationParams) -> int:
    """Fewest target points a rest segment is registered on: ``p.min_points``, or for an object
    of which the first rest's view showed ``first_view_points`` (its target there) too few for
    that, ``p.min_points_share`` of them, never below ``p.min_points_floor``."""
    return int(max(p.min_points_floor, min(p.min_points, np.ceil(p.min_points_share * first_view_points))))


def first_rest_references(model: np.ndarray, T_ref: np.ndarray, segments: list[list[int]],
                          view_of: Callable[[list[int], float], RestView],
                          p: RestRegistrationParams) -> tuple[int, ColouredPoints | None]:
    """What the later rests are measured against, from the first rest's view: the fewest
    target points a rest is registered on (``min_target_points`` of the object's points
    there) and the model's colours there (``model`` (N, 3, object frame) at ``T_ref``; NaN
    without colour). (``p.min_points``, None) without segments."""
    if not segments:
        return p.min_points, None
    first_view = view_of(evenly_spaced(segments[0], p.view_frames), p.view_min_share)
    model_w = transform_points(T_ref, model)
    fewest = min_target_points(len(crop_to_model(first_view, model_w, p.crop_m).points), p)
    colours = first_view.colour_of(model_w) if first_view.colour_of is not None else np.full(model.shape, np.nan)
    return fewest, ColouredPoints(model, colours)


def register_segment(model_w: np.ndarray, target: RestView, seg: list[int], views: int, up: np.ndarray | None,
                     p: RestRegistrationParams, drop=None, min_points: int | None = None
                     ) -> tuple[SegmentResult, np.ndarray | None]:
    """ICP of one rest segment's predicted model ``model_w`` (N, 3, world) onto its ``target``
    view (``register_rest_view``), checked: (its result, the world correction C (4, 4) where
    it is trusted, else None). With ``drop`` (a symmetric object's ``SymmetricRests.dropper``)
    ICP's turn that depth cannot see is dropped, and ICP starts at the predicted pose only.
    ``min_points``: fewer target points leave it unregistered (None: ``p.min_points``)."""
    res = SegmentResult(seg[0], seg[-1], len(target.points), p.min_points if min_points is None else min_points,
                        views=views)
    if len(target.points) < res.min_points:
        res.outcome = "too few points"
        return res, None
    c_w = model_w.mean(axis=0)
    C, res.fitness, res.yaw_start_deg = register_rest_view(model_w, target, up if drop is None else None, p)
    if drop is not None:
        C = drop(C)
    res.rotation_deg = float(np.degrees(rotation_angle(C[:3, :3])))
    res.shift_m = float(np.linalg.norm(C[:3, :3] @ c_w + C[:3, 3] - c_w))
    if res.fitness < p.min_fitness:
        res.outcome = "poor fit"
        return res, None
    if res.rotation_deg > p.max_rotation_deg:
        res.outcome = "too large"
        return res, None
    if res.shift_m > p.max_shift_m:
        # point-to-plane ICP slides along flat faces (a box seen on its top and long side has
        # no constraint along its length); a shift that the normals pin is the chain's drift,
        # which ICP corrects
        C, pinned = keep_pinned_shift(C, c_w, transform_points(C, model_w), target.points, p)
        res.outcome = "registered" if pinned == 3 else "slide removed" if pinned else "rotation only"
    return res, C


def symmetric_setup(model: np.ndarray, T_ref: np.ndarray, segments: list[list[int]],
                    view_of: Callable[[list[int], float], RestView], up: np.ndarray | None,
                    p: RestRegistrationParams) -> SymmetricRests:
    """Whether the object's first-rest ``model`` (N, 3, object frame, at ``T_ref``) is a
    surface of revolution about the table normal ``up`` (``p.symmetry``), and if so its
    coloured points from the first segment's view (no colour in the view: no axis)."""
    q = p.symmetry
    if not q.enabled or up is None or len(segments) < 2 or len(model) < 50:
        return SymmetricRests(None, q)
    axis = revolution_axis(model, T_ref[:3, :3].T @ np.asarray(up, dtype=np.float64), q.test_angles_deg,
                           q.tolerance_m, 0.0)
    if axis is None or axis.share < q.min_share:
        return SymmetricRests(None, q, share=axis.share if axis is not None else None)
    view = view_of(evenly_spaced(segments[0], p.view_frames), p.model_min_share)
    if view.colour_of is None:
        return SymmetricRests(None, q, share=axis.share)
    empty = ColouredPoints(np.zeros((0, 3)), np.zeros((0, 3)))
    axes = sphere_axes(model, axis, q.tolerance_m) or [axis]
    return SymmetricRests(axes[0], q, axis.share,
                          empty.joined(model, view.colour_of(transform_points(T_ref, model)), q.max_points), axes)


def register_rest_segments(track: np.ndarray, kept: list[int], model_object: np.ndarray,
                           view_of: Callable[[list[int], float], RestView], p: RestRegistrationParams,
                           up: np.ndarray | None = None, first_frame: int | None = None) -> RestRegistration:
    """Register every rest segment after the first one of ``track`` (n, 4, 4, T_world_object).

    model_object (N, 3): the object's points in its own frame, seen at the first segment's
    pose. view_of(frames, min_share) -> RestView: what the camera shows over those frames of
    one rest (``stages.tracking.initial_tracks`` averages their depth, a pixel kept where at least
    ``min_share`` of them measured it), called with ``p.view_frames`` evenly spaced
    frames of a segment. The first segment's view re-measures the model (its points within
    the last ICP radius of the given one, when there are at least ``p.min_points``).
    up (3,): the table's unit normal in the world, for the turned ICP starts and the upright
    fallback (None: the carried start only, no fallback).
    first_frame: the frame at whose pose ``model_object`` was seen (the object's first masked
    frame). For a symmetric object whose first rest segment comes after a push, that frame is
    the reference and the first segment is registered too: the chain's turn in the first push
    is no better than in the others.
    """
    from scipy.spatial import cKDTree  # here, not at the top: every `poke` command imports this module

    if not p.icp_radii_m or min(p.icp_radii_m) <= 0:
        raise ValueError("pose_init.rest_registration.icp_radii_m must list positive radii (m), "
                         f"got {list(p.icp_radii_m)}")
    if not p.yaw_starts_deg:
        raise ValueError("pose_init.rest_registration.yaw_starts_deg must list at least one start "
                         "(0 = the carried pose)")
    track = np.asarray(track, dtype=np.float64)
    segments = rest_segments(track, kept, p.min_frames)
    model = first_rest_model(np.asarray(model_object, dtype=np.float64), track, segments, view_of, p)
    finest = min(p.icp_radii_m)
    centroid = model.mean(axis=0) if len(model) else np.zeros(3)
    D, C_world = np.eye(4), np.eye(4)
    keys = [(segments[0][0], segments[0][-1], np.eye(4))] if segments else []
    T_ref = track[segments[0][0]] if segments else np.eye(4)
    sym = symmetric_setup(model, T_ref, segments, view_of, up, p)
    if (sym.axis is not None and first_frame is not None and segments
            and not np.array_equal(track[first_frame], track[segments[0][0]])):
        segments = [[first_frame], *segments]
        model = first_rest_model(np.asarray(model_object, dtype=np.float64), track, segments, view_of, p)
        T_ref = track[first_frame]
        keys = [(first_frame, first_frame, np.eye(4))]
        sym = symmetric_setup(model, T_ref, segments, view_of, up, p)
    results = []
    fewest, colours = first_rest_references(model, T_ref, segments, view_of, p)
    for seg in segments[1:]:
        # the track is constant over a rest segment: one predicted model for all its frames
        t = seg[0]
        guess = sym.predict(track[t], C_world)
        model_w = transform_points(guess, model)
        frames = evenly_spaced(seg, p.view_frames)
        view = view_of(frames, p.view_min_share)
        target = crop_to_model(view, model_w, p.crop_m)
        res, C = register_segment(model_w, target, seg, len(frames), up, p, sym.dropper(guess), fewest)
        if sym.axis is None and up is not None and len(target.points) >= fewest:
            res, C = turn_segment(res, C, model_w, view, up, guess, colours, p)
        if C is not None:
            D = invert(track[t]) @ C @ guess
            C_world = C @ C_world
            registered = transform_points(C, model_w)
            close = cKDTree(registered).query(target.points)[0] < finest
            model = voxel_merge(model, transform_points(invert(track[t] @ D), target.points[close]),
                                p.model_voxel_m)
        unregistered = res.outcome not in ("registered", "slide removed", "rotation only", "turned")
        if unregistered and p.upright_fallback and up is not None:
            upright, tilt = upright_pose(track[t] @ D, T_ref, np.asarray(up, dtype=np.float64), centroid)
            if np.degrees(tilt) <= p.max_tilt_deg:
                D = invert(track[t]) @ upright
                C_world = upright @ invert(track[t])
                res.tilt_removed_deg = float(np.degrees(tilt))
        if sym.axis is not None:
            D, C_world = sym.turn_by_colour(track[t], D, C_world, target, res, trusted=not unregistered)
            sym.remember(track[t], track[t] @ D)
        keys.append((seg[0], seg[-1], D.copy()))
        results.append(res)
    out = apply_corrections(track, keys)
    if sym.axis is not None and len(segments) > 1:
        resting = {t for seg in segments for t in seg}
        moving = [t for t in kept if segments[0][-1] < t and t not in resting]
        sym.turn_moving_frames(out, moving, view_of, p.view_min_share)
    return RestRegistration(out, results, sym.summary())


def apply_corrections(track: np.ndarray, keys: list[tuple[int, int, np.ndarray]]) -> np.ndarray:
    """``track`` (n, 4, 4) with object-frame corrections: keys = (first frame, last frame, D)
    per rest segment in time order. D holds over its segment and after the last one,
    identity before the first; between two segments the rotation is interpolated along the
    geodesic and the translation linearly, by frame index."""
    out = np.array(track, dtype=np.float64, copy=True)
    if not keys:
        return out
    for t in range(len(out)):
        before = [k for k in keys if k[0] <= t]
        if not before:
            continue
        a0, b0, D0 = before[-1]
        after = [k for k in keys if k[0] > t]
        if t <= b0 or not after:
            D = D0
        else:
            a1, _, D1 = after[0]
            alpha = (t - b0) / (a1 - b0)
            D = np.eye(4)
            D[:3, :3] = D0[:3, :3] @ rotvec_to_matrix(alpha * matrix_to_rotvec(D0[:3, :3].T @ D1[:3, :3]))
            D[:3, 3] = (1 - alpha) * D0[:3, 3] + alpha * D1[:3, 3]
        out[t] = track[t] @ D
    return out
