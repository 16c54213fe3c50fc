"""The simulated objects behave like real ones at rest: once settled they stay put."""

import numpy as np
import pybullet as pb

from stages.geometry.transforms import quat_to_matrix, rotation_angle
from stages.sim.object_models import ObjectSpec, prepare_object


def creep_at_rest(urdf, start_z: float, settle_s: float = 2.0, watch_s: float = 20.0, dt: float = 1 / 240):
    """Drop the object on a plane, let it settle for ``settle_s``, then return how far it turns
    (degrees) and moves (mm) over the next ``watch_s`` with nothing touching it."""
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=dt, numSolverIterations=50, physicsClientId=cid)
        pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid)
        # tilted a little about a horizontal axis: it lands rocking, as after a push
        uid = pb.loadURDF(str(urdf), [0, 0, start_z], pb.getQuaternionFromEuler([0.08, 0.05, 0.3]), physicsClientId=cid)
        for _ in range(int(settle_s / dt)):
            pb.stepSimulation(physicsClientId=cid)
        p0, q0 = pb.getBasePositionAndOrientation(uid, physicsClientId=cid)
        for _ in range(int(watch_s / dt)):
            pb.stepSimulation(physicsClientId=cid)
        p1, q1 = pb.getBasePositionAndOrientation(uid, physicsClientId=cid)
    finally:
        pb.disconnect(cid)
    turn = np.degrees(rotation_angle(quat_to_matrix(np.array(q0)).T @ quat_to_matrix(np.array(q1))))
    return float(turn), float(np.linalg.norm(np.subtract(p1, p0)) * 1000)


def test_a_settled_duck_does_not_creep_on_the_table(tmp_path):
    # the default scene's duck: a round bottom on one or a few contact points. With next to no
    # rolling friction (1e-4 m) it kept rocking and turned ~0.5 deg per 36 s at rest for good,
    # a drift no real duck has and no tracker can see
    spec = ObjectSpec(name="duck", shape="mesh", mesh="duck.obj", scale=0.05, upright_rpy_deg=(90, 0, 0),
                      texture="model")
    prepared = prepare_object(spec, tmp_path)
    turn, shift = creep_at_rest(prepared.urdf, prepared.half_height + 0.01)
    assert turn < 0.02 and shift < 0.02, (turn, shift)
