"""Stage ``capture``: the first RGB-D frame of the table, with its camera info.

The simulator is built from the scene, the arm waits at its home pose (out of the way) and
the objects settle; the frame is what the RGB-D camera sees then (depth noise included).
"""

from __future__ import annotations

import json

from pipeline import Stage
from stages.sim.world import SceneParams


def run(ctx) -> None:
    import imageio.v3 as iio
    import numpy as np

    from stages.sim.depth_noise import depth_to_millimetres
    from stages.sim.session import open_session

    p: SceneParams = ctx.params.scene
    with open_session(ctx.inputs["world"] / "world.json", p) as session:
        obs = session.world.observe()
        out = ctx.outputs["frame"]
        out.mkdir()
        iio.imwrite(out / "rgb.png", obs.rgb)
        iio.imwrite(out / "depth.png", depth_to_millimetres(obs.depth))
        cam = session.world.camera
        info = {"K": cam.K.tolist(), "width": cam.width, "height": cam.height,
                "T_world_cam": session.world.T_world_cam.tolist(), "stamp_ns": session.stamp_ns(),
                "depth_unit_m": 0.001, "frame_id": "camera_color_optical_frame"}
        (out / "camera.json").write_text(json.dumps(info, indent=2))
    ctx.metrics["valid_depth_fraction"] = float(np.isfinite(obs.depth).mean())


STAGE = Stage(
    name="capture",
    run=run,
    inputs={"world": "scene.world"},
    params={"scene": SceneParams},
    outputs={"frame": "frame"},
    description="first RGB-D frame and camera info",
)
