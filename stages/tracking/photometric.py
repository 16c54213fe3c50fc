"""The turn of a symmetric object about its axis, measured from its colour.

A surface of revolution turned about its axis shows the same depth, but not the same texture.
So for an object with a ``symmetry.RevolutionAxis``, each rest's turn about that axis is found
by a search over angles: the object's coloured points (its colour where earlier rests saw
it) are turned about the axis, placed at the rest's pose, and those the rest's depth shows
are compared with the rest's colour image at their pixels; the angle with the highest
correlation wins (a coarse grid, then a finer one about the best). The geometry is the same at
every angle, so which points are seen hardly changes and the shading of a pixel does not
either: only the pattern moves.

Units: metres and radians inside, degrees where a name says so; colours in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.geometry.transforms import rotation_angle, transform_points
from stages.tracking.symmetry import RevolutionAxis, turn_about, turn_about_axis


@dataclass
class ColouredPoints:
    """An object's points (N, 3, object frame) and their colours (N, 3) in [0, 1]."""

    points: np.ndarray
    colours: np.ndarray

    def joined(self, points: np.ndarray, colours: np.ndarray, max_points: int) -> ColouredPoints:
        """These points and the given ones with finite colours, thinned evenly to ``max_points``."""
        ok = np.isfinite(colours).all(axis=1)
        P = np.concatenate([self.points, points[ok]])
        C = np.concatenate([self.colours, colours[ok]])
        if len(P) > max_points:
            keep = np.random.default_rng(len(P)).choice(len(P), max_points, replace=False)
            P, C = P[keep], C[keep]
        return ColouredPoints(P, C)


