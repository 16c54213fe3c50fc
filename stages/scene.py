"""Stage ``scene``: the world description (table, UR5 with pusher, camera, objects).

Objects are placed at seeded random, non-overlapping poses inside the placement region;
their textured models and URDFs are written next to ``world.json``. A real setup would
describe its table the same way, minus the objects (they are what the robot discovers).
"""

from __future__ import annotations

import json

from pipeline import Stage
from stages.sim.world import SceneParams


def run(ctx) -> None:
    from stages.geometry.camera import PinholeCamera, look_at
    from stages.robot.ur5_model import TIP_LINK, UR5_JOINTS, write_robot_urdf
    from stages.sim.placement import place_world_objects
    from stages.sim.scene_generator import apply_generator
    from stages.sim.world import write_table_texture

    p: SceneParams = apply_generator(ctx.params.scene)
    if not p.objects:
        raise ValueError("scene.objects is empty: a scene needs at least one object (see configs/default.yaml)")
    names = [o.name for o in p.objects]
    if len(set(names)) != len(names):
        raise ValueError(f"scene.objects names must be unique, got {names}")
    out = ctx.outputs["world"]
    out.mkdir(parents=True, exist_ok=True)
    p, objects = place_world_objects(p, out, ctx.progress, ctx.log)
    robot_urdf = write_robot_urdf(out / "robot" / "ur5_pusher.urdf", p.robot.pusher, p.robot.urdf)
    write_table_texture(out / "table.png", p.table.texture_seed)
    c = p.camera
    cam = PinholeCamera.from_fov(c.width, c.height, c.fx, c.fy)
    world = {
        "frame": "world: z up, perpendicular to the table top at z = 0",
        "objects": objects,
        "table": {"size_m": list(p.table.size_m), "centre_xy": list(p.table.centre_xy), "friction": p.table.friction,
                  "texture": "table.png", "top_z": 0.0},
        "robot": {"urdf": str(robot_urdf.relative_to(out)), "base_xyz": list(p.robot.base_xyz),
                  "home_q": list(p.robot.home_q), "joint_names": UR5_JOINTS, "tip_link": TIP_LINK},
        "camera": {"K": cam.K.tolist(), "width": c.width, "height": c.height, "near_m": c.near_m, "far_m": c.far_m,
                   "fps": c.fps, "T_world_cam": look_at(c.position, c.look_at).tolist()},
        "light_direction": list(p.light_direction),
        "physics": {"timestep_s": p.physics.timestep_s, "solver_iterations": p.physics.solver_iterations},
    }
    (out / "world.json").write_text(json.dumps(world, indent=2))
    ctx.metrics["objects"] = len(objects)
    ctx.metrics["fixed_objects"] = sum(o["fixed"] for o in objects)
    if p.generator.enabled:
        ctx.metrics["generated"] = {"seed": p.generator.seed, "objects": [o.name for o in p.objects],
                                    "camera_position": list(p.camera.position), "gap_m": p.placement.min_gap_m}


STAGE = Stage(
    name="scene",
    run=run,
    params={"scene": SceneParams},
    outputs={"world": "world"},
    description="world description: table, UR5 + pusher, camera, objects at seeded poses",
)
