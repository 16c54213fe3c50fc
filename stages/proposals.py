"""Stage ``proposals``: table plane and object proposals from the first RGB-D frame.

Plane segmentation (RANSAC), DBSCAN clustering of the points above the plane, and each
cluster's oriented bounding box in bird's-eye view (paper Sec. III-A).
"""

from __future__ import annotations

import json

from pipeline import Stage
from stages.perception.discovery import ProposalParams


def run(ctx) -> None:
    import imageio.v3 as iio
    import numpy as np

    from stages.geometry.camera import PinholeCamera
    from stages.perception.discovery import detect_proposals
    from stages.perception.previews import draw_proposals

    frame = ctx.inputs["frame"]
    info = json.loads((frame / "camera.json").read_text())
    rgb = iio.imread(frame / "rgb.png")
    depth_mm = iio.imread(frame / "depth.png").astype(np.float64)
    if depth_mm.shape != rgb.shape[:2]:
        raise ValueError(f"{frame}: depth {depth_mm.shape} and colour {rgb.shape[:2]} sizes differ")
    depth = np.where(depth_mm > 0, depth_mm * info["depth_unit_m"], np.nan)
    camera = PinholeCamera(np.array(info["K"]), info["width"], info["height"])
    T_world_cam = np.array(info["T_world_cam"])
    plane, proposals, labels = detect_proposals(depth, camera, T_world_cam, ctx.params.proposals)
    if not proposals:
        raise ValueError(
            f"no object proposal above the table in {frame / 'depth.png'}: the scene has no objects inside "
            f"proposals.region_min/max, or they are lower than proposals.min_height_m"
        )
    out = ctx.outputs["proposals"]
    out.mkdir()
    (out / "plane.json").write_text(json.dumps(plane.as_dict(), indent=2))
    (out / "proposals.json").write_text(json.dumps([pr.as_dict() for pr in proposals], indent=2))
    np.savez_compressed(out / "points.npz", **{f"proposal_{pr.id}": pr.points.astype(np.float32) for pr in proposals})
    iio.imwrite(out / "labels.png", labels)
    iio.imwrite(out / "preview.png", draw_proposals(rgb, proposals, camera, T_world_cam, plane))
    ctx.metrics["proposals"] = len(proposals)
    ctx.metrics["plane_inliers"] = plane.inliers
    ctx.metrics["plane_normal_tilt_deg"] = float(np.degrees(np.arccos(min(1.0, plane.normal[2]))))


STAGE = Stage(
    name="proposals",
    run=run,
    inputs={"frame": "capture.frame"},
    params={"proposals": ProposalParams},
    outputs={"proposals": "proposals"},
    description="table plane (RANSAC) and object proposals (DBSCAN, bird's-eye-view boxes)",
)