def colour_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two colour sets (N, 3), each channel's mean removed, the
    channels pooled; 0 where either set has no variation."""
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 1e-12 else 0.0


def twist_score(model: ColouredPoints, T_world_object: np.ndarray, axis: RevolutionAxis, angle: float,
                visible, colour_of, tolerance_m: float, min_points: int) -> tuple[float, int]:
    """The colour correlation of ``model`` turned by ``angle`` (rad) about ``axis`` (object
    frame) at ``T_world_object`` with the view (``visible(points_w, tol)`` -> (N,) bool,
    ``colour_of(points_w)`` -> (N, 3), NaN where unseen), over the points it shows; (score,
    how many points took part); (-1, count) with fewer than ``min_points``."""
    turned = turn_about_axis(model.points, axis.point, axis.direction, angle)
    return seen_colour_correlation(model.colours, transform_points(T_world_object, turned), visible, colour_of,
                                   tolerance_m, min_points)


def seen_colour_correlation(colours: np.ndarray, points_w: np.ndarray, visible, colour_of, tolerance_m: float,
                            min_points: int) -> tuple[float, int]:
    """The correlation of ``colours`` (N, 3) with the view's colour at the world points
    ``points_w`` (N, 3) that its depth shows (``visible(points_w, tol)``, ``colour_of``, as
    ``twist_score`` takes them); (score, how many took part), (-1, count) with fewer than
    ``min_points``."""
    seen = visible(points_w, tolerance_m)
    cols = np.full((len(points_w), 3), np.nan)
    if seen.any():
        cols[seen] = colour_of(points_w[seen])
    seen &= np.isfinite(cols).all(axis=1)
    count = int(seen.sum())
    if count < min_points:
        return -1.0, count
    return colour_correlation(colours[seen], cols[seen]), count


def best_twist(model: ColouredPoints, T_world_object: np.ndarray, axis: RevolutionAxis, visible, colour_of,
               range_deg: float, step_deg: float, tolerance_m: float, min_points: int) -> tuple[float, float, int]:
    """The turn (rad) about ``axis`` within ``range_deg`` of ``T_world_object`` whose colours
    agree best with the view: ``twist_score`` on a grid of ``step_deg``, then on a grid of a
    tenth of it about the best. Returns (angle, its correlation, its point count)."""
    def best_on(angles_deg):
        scored = [(*twist_score(model, T_world_object, axis, np.radians(a), visible, colour_of, tolerance_m,
                                min_points), a) for a in angles_deg]
        return max(scored, key=lambda s: s[0])

    coarse = np.arange(-range_deg, range_deg + 1e-9, step_deg)
    score, count, a = best_on(coarse)
    fine = a + np.arange(-step_deg, step_deg + 1e-9, step_deg / 10)
    score, count, a = best_on(fine)
    return float(np.radians(a)), float(score), int(count)


def best_turn(model: ColouredPoints, T_world_object: np.ndarray, axes: list[RevolutionAxis], visible, colour_of,
              range_deg: float, step_deg: float, tolerance_m: float, min_points: int) -> tuple[np.ndarray, float, int]:
    """``best_twist`` about each of ``axes`` in turn (object frame), each from the pose the
    previous one left; with more than one axis (a sphere's three), a second round within two
    coarse steps. Returns (the object-frame turn M (4, 4): the pose is ``T_world_object @ M``,
    the last correlation, its point count)."""
    M, corr, count = np.eye(4), -1.0, 0
    rounds = [range_deg] if len(axes) == 1 else [range_deg, 2 * step_deg]
    for reach in rounds:
        for axis in axes:
            angle, corr, count = best_twist(model, T_world_object @ M, axis, visible, colour_of, reach, step_deg,
                                            tolerance_m, min_points)
            if corr >= 0:
                M = M @ turn_in_object(axis, angle)
    return M, corr, count


def turn_in_object(axis: RevolutionAxis, angle: float) -> np.ndarray:
    """Object-frame transform (4, 4) turning by ``angle`` (rad) about ``axis``."""
    return turn_about(axis.direction, np.degrees(angle), axis.point)


@dataclass
class SymmetricRests:
    """A rest registration's symmetry state: the object's ``axis`` (None: not a surface of
    revolution, or no colour to measure its turn), the params ``q``
    (``rest_registration.SymmetryParams``), the axis test's ``share`` and the object's
    ``coloured`` points, which grow with each rest whose pose is trusted."""

    axis: RevolutionAxis | None
    q: object
    share: float | None = None
    coloured: ColouredPoints | None = None
    # the axes whose turns the colour measures: ``axis`` alone, or a sphere's three through its centre
    axes: list[RevolutionAxis] = field(default_factory=list)
    # the last segment's correction of the carried track: its world rotation (3, 3), applied
    # about the axis, and the shift (3,) of the axis point
    turn: np.ndarray = field(default_factory=lambda: np.eye(3))
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    moving_turned: int = 0  # moving frames turned by their colour

    def predict(self, T_track: np.ndarray, C_world: np.ndarray) -> np.ndarray:
        """The predicted pose (4, 4) of a segment whose carried pose is ``T_track``: the world
        correction ``C_world`` applied to it, or for an object with an axis, the last
        segment's turn applied about the object's own axis and its axis point's shift (a
        world-frame turn of tens of degrees would swing an object that has since moved)."""
        if self.axis is None:
            return C_world @ T_track
        out = np.eye(4)
        out[:3, :3] = self.turn @ T_track[:3, :3]
        a = transform_points(T_track, self.axis.point[None])[0] + self.shift
        out[:3, 3] = a - out[:3, :3] @ self.axis.point
        return out

    def remember(self, T_track: np.ndarray, T_seg: np.ndarray) -> None:
        """Keep the segment's correction of ``T_track`` to ``T_seg`` (4, 4 each) for ``predict``."""
        if self.axis is not None:
            self.turn = T_seg[:3, :3] @ T_track[:3, :3].T
            self.shift = (transform_points(T_seg, self.axis.point[None])[0]
                          - transform_points(T_track, self.axis.point[None])[0])

    @property
    def spherical(self) -> bool:
        return len(self.axes) == 3

    def dropper(self, T_world_object: np.ndarray):
        """What ICP's world correction C (4, 4) loses for an object at ``T_world_object``: its
        turn about the axis, or for a sphere its whole rotation (a function of C), or None."""
        from stages.tracking.symmetry import drop_rotation, drop_twist

        if self.axis is None:
            return None
        point = transform_points(T_world_object, self.axis.point[None])[0]
        if self.spherical:
            return lambda C: drop_rotation(C, point)
        direction = T_world_object[:3, :3] @ self.axis.direction
        return lambda C: drop_twist(C, point, direction)

    def turn_by_colour(self, T_track: np.ndarray, D: np.ndarray, C_world: np.ndarray, target, res,
                       trusted: bool) -> tuple[np.ndarray, np.ndarray]:
        """The segment's object-frame correction ``D`` and the carried world correction
        ``C_world`` (4, 4 each) with the turn about the axis that the colours of ``target``
        (a RestView with ``colour_of``) agree with best, where they agree well enough (``res``,
        the SegmentResult, gets the turn and its correlation); the coloured points then take
        in the view's points, as they do where the pose is ``trusted`` (registered)."""
        q = self.q
        T_seg = T_track @ D
        visible = target.visible or (lambda pts, tol: np.ones(len(pts), bool))
        M, corr, count = best_turn(self.coloured, T_seg, self.axes, visible, target.colour_of,
                                   q.search_deg, q.search_step_deg, q.tolerance_m * 2, q.min_points)
        res.colour_correlation = corr
        if corr >= q.min_correlation and count >= q.min_points:
            res.twist_deg = float(np.degrees(rotation_angle(M[:3, :3])))
            T_seg = T_seg @ M
            D = np.linalg.inv(T_track) @ T_seg
            C_world = T_seg @ np.linalg.inv(T_track)
            trusted = True
        if trusted and len(target.points):
            self.coloured = self.coloured.joined(transform_points(np.linalg.inv(T_seg), target.points),
                                                 target.colour_of(target.points), q.max_points)
        return D, C_world

    def turn_moving_frames(self, track: np.ndarray, moving: list[int], view_of, min_share: float) -> int:
        """Each of the ``moving`` frames of ``track`` (n, 4, 4, corrected in place) turned about
        the axis by what its own colour says, within ``q.moving_search_deg`` of its pose there
        (interpolated between two rests), where the colours agree well enough; ``view_of([t],
        min_share)`` is the frame's RestView. Returns how many frames were turned."""
        q = self.q
        if self.axis is None or q.moving_search_deg <= 0:
            return 0
        turned = 0
        for t in moving:
            view = view_of([t], min_share)
            visible = view.visible or (lambda pts, tol: np.ones(len(pts), bool))
            M, corr, count = best_turn(self.coloured, track[t], self.axes, visible, view.colour_of,
                                       q.moving_search_deg, q.search_step_deg, q.tolerance_m * 2, q.min_points)
            if corr >= q.min_correlation and count >= q.min_points:
                track[t] = track[t] @ M
                turned += 1
        self.moving_turned = turned
        return turned

    def summary(self) -> dict:
        """What the symmetry test found, for the stage's metrics."""
        out = {"symmetric": self.axis is not None, "spherical": self.spherical}
        if self.share is not None:
            out["axis_share"] = round(float(self.share), 3)
        if self.coloured is not None:
            out["coloured_points"] = len(self.coloured.points)
            out["moving_frames_turned"] = self.moving_turned
        return out


