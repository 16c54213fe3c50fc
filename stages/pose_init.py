"""Stage ``pose_init``: initial per-frame pose tracks of each discovered object.

Scene flow and ICP chained frame to frame, the rests re-registered, the motion smoothed
(``stages/tracking/initial_tracks.py``). Written as ``poses.json`` and one TUM trajectory per
object (``stages/tracking/pose_tracks.py``).
"""

from __future__ import annotations

from pipeline import Stage
from stages.tracking.initial_tracks import PoseInitParams


def run(ctx) -> None:
    import json

    from stages.geometry.registration import one_openmp_thread
    from stages.recording.reader import Recording
    from stages.tracking.initial_tracks import track_objects
    from stages.tracking.pose_tracks import write_pose_tracks

    p: PoseInitParams = ctx.params.pose_init
    rec = Recording(ctx.inputs["recording"])
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    with one_openmp_thread():  # byte-identical tracks from run to run
        tracks, stats = track_objects(rec, ctx.inputs["masks"], ctx.inputs["flow"], ctx.inputs["robot_masks"],
                                      ctx.inputs["proposals"], kept, p, ctx.progress, ctx.log)
    write_pose_tracks(ctx.outputs["poses"], tracks, rec.stamps_ns(),
                      "T_world_object, metres; the object frame: first mask's centroid, world axes")
    ctx.metrics["objects"] = stats


STAGE = Stage(
    name="pose_init",
    run=run,
    inputs={"recording": "poke.recording", "flow": "flow.flow", "masks": "masks.masks", "frames": "frames.frames",
            "robot_masks": "robot_masks.masks", "proposals": "proposals.proposals"},
    params={"pose_init": PoseInitParams},
    outputs={"poses": "poses"},
    description="initial object pose tracks: scene flow + RANSAC least squares + ICP, chained; "
                "rest segments re-registered (JSON and TUM)",
)
