"""The paper's heuristic poking policy (supplementary Algorithm 1) and its safety checks.

All geometry is in the world frame's bird's-eye view (x, y, metres): z is perpendicular to
the table, as in the supplementary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.params import choice, non_negative, param, positive
from stages.perception.discovery import TrackParams


@dataclass
class PokingParams:
    iterations: int = non_negative(4)  # N_p
    start_distance: float = non_negative(0.45)  # d_s, in units of the box's long side (d is not normalised)
    poke_distance: float = positive(0.6)  # d_p, likewise
    tool_height_m: float = non_negative(0.015)  # tool tip above the plane, constant during a poke
    approach_height_m: float = positive(0.17)  # tool tip height when moving above the table (clears the objects)
    approach_speed: float = positive(0.2)  # m/s
    push_speed: float = positive(0.05)
    lift_speed: float = positive(0.15)
    linear_accel: float = positive(0.5)  # m/s^2
    joint_speed: float = positive(1.2)  # rad/s
    joint_accel: float = positive(2.5)  # rad/s^2
    settle_s: float = non_negative(0.5)  # recorded after each push while the object comes to rest
    safety_margin_m: float = non_negative(0.015)  # clearance kept from other proposals
    wrist_radius_m: float = non_negative(0.06)  # used for proposals taller than the pusher's free length
    path_check_step_m: float = positive(0.02)  # reach is checked every this far along the poke
    # when Algorithm 1's poke is unsafe: its mirror image, then both with the push shortened
    # to these fractions of d_p (enough to tell a movable proposal from a fixed one)
    shortened_pokes: tuple[float, ...] = param((0.6, 0.35), gt=0, le=1)
    # a poke must leave the pushed proposal inside the camera image with this margin (pixels):
    # its box, moved as far as the tool goes past the contact point, from the table up to its
    # height. An object pushed out of view can be neither tracked nor reconstructed there
    # (Algorithm 1 alone can push an object off the image). < 0: no such check (the paper's)
    keep_in_view_margin_px: float = param(10.0)
    # "adaptive": where Algorithm 1 and its fallbacks are all unsafe, a push that takes the
    # object away from its nearest neighbour (clearance_directions directions round it); and
    # pokes past N_p, up to max_iterations, while the camera has seen the object from a spread
    # of directions (its own frame, from the tracked motion) under min_view_spread_deg.
    # "paper": Algorithm 1 and its fallbacks, N_p pokes
    policy: str = choice("adaptive", "paper", "adaptive")
    max_iterations: int = positive(8)
    # the largest angle (deg) between two of the camera's viewing directions in the object's
    # frame over its rests: 40 deg is a turn of 58 deg about the vertical seen from 45 deg above
    min_view_spread_deg: float = param(40.0, ge=0, le=180)
    clearance_directions: int = positive(16)
    min_clearance_gain_m: float = positive(0.01)  # a clearance push must widen the gap this much
    track: TrackParams = field(default_factory=TrackParams)  # box update after each poke


def poking_order(centres: np.ndarray, corner: np.ndarray) -> list[int]:
    """Proposal indices sorted by the distance of their centre (N, 2) to the plane's
    right-down corner (2,), increasing (the paper's order)."""
    d = np.linalg.norm(np.asarray(centres)[:, :2] - np.asarray(corner)[:2], axis=1)
    return [int(i) for i in np.argsort(d, kind="stable")]


@dataclass
class PokeGeometry:
    p1: np.ndarray
    p2: np.ndarray
    r_deg: float
    direction: np.ndarray  # d = R(r) (p2 - p1)
    contact: np.ndarray  # p = p1 + (p2 - p1) / 3
    start: np.ndarray  # s = p - d d_s
    end: np.ndarray  # e = p + d d_p


def mirrored(g: PokeGeometry, corners: np.ndarray) -> PokeGeometry:
    """The same poke reflected through the box centre: the opposite long side, the opposite
    third, the opposite direction. It turns the object the same way (clockwise); used when
    Algorithm 1's own poke is unsafe."""
    c = np.asarray(corners, dtype=float)[:, :2].mean(axis=0)
    f = lambda p: 2 * c - p  # noqa: E731
    return PokeGeometry(f(g.p1), f(g.p2), g.r_deg, -g.direction, f(g.contact), f(g.start), f(g.end))


def candidate_pokes(g: PokeGeometry, corners: np.ndarray,
                    shortened: tuple[float, ...]) -> list[tuple[str, PokeGeometry]]:
    """Pokes to try in order: Algorithm 1's, its mirror image, then both with the push
    shortened (the end point moved towards the contact point)."""
    base = [("algorithm1", g), ("mirrored", mirrored(g, corners))]
    corners = np.asarray(corners, dtype=float)[:, :2]
    sides = np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)
    if sides.max() < 1.3 * sides.min():  # nearly square: the other pair of sides is as good
        c = corners.mean(axis=0)
        turned = (corners - c) @ np.array([[0.0, 1.0], [-1.0, 0.0]]) + c
        length = np.linalg.norm(g.p2 - g.p1)
        t = poke_start_end(turned, np.linalg.norm(g.start - g.contact) / length,
                           np.linalg.norm(g.end - g.contact) / length)
        base += [("turned", t), ("turned-mirrored", mirrored(t, turned))]
    out = list(base)
    for f in shortened:
        for mode, b in base:
            end = b.contact + (b.end - b.contact) * f
            out.append((f"{mode}-x{f:g}", PokeGeometry(b.p1, b.p2, b.r_deg, b.direction, b.contact, b.start, end)))
    return out