def mean_colour_image(rgbs: np.ndarray, hidden: np.ndarray | None, blur_px: float) -> np.ndarray:
    """Per-pixel mean (H, W, 3) in [0, 1] of colour frames ``rgbs`` (F, H, W, 3) uint8 without
    the ``hidden`` pixels (F, H, W) bool (the robot's), blurred by a Gaussian of ``blur_px``
    pixels (0: none) over the measured pixels only; NaN where no frame measured a pixel."""
    import cv2

    img = np.asarray(rgbs, dtype=np.float64) / 255.0
    weight = np.ones(img.shape[:3]) if hidden is None else (~np.asarray(hidden, dtype=bool)).astype(np.float64)
    total = (img * weight[..., None]).sum(axis=0)
    count = weight.sum(axis=0)
    if blur_px > 0:
        total = cv2.GaussianBlur(total, (0, 0), blur_px)
        count = cv2.GaussianBlur(count, (0, 0), blur_px)
    out = np.full(total.shape, np.nan)
    ok = count > 1e-6
    out[ok] = total[ok] / count[ok, None]
    return out


def colours_at(camera, points_cam: np.ndarray, image: np.ndarray) -> np.ndarray:
    """The colours (N, 3) of ``image`` (H, W, 3) at the pixels of camera-frame points (N, 3)
    under ``camera`` (a PinholeCamera); NaN behind the camera or outside the image."""
    p = np.asarray(points_cam, dtype=np.float64)
    out = np.full((len(p), 3), np.nan)
    front = p[:, 2] > 1e-6
    if not front.any():
        return out
    uv = np.rint(camera.project(p[front])).astype(np.int64)
    h, w = image.shape[:2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    idx = np.flatnonzero(front)[inside]
    out[idx] = image[uv[inside, 1], uv[inside, 0]]
    return out
