"""Pictures for people: proposals and poke paths drawn on camera images."""

from __future__ import annotations

import numpy as np

from stages.geometry.camera import PinholeCamera
from stages.geometry.transforms import transform_points

_COLOURS = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230)]


def _project(points_world: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray) -> np.ndarray:
    cam = transform_points(np.linalg.inv(T_world_cam), points_world)
    return np.rint(camera.project(cam)).astype(int)


def draw_proposals(rgb: np.ndarray, proposals, camera: PinholeCamera, T_world_cam: np.ndarray, plane=None,
                   pokes: list[tuple[int, np.ndarray, np.ndarray]] | None = None) -> np.ndarray:
    """``rgb`` (H, W, 3) with each proposal's bird's-eye-view box (on the table, and at its
    top), its id, the plane's right-down corner and optional poke arrows (id, start, end)."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    for pr in proposals:
        colour = _COLOURS[pr.id % len(_COLOURS)]
        for z in (0.0, pr.height_m):
            ring = np.c_[pr.corners, np.full(4, z)]
            uv = _project(ring, camera, T_world_cam)
            cv2.polylines(img, [uv.reshape(-1, 1, 2).astype(np.int32)], True, colour, 1, cv2.LINE_AA)
        c = _project(np.r_[pr.centre, pr.height_m][None], camera, T_world_cam)[0]
        cv2.putText(img, str(pr.id), (int(c[0]) - 4, int(c[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 2,
                    cv2.LINE_AA)
    if plane is not None:
        uv = _project(plane.corner_world[None], camera, T_world_cam)[0]
        cv2.circle(img, (int(uv[0]), int(uv[1])), 5, (255, 255, 0), 2)
    for pid, s, e in pokes or []:
        colour = _COLOURS[pid % len(_COLOURS)]
        a, b = _project(np.array([s, e]), camera, T_world_cam)
        cv2.arrowedLine(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), colour, 2, cv2.LINE_AA, tipLength=0.2)
    return img