def _box_gap(corners: np.ndarray, others: list[np.ndarray]) -> float:
    """The smallest distance (m) from box ``corners`` (4, 2) to any of ``others`` (inf if none)."""
    return min((_boxes_distance(corners, o) for o in others), default=np.inf)


def clearance_pokes(corners: np.ndarray, others: list[np.ndarray], p: PokingParams, shortened: float = 1.0,
                    centre_xy: np.ndarray | None = None) -> list[tuple[str, PokeGeometry, float]]:
    """Pushes that take the box ``corners`` (4, 2) away from its neighbours ``others`` (their
    boxes), then pushes towards ``centre_xy`` (the middle of the table region, if given):
    (mode, geometry, gain in m). The first kind widens the gap to the nearest neighbour by at
    least ``p.min_clearance_gain_m``, largest gain first; the second heads within 45 deg of
    the centre, the most direct first, for an object near the region's or the image's edge.
    Each pushes along one of ``p.clearance_directions`` directions at a point a third of the
    way off the centre line of the box's back face (so it turns the object too), from ``d_s``
    behind it to ``d_p`` (times ``shortened``) past it, in units of the box's long side as
    Algorithm 1's."""
    B = np.asarray(corners, dtype=float)[:, :2]
    c = B.mean(axis=0)
    long_side = float(max(np.linalg.norm(B - np.roll(B, 1, axis=0), axis=1)))
    gap0 = _box_gap(B, others)
    to_centre = None if centre_xy is None else np.asarray(centre_xy, dtype=float)[:2] - c
    away, inward = [], []
    for k in range(p.clearance_directions):
        a = 2 * np.pi * k / p.clearance_directions
        u = np.array([np.cos(a), np.sin(a)])
        push = u * long_side * p.poke_distance * shortened
        gain = _box_gap(B + push, others) - gap0
        deg = f"{np.degrees(a):.0f}"
        if gain >= p.min_clearance_gain_m:
            away += [(f"clearance-{deg}{t}", g, float(gain)) for t, g in _side_pokes(B, c, u, push, long_side, p)]
        elif to_centre is not None and np.linalg.norm(to_centre) > 1e-6:
            align = float(u @ to_centre / np.linalg.norm(to_centre))
            if align >= np.cos(np.pi / 4):
                inward += [(f"recentre-{deg}{t}", g, -align) for t, g in _side_pokes(B, c, u, push, long_side, p)]
    away.sort(key=lambda m: -m[2])
    inward.sort(key=lambda m: m[2])
    return away + [(mode, g, 0.0) for mode, g, _ in inward]


def _side_pokes(B: np.ndarray, c: np.ndarray, u: np.ndarray, push: np.ndarray, long_side: float,
                p: PokingParams) -> list[tuple[str, PokeGeometry]]:
    """The two pokes along unit ``u`` at a third of the back face's half width either side of
    its centre line (``+`` / ``-``), pushing by ``push`` (2,) past the contact point."""
    across = np.array([-u[1], u[0]])
    back = float(((B - c) @ -u).max())
    half_width = float(np.ptp((B - c) @ across)) / 2
    d = u * long_side
    a = float(np.degrees(np.arctan2(u[1], u[0])))
    out = []
    for tag, side in (("+", 1.0), ("-", -1.0)):
        contact = c - u * back + across * side * half_width / 3
        out.append((tag, PokeGeometry(contact, contact, a, d, contact, contact - d * p.start_distance, contact + push)))
    return out


