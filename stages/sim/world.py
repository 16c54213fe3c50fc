"""The simulated poking world in pybullet: table, UR5 with pusher, objects, RGB-D camera.

Everything is rebuilt from the ``scene`` stage's ``world.json``, so every stage that needs
the simulator (capture, poke) sees the same world. Physics runs at a fixed step in DIRECT
mode (headless, deterministic); images come from pybullet's TinyRenderer with the camera's
exact intrinsics, and depth passes through the Kinect-like noise model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from pipeline.params import choice, non_negative, positive
from stages.geometry.camera import PinholeCamera, gl_view_matrix, linearize_gl_depth
from stages.sim.depth_noise import DepthNoiseParams, apply_depth_noise
from stages.geometry.transforms import pose_to_transform, transform_to_pose
from stages.sim.object_models import ObjectSpec, procedural_texture
from stages.sim.scene_generator import GeneratorParams
from stages.robot.ur5_model import UR5_URDF, PusherParams


# ----------------------------------------------------------------------------- params
@dataclass
class TableParams:
    size_m: tuple[float, float, float] = positive((0.9, 1.1, 0.05))  # x, y, thickness (m)
    centre_xy: tuple[float, float] = (0.5, 0.0)  # world x, y (m)
    friction: float = non_negative(0.5)
    texture_seed: int = non_negative(7)


@dataclass
class CameraParams:
    """A Kinect-like RGB-D camera. The paper records 1344x648; the default is half of that."""

    width: int = positive(672)  # pixels
    height: int = positive(324)
    fx: float = positive(560.0)  # focal lengths, pixels
    fy: float = positive(560.0)
    position: tuple[float, float, float] = (1.08, 0.0, 0.56)  # world frame, metres
    look_at: tuple[float, float, float] = (0.52, 0.0, 0.0)
    near_m: float = positive(0.1)  # the renderer's clipping planes
    far_m: float = positive(3.0)
    fps: float = positive(10.0)  # frames per second while objects move


@dataclass
class RobotParams:
    backend: Literal["pybullet", "ur_rtde"] = choice("pybullet", "pybullet", "ur_rtde")
    urdf: str = UR5_URDF
    base_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)  # robot base in the world frame
    pusher: PusherParams = field(default_factory=PusherParams)
    # out of the camera's way, above and behind the base
    home_q: tuple[float, float, float, float, float, float] = (0.0, -2.2, 1.9, -1.27, -1.5708, 0.0)
    # above the table with the tool down: the seed of every inverse kinematics query
    ready_q: tuple[float, float, float, float, float, float] = (0.0, -1.6, 2.0, -1.97, -1.5708, 0.0)
    joint_state_rate_hz: float = positive(50.0)
    max_linear_speed: float = positive(0.25)  # m/s
    max_linear_accel: float = positive(1.0)  # m/s^2
    max_joint_speed: float = positive(1.5)  # rad/s
    max_joint_accel: float = positive(3.0)  # rad/s^2
    # in the UR controller's base frame (URDF "base": x points away from the table here)
    workspace_min: tuple[float, float, float] = (-0.95, -0.7, -0.02)
    workspace_max: tuple[float, float, float] = (0.3, 0.7, 0.8)
    tracking_stop_m: float = positive(0.015)  # deviation that triggers a protective stop
    host: str = "192.168.1.10"  # ur_rtde backend
    connect_timeout_s: float = positive(5.0)
    dry_run: bool = False


@dataclass
class PlacementParams:
    region_min: tuple[float, float] = (0.35, -0.3)  # world x, y, metres
    region_max: tuple[float, float] = (0.75, 0.3)
    min_gap_m: float = non_negative(0.06)  # free space between bird's-eye-view footprints
    max_tries: int = positive(2000)  # random positions tried per object


@dataclass
class PhysicsParams:
    timestep_s: float = positive(1.0 / 240.0)
    solver_iterations: int = positive(50)
    settle_s: float = non_negative(1.0)  # the objects settle this long before anything is recorded


@dataclass
class SceneParams:
    seed: int = non_negative(0)  # placement and depth noise
    objects: list[ObjectSpec] = field(default_factory=list)
    table: TableParams = field(default_factory=TableParams)
    camera: CameraParams = field(default_factory=CameraParams)
    robot: RobotParams = field(default_factory=RobotParams)
    placement: PlacementParams = field(default_factory=PlacementParams)
    depth_noise: DepthNoiseParams = field(default_factory=DepthNoiseParams)
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    # towards the renderer's directional light, world frame (need not be unit length)
    light_direction: tuple[float, float, float] = (0.4, -0.3, 1.0)
    # draws objects, camera, gap, table texture and light from a seed when enabled
    generator: GeneratorParams = field(default_factory=GeneratorParams)


# ----------------------------------------------------------------------------- world
DEFAULT_LIGHT = [0.4, -0.3, 1.0]  # towards the light where world.json names no "light_direction"

@dataclass
class Observation:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float metres after the noise model, NaN = no measurement
    depth_true: np.ndarray  # (H, W) float metres, inf where nothing is seen
    segmentation: np.ndarray  # (H, W) int: pybullet body id, -1 = background


class SimWorld:
    """A pybullet world built from ``world.json``. Use as a context manager."""

    def __init__(self, world_json: Path, depth_noise: DepthNoiseParams | None = None, noise_seed: int = 0):
        import pybullet as p

        self.p = p
        self.world_path = Path(world_json)
        self.desc = json.loads(self.world_path.read_text())
        base = self.world_path.parent
        self.cid = p.connect(p.DIRECT)
        self.depth_noise = depth_noise or DepthNoiseParams(enabled=False)
        self.noise_rng = np.random.default_rng(noise_seed)
        phys = self.desc["physics"]
        self.dt = phys["timestep_s"]
        p.resetSimulation(physicsClientId=self.cid)
        p.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.dt, numSolverIterations=phys["solver_iterations"], deterministicOverlappingPairs=1,
            physicsClientId=self.cid,
        )
        self.time_s = 0.0
        self.on_tick: list[Callable[["SimWorld"], None]] = []
        self._load_table(base)
        self.robot_id = p.loadURDF(
            str(base / self.desc["robot"]["urdf"]), self.desc["robot"]["base_xyz"], useFixedBase=True,
            flags=p.URDF_USE_MATERIAL_COLORS_FROM_MTL, physicsClientId=self.cid,
        )
        self.objects: dict[str, int] = {}
        for obj in self.desc["objects"]:
            pos, quat = obj["position"], obj["quaternion_xyzw"]
            uid = p.loadURDF(
                str(base / obj["urdf"]), pos, quat, useFixedBase=obj["fixed"], physicsClientId=self.cid,
            )
            self.objects[obj["name"]] = uid
        cam = self.desc["camera"]
        self.camera = PinholeCamera(np.array(cam["K"]), cam["width"], cam["height"])
        self.T_world_cam = np.array(cam["T_world_cam"])
        self._view = gl_view_matrix(self.T_world_cam)
        self._proj = self.camera.gl_projection(cam["near_m"], cam["far_m"])
        self.near, self.far = cam["near_m"], cam["far_m"]

    def _load_table(self, base: Path) -> None:
        p = self.p
        t = self.desc["table"]
        sx, sy, th = t["size_m"]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[sx / 2, sy / 2, th / 2], physicsClientId=self.cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[sx / 2, sy / 2, th / 2], physicsClientId=self.cid)
        self.table_id = p.createMultiBody(
            0, col, vis, [t["centre_xy"][0], t["centre_xy"][1], -th / 2], physicsClientId=self.cid,
        )
        p.changeDynamics(self.table_id, -1, lateralFriction=t["friction"], physicsClientId=self.cid)
        tex = base / t["texture"]
        if tex.is_file():
            tex_id = p.loadTexture(str(tex), physicsClientId=self.cid)
            p.changeVisualShape(self.table_id, -1, textureUniqueId=tex_id, physicsClientId=self.cid)

    # -- time -------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.cid)
            self.time_s += self.dt
            for hook in self.on_tick:
                hook(self)

    def settle(self, seconds: float) -> None:
        self.step(int(round(seconds / self.dt)))

    # -- sensing ----------------------------------------------------------------------
    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rgb (H, W, 3) uint8, true depth (H, W) metres (inf = nothing), segmentation (H, W)."""
        p = self.p
        w, h = self.camera.width, self.camera.height
        _, _, rgba, depth_buf, seg = p.getCameraImage(
            w, h, viewMatrix=self._view, projectionMatrix=self._proj, renderer=p.ER_TINY_RENDERER,
            shadow=0, lightDirection=self.desc.get("light_direction", DEFAULT_LIGHT), physicsClientId=self.cid,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
        depth_buf = np.asarray(depth_buf, dtype=np.float64).reshape(h, w)
        depth = linearize_gl_depth(depth_buf, self.near, self.far)  # z along the optical axis
        seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
        return rgb, depth, seg

    def observe(self) -> Observation:
        rgb, depth, seg = self.render()
        noisy = apply_depth_noise(depth, self.depth_noise, self.noise_rng)
        return Observation(rgb, noisy, depth, seg)

    # -- state ------------------------------------------------------------------------
    def object_pose(self, name: str) -> np.ndarray:
        pos, quat = self.p.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.cid)
        return pose_to_transform(np.array(pos), np.array(quat))

    def object_poses(self) -> dict[str, np.ndarray]:
        return {name: self.object_pose(name) for name in self.objects}

    def robot_contacts(self, names: list[str]) -> dict[str, int]:
        """Number of contact points between the arm (any link) and each named object now."""
        out = {}
        for name in names:
            pts = self.p.getContactPoints(bodyA=self.robot_id, bodyB=self.objects[name], physicsClientId=self.cid)
            out[name] = len(pts)
        return out

    def close(self) -> None:
        if self.cid is not None:
            self.p.disconnect(physicsClientId=self.cid)
            self.cid = None

    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_table_texture(path: Path, seed: int) -> None:
    """A light, mildly textured table top (wood-like stripes with speckle)."""
    import imageio.v3 as iio

    img = procedural_texture(seed, 256).astype(np.float64)
    img = 0.55 * 230 + 0.45 * img  # pale: the objects should stand out
    iio.imwrite(path, np.clip(img, 0, 255).astype(np.uint8))


def object_pose_dict(T: np.ndarray) -> dict:
    pos, quat = transform_to_pose(T)
    return {"position": pos.tolist(), "quaternion_xyzw": quat.tolist()}
