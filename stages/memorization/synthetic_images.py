"""One synthetic training image: an object-centred crop of a reconstructed object at a sampled
viewpoint, maybe partly hidden by another object, over a random background, with varied light.

The crop is what the real camera (intrinsics K, its full image size) would see around the
object, cut out and resized to S x S: the object's box is projected with K, a window of a
random margin and offset is chosen around it (:mod:`stages.memorization.crops`), and the
object is rendered with that window's intrinsics K'. An occluder is another object placed
between the camera and the target, on a ray through the target's image, so that a share of the
target stays visible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.memorization.crops import crop_around_box, crop_intrinsics, object_box
from stages.memorization.rendering import DirectionalLight, MeshRenderer
from stages.memorization.viewpoints import off_axis

_MIN_TARGET_PIXELS = 16  # a view whose target covers fewer crop pixels is drawn again
_VIEW_TRIES = 20


@dataclass
class ObjectModel:
    """What the image maker needs of one object: ``points`` (N, 3) m, a subset of its vertices
    (for its projected box); ``centre`` (3,) m, its bounding box's centre; ``radius_m``, the
    largest distance of a vertex from it; ``up`` (3,), the world's up in its frame."""

    points: np.ndarray
    centre: np.ndarray
    radius_m: float
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))


@dataclass
class SyntheticImage:
    """One image of size S: ``rgb`` (S, S, 3) uint8, ``depth`` (S, S) m (0 none), ``K`` (3, 3)
    its intrinsics; per object, target first: ``obj_ids``, ``poses`` T_cam_obj (4, 4) m,
    ``masks`` and ``visible`` (S, S) bool; ``visib_fract`` of the target; ``background``, the
    background's source; ``light``, 'flat' or 'directional'."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    obj_ids: list[int]
    poses: list[np.ndarray]
    masks: list[np.ndarray]
    visible: list[np.ndarray]
    visib_fract: float
    background: str
    light: str


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class ImageMaker:
    """Makes :class:`SyntheticImage` s of the objects ``models`` ({obj_id: ObjectModel}) with
    ``renderer`` (holding the same obj_ids), for a real camera ``K`` (3, 3) of ``image_wh``
    (width, height) px; ``params`` a SynthesizeParams; ``backgrounds`` a Backgrounds."""

    def __init__(self, models: dict[int, ObjectModel], renderer: MeshRenderer, K: np.ndarray,
                 image_wh: tuple[int, int], params, backgrounds):
        self.models = models
        self.renderer = renderer
        self.K = np.asarray(K, dtype=np.float64)
        self.image_wh = (int(image_wh[0]), int(image_wh[1]))
        self.p = params
        self.backgrounds = backgrounds
        self.size = renderer.size

    def crop_view(self, obj_id: int, T_view: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The view moved off the optical axis (``off_axis`` of the image), and the crop
        intrinsics K' (3, 3) of a window around the object's projected box."""
        w, h = self.image_wh
        spread = self.p.off_axis * rng.uniform(-0.5, 0.5, 2) * np.array([w, h])
        uv = np.array([self.K[0, 2] + spread[0], self.K[1, 2] + spread[1], 1.0])
        T = off_axis(T_view, np.linalg.solve(self.K, uv))
        box = object_box(self.K, T, self.models[obj_id].points)
        margin = rng.uniform(*sorted(self.p.crop_margin))
        offset = rng.uniform(-self.p.crop_offset, self.p.crop_offset, 2)
        crop = crop_around_box(box, margin, self.size, offset)
        return T, crop_intrinsics(self.K, crop)

    def place_occluder(self, target: int, T_target: np.ndarray, K_crop: np.ndarray, full_pixels: int,
                       rng: np.random.Generator) -> tuple[int, np.ndarray] | None:
        """(obj_id, T_cam_obj) of an occluder in front of the target that leaves a share of it
        in ``occluder_visible`` visible (the closest try of ``occluder_tries``, at least
        ``min_visible``), or None."""
        others = [k for k in self.models if k != target]
        if not others:
            return None
        lo_v, hi_v = sorted(self.p.occluder_visible)
        tm = self.models[target]
        c_t = T_target[:3, :3] @ tm.centre + T_target[:3, 3]
        uv_t = (K_crop @ c_t)[:2] / c_t[2]
        reach = 0.7  # occluder centre's distance from the target's, in sums of their image radii
        best, best_gap = None, np.inf
        for _ in range(int(self.p.occluder_tries)):
            occ = others[int(rng.integers(len(others)))]
            om = self.models[occ]
            far = c_t[2] - tm.radius_m - om.radius_m
            near = max(om.radius_m + 0.05, 0.35 * c_t[2])
            if far <= om.radius_m + 0.02:
                continue
            z = rng.uniform(min(near, far), far)
            rho = K_crop[0, 0] * (tm.radius_m / c_t[2] + om.radius_m / z)
            phi = rng.uniform(0, 2 * np.pi)
            uv = uv_t + reach * rng.uniform(0.6, 1.2) * rho * np.array([np.cos(phi), np.sin(phi)])
            c_o = z * np.linalg.solve(K_crop, np.array([uv[0], uv[1], 1.0]))
            R = _random_rotation(rng)
            T_occ = np.eye(4)
            T_occ[:3, :3], T_occ[:3, 3] = R, c_o - R @ om.centre
            labels, _ = self.renderer.segment(K_crop, {target: T_target, occ: T_occ})
            visib = float((labels == target).sum()) / full_pixels
            if lo_v <= visib <= hi_v:
                return occ, T_occ
            reach *= 0.75 if visib > hi_v else 1.3
            gap = lo_v - visib if visib < lo_v else visib - hi_v
            if visib >= self.p.min_visible and gap < best_gap:
                best, best_gap = (occ, T_occ), gap
        return best

    def _light(self, rng: np.random.Generator) -> DirectionalLight | None:
        if rng.random() >= self.p.directional_light_probability:
            return None
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3  # shining into the scene, from the camera's side
        ambient = float(rng.uniform(*sorted(self.p.light_ambient)))
        return DirectionalLight(direction=d / np.linalg.norm(d), ambient=ambient)

    def make(self, obj_id: int, T_view: np.ndarray, rng: np.random.Generator) -> SyntheticImage:
        """An image of ``obj_id`` from the viewpoint ``T_view`` (4, 4) (looking at its centre)."""
        from stages.memorization.augment import colour_jitter, smooth_shading

        for _ in range(_VIEW_TRIES):
            T, K_crop = self.crop_view(obj_id, T_view, rng)
            poses = {obj_id: T}
            if rng.random() < self.p.occluder_probability and len(self.models) > 1:
                full = int((self.renderer.segment(K_crop, poses)[0] == obj_id).sum())
                occluder = self.place_occluder(obj_id, T, K_crop, max(full, 1), rng) if full else None
                if occluder is not None:
                    poses[occluder[0]] = occluder[1]
            light = self._light(rng)
            res = self.renderer.render(K_crop, poses, light)
            if res.masks[obj_id].sum() >= _MIN_TARGET_PIXELS:
                break
        shade = smooth_shading(rng, self.size, self.p.shading)
        background, source = self.backgrounds.sample(rng)
        alpha = res.alpha[..., None]
        rgb = res.colour.astype(np.float32) * shade[..., None] + background.astype(np.float32) * (1.0 - alpha)
        rgb = colour_jitter(np.clip(rgb, 0, 255).astype(np.uint8), rng, self.p)
        ids = list(poses)
        n_all = int(res.masks[obj_id].sum())
        visib = float(res.visible[obj_id].sum()) / n_all if n_all else 0.0
        return SyntheticImage(rgb=rgb, depth=res.depth, K=K_crop, obj_ids=ids, poses=[poses[k] for k in ids],
                              masks=[res.masks[k] for k in ids], visible=[res.visible[k] for k in ids],
                              visib_fract=visib, background=source, light="flat" if light is None else "directional")