def view_spread_deg(R_world_object: list[np.ndarray], view_world: np.ndarray) -> float:
    """The largest angle (deg) between two of the camera's viewing directions in the object's
    frame: ``view_world`` (3,) is the direction from the object to the camera in the world,
    ``R_world_object`` the object's orientations (3, 3) at its rests, relative to the first."""
    v = np.asarray(view_world, dtype=float)
    v = v / max(np.linalg.norm(v), 1e-12)
    dirs = np.array([np.asarray(R).T @ v for R in R_world_object])
    cos = np.clip(dirs @ dirs.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def obstacle_boxes(boxes: dict[int, np.ndarray], camera_xyz: np.ndarray, keep: int) -> dict[int, np.ndarray]:
    """Boxes of the proposals as obstacles. The camera sees only an object's near side, so
    each box but ``keep``'s is extended away from the camera until it is as deep, along the
    view, as it is wide across it (a cylinder seen from the front is as deep as wide), but
    never over the centre of another proposal's seen box: where the camera sees another
    object is not the hidden back of this one."""
    out = {}
    seen = {pid: np.asarray(c, dtype=float)[:, :2] for pid, c in boxes.items()}
    for pid, corners in seen.items():
        if pid == keep:
            out[pid] = corners
            continue
        c = corners.mean(axis=0)
        view = c - np.asarray(camera_xyz)[:2]
        view /= max(np.linalg.norm(view), 1e-9)
        across = np.array([-view[1], view[0]])
        extra = max(np.ptp(corners @ across) - np.ptp(corners @ view), 0.0)
        others = [b.mean(axis=0) for q, b in seen.items() if q != pid and not _point_in_box(b.mean(axis=0), corners)]
        for _ in range(8):  # shrink until the extension covers no other seen box's centre
            ext = _extended(corners, c, view, extra)
            if extra <= 1e-4 or not any(_point_in_box(o, ext) for o in others):
                break
            extra *= 0.5
        out[pid] = ext if extra > 1e-4 else corners
    return out


def _extended(corners: np.ndarray, c: np.ndarray, view: np.ndarray, extra: float) -> np.ndarray:
    """``corners`` (4, 2) with the side away from the camera (along unit ``view``) moved
    ``extra`` metres farther: the bounding rectangle of both."""
    far = (corners - c) @ view > 0
    ext = corners.copy()
    ext[far] += view * extra
    if not far.any() or far.all():
        ext = corners + view * extra * 0.5
    return _bounding_rectangle(np.vstack([corners, ext]))


def _bounding_rectangle(points: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.boxPoints(cv2.minAreaRect(points.astype(np.float32))).astype(np.float64)


def poke_start_end(corners: np.ndarray, start_distance: float, poke_distance: float) -> PokeGeometry:
    """Algorithm 1, lines 3-16, for a bird's-eye-view box ``corners`` (4, 2)."""
    B = np.asarray(corners, dtype=float)[:, :2]
    b = B[np.lexsort((B[:, 1], B[:, 0]))]  # sort B by b_x increasingly (ties by b_y: b4 is b1's diagonal)
    if np.linalg.norm(b[0] - b[1]) < np.linalg.norm(b[0] - b[2]):
        p1, p2 = b[0], b[2]
    else:
        p1, p2 = b[0], b[1]
    r = 75.0
    if p1[1] < p2[1]:
        p1, p2 = p2, p1
        r = 105.0
    a = np.radians(r)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    d = R @ (p2 - p1)
    p = p1 + (p2 - p1) / 3.0
    return PokeGeometry(p1.copy(), p2.copy(), r, d, p, p - d * start_distance, p + d * poke_distance)


# ----------------------------------------------------------------------------- safety
def _segment_box_distance(a: np.ndarray, b: np.ndarray, corners: np.ndarray) -> float:
    """Smallest distance (m) between segment a-b (2,) and the convex box ``corners`` (4, 2)
    (0 when they intersect)."""
    if _point_in_box(a, corners) or _point_in_box(b, corners):
        return 0.0
    best = np.inf
    for i in range(4):
        c, d = corners[i], corners[(i + 1) % 4]
        if _segments_intersect(a, b, c, d):
            return 0.0
        best = min(best, _point_segment(a, c, d), _point_segment(b, c, d), _point_segment(c, a, b),
                   _point_segment(d, a, b))
    return float(best)


def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _point_in_box(p: np.ndarray, corners: np.ndarray) -> bool:
    signs = []
    for i in range(4):
        c, d = corners[i], corners[(i + 1) % 4]
        signs.append(_cross2(d - c, p - c))
    signs = np.array(signs)
    return bool(np.all(signs >= 0) or np.all(signs <= 0))


def _point_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
    return float(np.linalg.norm(p - (a + t * ab)))


def _segments_intersect(a, b, c, d) -> bool:
    def orient(p, q, r):
        return np.sign(_cross2(q - p, r - p))

    return orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0


def check_path_clear(start: np.ndarray, end: np.ndarray, target: int, boxes: dict[int, np.ndarray],
                     heights: dict[int, float], tool_radius: float, pusher_free_length: float,
                     params: PokingParams, contact: np.ndarray | None = None,
                     target_extent: np.ndarray | None = None) -> tuple[bool, str]:
    """Whether the tool, descending at ``start``, pushing to ``end`` and rising there, keeps
    clear of every proposal but ``target`` (bird's-eye-view boxes, heights above the plane)."""
    own = boxes[target] if target_extent is None else target_extent  # incl. its unseen far side
    if _point_in_box(start, own) or _segment_box_distance(start, start, own) < tool_radius:
        return False, f"the start point lies on proposal {target} itself"
    for pid, corners in boxes.items():
        if pid == target:
            continue
        clearance = tool_radius + params.safety_margin_m
        if heights[pid] > pusher_free_length - params.safety_margin_m:
            clearance = max(clearance, params.wrist_radius_m + params.safety_margin_m)  # the wrist passes low
        dist = _segment_box_distance(start, end, corners)
        if dist < clearance:
            return False, (f"the poke path passes {dist * 100:.1f} cm from proposal {pid} "
                           f"(needs {clearance * 100:.1f} cm)")
    if contact is not None:
        # the pushed object travels about as far as the tool goes past the contact point
        moved = np.asarray(boxes[target]) + (np.asarray(end) - np.asarray(contact))
        for pid, corners in boxes.items():
            if pid != target and _boxes_distance(moved, corners) < params.safety_margin_m:
                return False, f"the poke would push proposal {target} into proposal {pid}"
    return True, ""


def _boxes_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance (m) between two convex boxes (4, 2) (0 when they overlap)."""
    return min(min(_segment_box_distance(a[i], a[(i + 1) % 4], b) for i in range(4)),
               min(_segment_box_distance(b[i], b[(i + 1) % 4], a) for i in range(4)))


def inside_region(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    p = np.atleast_2d(points)[:, :2]
    return bool(np.all((p >= lo) & (p <= hi)))


def moved_box_in_view(corners: np.ndarray, shift: np.ndarray, plane_z: np.ndarray, height_m: float,
                      camera, T_world_cam: np.ndarray, margin_px: float) -> tuple[bool, str]:
    """Whether a bird's-eye-view box ``corners`` (4, 2), moved by ``shift`` (2,) metres, stays
    inside the image of ``camera`` (a PinholeCamera at ``T_world_cam``) with ``margin_px``
    to spare: its corners at the table (``plane_z`` (4,), world z of the plane under each
    moved corner) and ``height_m`` above it must all project in front of the camera and at
    least that far inside the image border."""
    moved = np.asarray(corners, dtype=float)[:, :2] + np.asarray(shift, dtype=float)[:2]
    z = np.asarray(plane_z, dtype=float)
    pts = np.vstack([np.c_[moved, z], np.c_[moved, z + height_m]])
    T_cam_world = np.linalg.inv(T_world_cam)
    cam = pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    if np.any(cam[:, 2] <= 1e-6):
        return False, "the pushed proposal would end up behind the camera"
    uv = camera.project(cam)
    lo = margin_px
    hi = np.array([camera.width - 1 - margin_px, camera.height - 1 - margin_px])
    out = (uv < lo) | (uv > hi)
    if out.any():
        worst = float(max((lo - uv).max(), (uv - hi).max()))
        return False, (f"the poke would push the proposal out of the camera's view "
                       f"({worst:.0f} px beyond the {margin_px:g} px margin)")
    return True, ""
