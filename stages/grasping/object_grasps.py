"""Every reconstructed object's grasps, written and read back: ``object_<id>.json`` (the
object frame's grasps, best first, with the counts each test left or why there is none) and
``object_<id>.png`` (the best drawn on the mesh), docs/formats.md's grasp set."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from stages.grasping.gripper import ParallelJawGripper, load_wsg50
from stages.grasping.params import GraspPlanParams
from stages.grasping.planner import Grasp, GraspPlan, plan_grasps
from stages.grasping.previews import write_grasp_preview

GRIPPER_NAME = "schunk_wsg50_110"


def plan_json(object_id: int, plan: GraspPlan, gripper: ParallelJawGripper, seconds: float) -> dict:
    return {"object": int(object_id), "frame": "object", "gripper": GRIPPER_NAME, "stroke_m": gripper.stroke_m,
            "up": np.round(plan.up, 6).tolist(), "table_height_m": round(plan.table_height_m, 5),
            "grasps": [g.to_json() for g in plan.grasps], "counts": plan.counts, "pairs_tried": plan.pairs_tried,
            "reason": plan.reason, "seconds": round(seconds, 2)}


def plan_objects(meshes_dir: Path, poses_json: Path, out: Path, p: GraspPlanParams, progress,
                 log: logging.Logger) -> dict:
    """Plan every ``meshes_dir/object_<id>.ply`` (the world's up in each object frame from
    ``poses_json``, +z where it has none) into ``out``; -> per-object metrics {id: {grasps,
    best_quality, best_tilt_deg, seconds, reason}}. An object without a grasp is logged and
    kept, with the reason."""
    from stages.memorization.rendering import simplified
    from stages.memorization.synthetic_set import load_meshes, object_ups

    meshes = load_meshes(meshes_dir)
    ups = object_ups(poses_json) if Path(poses_json).is_file() else {}
    gripper = load_wsg50(p.stroke_m)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {}
    for oid in progress(sorted(meshes), desc="grasp_plan", unit="object"):
        t0 = time.monotonic()
        plan = plan_grasps(meshes[oid], ups.get(oid, np.array([0.0, 0.0, 1.0])), gripper, p)
        seconds = time.monotonic() - t0
        (out / f"object_{oid}.json").write_text(json.dumps(plan_json(oid, plan, gripper, seconds), indent=1))
        write_grasp_preview(simplified(meshes[oid], 20_000), plan.grasps[: p.preview_grasps], plan.up, gripper,
                            out / f"object_{oid}.png")
        best = plan.grasps[0] if plan.grasps else None
        metrics[str(oid)] = {"grasps": len(plan.grasps), "best_quality": round(best.quality, 5) if best else None,
                             "best_tilt_deg": round(best.tilt_deg, 2) if best else None,
                             "seconds": round(seconds, 2), "reason": plan.reason}
        if plan.reason:
            log.warning("object %d: no grasp: %s", oid, plan.reason)
        else:
            log.info("object %d: %d grasps, best quality %.4f, tilt %.1f deg, %.1f s", oid, len(plan.grasps),
                     best.quality, best.tilt_deg, seconds)
    return metrics


def load_grasps(path: Path) -> tuple[list[Grasp], dict]:
    """The grasps (best first) of one ``object_<id>.json`` and the whole record."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no grasp set at {path}: run grasp_plan")
    try:
        record = json.loads(path.read_text())
        grasps = [Grasp(np.asarray(g["T_object_grasp"], dtype=np.float64), g["width_m"], g["open_m"], g["quality"],
                        g["tilt_deg"], np.asarray(g["contacts"], dtype=np.float64)) for g in record["grasps"]]
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a grasp set ({err})") from None
    return grasps, record
