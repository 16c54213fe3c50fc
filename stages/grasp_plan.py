"""Stage ``grasp_plan``: parallel-jaw grasps on each reconstructed mesh (paper Sec. III-D).

Antipodal contact pairs found by ray casting through the mesh, within the friction cone and
the stroke of a Schunk WSG 50-110 (pybullet_data's model), ranked by their epsilon quality
(soft-finger contacts, as GraspIt! computes it); each pair's most downward approach whose
gripper, swept along its approach, clears the mesh and the table is its grasp
(``stages.grasping.planner``). Writes per object ``object_<id>.json`` (grasps in the object
frame, best first, or why there is none) and ``object_<id>.png`` (the best drawn on the
mesh). Reads no simulator ground truth.
"""

from __future__ import annotations

from pipeline import Stage
from stages.grasping.params import GraspPlanParams


def run(ctx) -> None:
    from stages.grasping.object_grasps import plan_objects

    ctx.metrics["objects"] = plan_objects(ctx.inputs["meshes"], ctx.inputs["poses"] / "poses.json",
                                          ctx.outputs["grasps"], ctx.params.grasp_plan, ctx.progress, ctx.log)


STAGE = Stage(
    name="grasp_plan",
    run=run,
    inputs={"meshes": "mesh.meshes", "poses": "reconstruct.poses"},
    params={"grasp_plan": GraspPlanParams},
    outputs={"grasps": "grasps"},
    description="ranked antipodal parallel-jaw grasps on each mesh (WSG 50 model, epsilon quality, swept collisions)",
)
