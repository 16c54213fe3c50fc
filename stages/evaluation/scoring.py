"""Scoring a run against the simulator's ground truth (the ``evaluate`` stage's work).

Discovered objects are matched to the ground-truth object their initial masks overlap most.
Per object: ``init`` (mask IoU of the flow masks, accumulated over the frames where the object
has a mask, and ``pose_init``'s pose errors); the reconstruction (pose errors of the refined
tracks, Chamfer distance, F-score at 1 cm and normal consistency of the mesh against the true
model, both put in the world at the first kept frame with their own poses, no alignment
fitted, and the IoU of the rendered masks); the MaskFusion-like baseline (``MF``: its tracks
and TSDF mesh scored the same way, with the initial masks it was given); and the discovery
counts. Pose figures are also given over the frames in view and over the moving and resting
frames (``pose_errors.py``). Definitions: ``docs/metrics.md``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.params import non_negative, positive, share


@dataclass
class EvaluateParams:
    min_match_overlap: float = share(0.3)  # share of an object's mask pixels on the matched true object
    mesh_seed: int = non_negative(0)  # the seed of the mesh metrics' surface samples
    # a frame shows an object "in view" when its true segmentation holds at least this share
    # of the object's largest pixel count over the kept frames
    in_view_fraction: float = share(0.5)
    # a kept frame is "moving" when the object's true pose differs from the previous or the
    # next kept frame's by more than this turn or shift
    moving_rotation_deg: float = positive(0.05)
    moving_translation_m: float = positive(0.0001)


def match_objects(ours: dict, seg: dict, label_of_name: dict, object_ids, min_overlap: float, log) -> dict:
    """Discovered object id -> ground-truth name (most overlapped by its initial masks).

    ``ours`` and ``seg``: frame -> label image (H, W) (ours: k + 1 = object k; seg: the true
    labels, ``label_of_name``: name -> label). An object whose best match holds under
    ``min_overlap`` of its mask pixels matches none (a warning on ``log``)."""
    out = {}
    for obj in object_ids:
        k = obj + 1
        frames = [t for t in ours if (ours[t] == k).any()]
        counts = {name: sum(int(((ours[t] == k) & (seg[t] == lab)).sum()) for t in frames)
                  for name, lab in label_of_name.items()}
        total = sum(int((ours[t] == k).sum()) for t in frames)
        name = max(counts, key=counts.get)
        if total == 0 or counts[name] < min_overlap * total:
            log.warning("object %s matches no ground-truth object (best: %s, %d of %d px)", obj, name,
                        counts[name], total)
            continue
        out[obj] = name
    return out


def discovery_counts(proposals: dict, tracked) -> dict:
    """Movable proposals found (they have a track in ``tracked``), immovable ones pruned (poked,
    and no track), and proposals never poked (neither found nor pruned), from the ground
    truth's ``proposals`` {id: {"movable": bool, "pokes_executed": int}}; a proposal without
    ``pokes_executed`` counts as poked."""
    poked = {pid for pid, v in proposals.items() if v.get("pokes_executed", 1) > 0}
    movable = [pid for pid, v in proposals.items() if v["movable"]]
    immovable = [pid for pid, v in proposals.items() if not v["movable"]]
    return {"movable_found": sum(1 for pid in movable if int(pid) in tracked),
            "movable": len(movable),
            "immovable_pruned": sum(1 for pid in immovable if int(pid) not in tracked and pid in poked),
            "immovable": len(immovable),
            "not_poked": sum(1 for pid in proposals if pid not in poked)}


def read_labels(folder: Path, frames) -> dict:
    """Frame -> label image (H, W) of ``folder/<t:06d>.png`` for each of ``frames``."""
    import imageio.v3 as iio

    return {t: iio.imread(folder / f"{t:06d}.png") for t in frames}


@dataclass
class GroundTruth:
    """``poke``'s ground truth folder: ``gt.json`` (``info``: objects with name, label and model
    file, proposals), ``poses.json`` (``poses``: per frame, name -> T_world_object) and the
    true segmentation of the kept frames (``seg``)."""

    folder: Path
    info: dict
    poses: list[dict]
    seg: dict = field(default_factory=dict)

    @classmethod
    def load(cls, folder: Path, kept: list[int]) -> "GroundTruth":
        import json

        info = json.loads((folder / "gt.json").read_text())
        poses = json.loads((folder / "poses.json").read_text())["frames"]
        return cls(folder, info, poses, read_labels(folder / "segmentation", kept))

    @property
    def label_of_name(self) -> dict:
        return {o["name"]: o["label"] for o in self.info["objects"]}

    @property
    def model_of_name(self) -> dict:
        return {o["name"]: o["model"] for o in self.info["objects"]}


def mesh_scores(mesh_path: Path, track, truth: GroundTruth, name: str, t0: int, seed: int) -> dict:
    """Chamfer distance, F-score and normal consistency (``mesh_metrics``, rounded to 4 places)
    of the mesh ``mesh_path`` (object frame) placed at ``track[t0]`` against the true model of
    ``name`` at its true pose then, on the visible surfaces and (``*_whole``) on every face;
    None each when there is no mesh."""
    import numpy as np
    import trimesh

    from stages.evaluation.mesh_metrics import mesh_metrics

    keys = ("chamfer", "fscore", "normal_consistency")
    if not mesh_path.exists():
        return {k: None for k in keys} | {f"{k}_whole": None for k in keys}
    est = trimesh.load(mesh_path, force="mesh", process=False)
    est.apply_transform(track[t0])
    true = trimesh.load(truth.folder / truth.model_of_name[name], force="mesh", process=False)
    true.apply_transform(np.array(truth.poses[t0]["T_world_object"][name]))
    whole = mesh_metrics(est, true, seed=seed, whole=True)
    return ({k2: round(v, 4) for k2, v in mesh_metrics(est, true, seed=seed).items()}
            | {f"{k}_whole": round(whole[k], 4) for k in keys})


@dataclass
class Scores:
    """Per ground-truth object name: ``init``, ``ours`` and ``mf`` figures; the discovery
    counts; and the per-frame errors for the plot, name -> ({method: (rot, trans)}, in view)."""

    init: dict = field(default_factory=dict)
    ours: dict = field(default_factory=dict)
    mf: dict = field(default_factory=dict)
    discovery: dict = field(default_factory=dict)
    curves: dict = field(default_factory=dict)


@dataclass
class RunToScore:
    """What a run produced: the kept frames, the initial masks (frame -> label image), the
    tracks ({object id: (n, 4, 4)} of ``pose_init``, ``reconstruct`` and the baseline), the
    rendered masks (frame -> label image, the frames ``reconstruct`` rendered) and the mesh
    folders (``object_<id>.ply``)."""

    kept: list[int]
    masks: dict
    init: dict
    refined: dict
    mf: dict
    rendered: dict
    meshes: Path
    mf_meshes: Path

    @classmethod
    def load(cls, kept: list[int], masks: Path, init_poses: Path, recon_poses: Path, mf_poses: Path,
             rendered_masks: Path, meshes: Path, mf_meshes: Path) -> "RunToScore":
        """Read a run's outputs: label PNG folders, ``poses.json`` folders and mesh folders."""
        from stages.tracking.pose_tracks import read_pose_tracks

        rendered = [t for t in kept if (rendered_masks / f"{t:06d}.png").exists()]
        return cls(kept, read_labels(masks, kept), read_pose_tracks(init_poses), read_pose_tracks(recon_poses),
                   read_pose_tracks(mf_poses), read_labels(rendered_masks, rendered), meshes, mf_meshes)


