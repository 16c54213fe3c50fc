"""A ready simulation session: the world built from ``world.json``, the arm at home, the
objects settled. ``capture`` and ``poke`` both start from exactly this state."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from stages.robot.interface import MotionLimits, Workspace
from stages.sim.world import SceneParams, SimWorld

#: simulated time zero of every recording (a fixed epoch keeps recordings reproducible)
EPOCH_NS = 1_700_000_000_000_000_000


def robot_base_in_world(params: SceneParams) -> np.ndarray:
    """``T_world_base``: the UR controller's base frame (the frame of robot-interface poses,
    URDF link ``base``) in the world. The URDF's ``base_link`` sits at ``robot.base_xyz``."""
    from stages.geometry.transforms import make_transform, rotation_about_z
    from stages.robot.ur5_model import T_BASELINK_BASE_YAW

    return make_transform(rotation_about_z(T_BASELINK_BASE_YAW), params.robot.base_xyz)


class SimSession:
    def __init__(self, world: SimWorld, arm):
        self.world = world
        self.arm = arm

    def stamp_ns(self) -> int:
        return EPOCH_NS + int(round(self.world.time_s * 1e9))


@contextmanager
def open_session(world_json: Path, params: SceneParams) -> Iterator[SimSession]:
    from stages.robot.pybullet_arm import PybulletArm

    r = params.robot
    world = SimWorld(Path(world_json), params.depth_noise, noise_seed=params.seed)
    try:
        T_world_base = robot_base_in_world(params)
        arm = PybulletArm(
            world,
            MotionLimits(r.max_linear_speed, r.max_linear_accel, r.max_joint_speed, r.max_joint_accel),
            Workspace(r.workspace_min, r.workspace_max),
            tracking_stop_m=r.tracking_stop_m,
            T_world_base=T_world_base,
        )
        world.settle(params.physics.settle_s)
        yield SimSession(world, arm)
    finally:
        world.close()
