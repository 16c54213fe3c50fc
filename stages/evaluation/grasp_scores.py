"""Grasp trials scored against the simulator's truth, per true object, beside an oracle's
(grasps planned on the true model, at the true pose, executed the same way), and the
calibration's error against the simulator's camera.

A trial succeeds when the gripper still holds something after the hold (its own sensing)
and the matched true object rose at least ``success_lift_share`` of the lift above where it
rested. Every movable object present in a test scene is one trial of its own: one never
found in the image, or found under another identity, is a failure ("not found"). Each
failure gets its reason: not found, no grasp planned, no clear grasp (every candidate
collided with the table or another object, or approached too tilted), out of reach
(inverse kinematics), stopped on the approach (a protective stop), missed (the estimated
pose at execution was off by more than ``missed_cm`` or ``missed_deg``) or slipped.

Units: metres inside; cm, degrees and mm in the report.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.params import positive, share
from stages.geometry.transforms import invert, rotation_angle


@dataclass
class GraspEvalParams:
    success_lift_share: float = share(0.5)  # the object rose at least this share of grasp.lift_m
    missed_cm: float = positive(2.0)  # a failed trial whose pose estimate was further off than this "missed"
    missed_deg: float = positive(15.0)
    min_match_overlap: float = share(0.3)  # as evaluate's: share of a discovered object's mask on its match


def failure_reason(trial: dict | None, pose_error: tuple[float, float] | None, p: GraspEvalParams) -> str:
    """Why a trial failed (``trial`` None: the object was not found)."""
    if trial is None:
        return "not found"
    if not trial["executed"]:
        reason = trial["reason"] or ""
        if reason == "no grasp planned":
            return "no grasp planned"
        return "out of reach" if reason.startswith("out of reach") else "no clear grasp"
    if trial.get("stopped"):
        return "stopped on the approach"
    if pose_error is not None and (pose_error[0] > p.missed_cm or pose_error[1] > p.missed_deg):
        return "missed"
    return "slipped"


def pose_error(T_world_est_true: np.ndarray, T_world_true: np.ndarray) -> tuple[float, float]:
    """(cm, deg) between an estimated and the true pose of the true model."""
    d = invert(T_world_true) @ T_world_est_true
    return float(np.linalg.norm(d[:3, 3]) * 100), float(np.degrees(rotation_angle(d[:3, :3])))


def score_trials(trials: list[dict], truth: list[dict], scenes: list[dict], name_of: dict[int, str],
                 T_recon_true: dict[int, np.ndarray], lift_m: float, p: GraspEvalParams) -> dict:
    """{true name: {trials, successes, success_rate, failures: {reason: n}, pose_error_cm (median)}}
    over every movable object present in ``scenes`` (test gt ``scenes.json`` entries).
    ``name_of``: trial obj_id -> true name; ``T_recon_true``: trial obj_id -> (4, 4) the true
    model's frame in the trial object's frame (identity for the oracle)."""
    by_scene: dict[tuple[int, str], tuple[dict, dict]] = {}
    for trial, t in zip(trials, truth):
        name = name_of.get(int(trial["obj_id"]))
        if name is not None:
            by_scene.setdefault((int(trial["scene_id"]), name), (trial, t))
    out: dict[str, dict] = {}
    for sc in scenes:
        for obj in sc["objects"]:
            if obj["fixed"]:
                continue
            name, k = obj["name"], int(sc["scene_id"])
            rec = out.setdefault(name, {"trials": 0, "successes": 0, "failures": Counter(), "errors_cm": []})
            rec["trials"] += 1
            trial, t = by_scene.get((k, name), (None, None))
            err = None
            if trial is not None and trial.get("executed"):
                T_true = np.asarray(t["before"][name])
                T_est = np.asarray(trial["T_world_object"]) @ T_recon_true[int(trial["obj_id"])]
                err = pose_error(T_est, T_true)
                rec["errors_cm"].append(err[0])
                rose = np.asarray(t["after"][name])[2, 3] - T_true[2, 3]
                if trial["holding"] and rose >= p.success_lift_share * lift_m:
                    rec["successes"] += 1
                    continue
            rec["failures"][failure_reason(trial, err, p)] += 1
    for rec in out.values():
        rec["success_rate"] = round(100.0 * rec["successes"] / rec["trials"], 1)
        rec["failures"] = dict(rec["failures"])
        errors = rec.pop("errors_cm")
        rec["pose_error_cm_median"] = round(float(np.median(errors)), 2) if errors else None
    return out


def calibration_error(calibration_json: Path, world_json: Path) -> dict:
    """{rot_err_deg, trans_err_mm} of ``calibrate``'s T_world_cam against the simulator's."""
    est = np.asarray(json.loads(Path(calibration_json).read_text())["T_world_cam"])
    true = np.asarray(json.loads(Path(world_json).read_text())["camera"]["T_world_cam"])
    d = invert(true) @ est
    return {"rot_err_deg": round(float(np.degrees(rotation_angle(d[:3, :3]))), 4),
            "trans_err_mm": round(float(np.linalg.norm(d[:3, 3]) * 1000), 3)}


def grasp_table(ours: dict, oracle: dict, calibration: dict) -> str:
    """Markdown: per object the success rate, the oracle's, the trials and the failures."""
    lines = ["| object | success (%) | oracle (%) | trials | failures (ours) | failures (oracle) |",
             "|---|---|---|---|---|---|"]
    for name in sorted(set(ours) | set(oracle)):
        a, b = ours.get(name, {}), oracle.get(name, {})
        fail = lambda r: ", ".join(f"{k} {v}" for k, v in sorted(r.get("failures", {}).items())) or "-"  # noqa: E731
        lines.append(f"| {name} | {a.get('success_rate', '-')} | {b.get('success_rate', '-')} | "
                     f"{a.get('trials', b.get('trials', 0))} | {fail(a)} | {fail(b)} |")
    lines.append("")
    lines.append(f"Calibration (`calibrate` against the simulator's camera): {calibration['rot_err_deg']:.3f} deg, "
                 f"{calibration['trans_err_mm']:.2f} mm.")
    return "\n".join(lines) + "\n"