def score_object(obj: int, name: str, run: RunToScore, truth: GroundTruth, p: EvaluateParams, scores: Scores) -> None:
    """Add object ``obj``'s (matched to ``name``) figures to ``scores``."""
    from stages.evaluation.pose_errors import in_view_frames, moving_frames, per_frame_pose_errors, pose_error_summary
    from stages.evaluation.pose_metrics import accumulated_iou

    kept, ours, seg, t0 = run.kept, run.masks, truth.seg, run.kept[0]
    k, lab = obj + 1, truth.label_of_name[name]
    frames = [t for t in kept if (ours[t] == k).any()]
    errors = {method: per_frame_pose_errors(track[obj], truth.poses, name, kept)
              for method, track in (("init", run.init), ("MF", run.mf), ("ours", run.refined)) if obj in track}
    view = in_view_frames([int((seg[t] == lab).sum()) for t in kept], p.in_view_fraction)
    moving = moving_frames([truth.poses[t]["T_world_object"][name] for t in kept], p.moving_rotation_deg,
                           p.moving_translation_m)
    scores.curves[name] = (errors, view)
    scores.init[name] = {"proposal": obj,
                         "mask_iou": round(accumulated_iou((ours[t] == k, seg[t] == lab) for t in frames), 4),
                         "mask_frames": len(frames), **pose_error_summary(*errors["init"], view, moving)}
    r = {"proposal": obj, **pose_error_summary(*errors["ours"], view, moving),
         **mesh_scores(run.meshes / f"object_{obj}.ply", run.refined[obj], truth, name, t0, p.mesh_seed)}
    if obj in run.mf:
        scores.mf[name] = {"proposal": obj, **pose_error_summary(*errors["MF"], view, moving),
                           **mesh_scores(run.mf_meshes / f"object_{obj}.ply", run.mf[obj], truth, name, t0,
                                         p.mesh_seed),
                           "mask_iou": scores.init[name]["mask_iou"]}
    r["mask_iou"] = round(accumulated_iou((run.rendered[t] == k, seg[t] == lab) for t in run.rendered), 4)
    r["mask_frames"] = len(run.rendered)
    scores.ours[name] = r


def score_run(run: RunToScore, truth: GroundTruth, p: EvaluateParams, log: logging.Logger) -> Scores:
    """Every discovered object's figures (see the module doc), matched to the ground truth."""
    names = match_objects(run.masks, truth.seg, truth.label_of_name, sorted(run.init), p.min_match_overlap, log)
    scores = Scores()
    for obj, name in names.items():
        score_object(obj, name, run, truth, p, scores)
    scores.discovery = discovery_counts(truth.info.get("proposals", {}), run.init)
    return scores
