"""The reconstruction end to end (paper Sec. III-B): from the kept frames, their masks, the
initial object poses and the support plane to a trained decomposed scene, its refined poses,
rendered masks and previews.

A background field plus one VolSDF per discovered object, composed by summing densities,
trained on the kept frames with the paper's losses and its stage-wise schedule:
1. the background alone, on rays outside every object mask and every robot mask;
2. the objects alone, on rays inside the object masks, poses fixed;
3. everything jointly, poses included (half the rays inside the object masks, half over the
   image, none inside the robot masks); the poses are frozen for a short last phase.

Shapes: F kept frames, K objects. Units: metres, radians, seconds.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stages.neural.checkpoints import refined_poses, save_scene
from stages.neural.data import TrainingData, background_box, load_training_data, object_box
from stages.neural.labels import static_twist_index, training_labels
from stages.neural.mask_rendering import render_masks
from stages.neural.params import ReconstructParams
from stages.neural.previews import plot_losses, write_previews
from stages.neural.scene import DecomposedScene, build_scene, pose_gauges
from stages.neural.training import carve_solid_cores, train


@dataclass
class ReconstructionInputs:
    """Where the reconstruction reads its inputs."""

    recording: Path  # the recording (stages.recording.reader.Recording)
    frames: Path  # frames.json: {"kept": [frame index, ...]}
    masks: Path  # the flow masks: NNNNNN.png label images, object id k as k + 1
    robot_masks: Path  # NNNNNN.png, the robot's pixels > 0
    robot_depth: Path  # the arm's rendered depth per frame (stages.robot.arm_masks.load_arm_depth)
    poses: Path  # pose_init's folder: poses.json, each object's initial T_world_object per frame
    proposals: Path  # the proposals' folder: plane.json, the support plane n.x + offset = 0


@dataclass
class ReconstructionOutputs:
    """Where the reconstruction writes (folders, made when missing)."""

    checkpoints: Path  # scene.safetensors and scene.json (stages.neural.checkpoints)
    poses: Path  # the refined pose tracks of every recorded frame
    masks: Path  # the rendered object masks (stages.neural.mask_rendering.render_masks)
    previews: Path  # frame_NNNNNN.png, losses.png and losses.json


def reconstruct(inputs: ReconstructionInputs, outputs: ReconstructionOutputs, p: ReconstructParams,
                device: torch.device, progress, log) -> dict:
    """Train the decomposed scene on ``inputs`` with ``p`` on ``device`` and write ``outputs``.
    ``progress`` wraps long loops (tqdm-like), ``log`` is a ``logging.Logger``. Torch's global
    seed is the caller's to set (the fields' initialisation draws from it). Returns the metrics:
    objects, frames, device, iterations, train_s and render_s (s), the final losses (mean of
    the last 50 iterations), each object's beta (m) and the process's peak RSS (GB)."""
    from stages.recording.reader import Recording

    rec = Recording(inputs.recording)
    kept = json.loads(inputs.frames.read_text())["kept"]
    init = json.loads((inputs.poses / "poses.json").read_text())["objects"]
    if not init:
        raise ValueError(f"{inputs.poses}: no object pose tracks: nothing to reconstruct")
    plane_json = json.loads((inputs.proposals / "plane.json").read_text())
    plane = (np.asarray(plane_json["normal"]), float(plane_json["offset"]))
    data = load_training_data(rec, kept, inputs.masks, inputs.robot_masks, progress, plane)
    object_ids = sorted(int(k) for k in init)
    T_init = np.stack([[np.array(init[str(k)][t]["T_world_object"]) for t in kept] for k in object_ids])
    scene, boxes, bg_box = training_scene(data, object_ids, T_init, plane, p, device, progress, log)
    t0 = time.monotonic()
    history = train(scene, data, p, device, progress, log)
    train_s = time.monotonic() - t0
    save_scene(scene, outputs.checkpoints, p, bg_box, {k: boxes[k] for k in object_ids}, object_ids, kept,
               data.T_world_cam)
    write_refined_poses(outputs.poses, scene, object_ids, kept, rec.stamps_ns())
    t1 = time.monotonic()
    render_masks(scene, data, object_ids, p, device, outputs.masks, inputs.robot_depth, progress)
    write_previews(scene, data, p, device, outputs.previews)
    plot_losses(history, outputs.previews / "losses.png")
    (outputs.previews / "losses.json").write_text(json.dumps(history))
    return reconstruction_metrics(scene, object_ids, kept, device, history, train_s, time.monotonic() - t1)


def training_scene(data: TrainingData, object_ids: list[int], T_init: np.ndarray, plane: tuple[np.ndarray, float],
                   p: ReconstructParams, device: torch.device, progress, log):
    """The scene to train, on ``device``, and the boxes it was built with: ({id: (lo, hi)} in
    each object's frame, (lo, hi) of the background in the world frame), metres.

    Sets ``data.labels`` to the training labels (``stages.neural.labels.training_labels``:
    object i of the scene, in ``object_ids``' order, is label i + 1). The frames where an
    object has no flow mask share the previous frame's pose twist (``p.share_static_poses``);
    T_init (K, F, 4, 4) the initial T_world_object; ``plane`` (unit normal (3,), offset m)."""
    boxes = {k: object_box(data, k, T_init[i], p.box_margin_m) for i, k in enumerate(object_ids)}
    bg_box = background_box(data)
    log.info("background box %s; object boxes %s", bg_box, boxes)
    twists = static_twist_index(data.labels, object_ids) if p.share_static_poses else None
    data.labels = training_labels(data, object_ids, T_init, boxes, plane, p)
    twist_index = twists if twists is not None else torch.arange(len(data.kept)).expand(len(object_ids), -1)
    gauges = pose_gauges(twist_index, p.schedule.first_pose_min_share)
    log.info("first pose shared by %s of %d kept frames; centred on the mean twist: %s",
             [int((twist_index[i] == 0).sum()) for i in range(len(object_ids))], len(data.kept),
             [k for i, k in enumerate(object_ids) if gauges[i]])
    scene = build_scene(p, bg_box, [boxes[k] for k in object_ids], torch.as_tensor(T_init), twists,
                        gauges).to(device)
    if p.losses.solid_core > 0:
        scene.solid_cores = carve_solid_cores(data, T_init, [boxes[k] for k in object_ids], plane,
                                              p.solid_core_carving, progress)
        log.info("solid cores (cm^3): %s",
                 {k: round(c.volume_m3 * 1e6, 1) for k, c in zip(object_ids, scene.solid_cores)})
    return scene, boxes, bg_box


def write_refined_poses(out: Path, scene: DecomposedScene, object_ids: list[int], kept: list[int],
                        stamps_ns) -> None:
    """The trained poses as pose tracks of every recorded frame (``stamps_ns`` (N,) each
    frame's time stamp): a dropped frame takes the pose of the last kept frame before it."""
    from stages.tracking.pose_tracks import write_pose_tracks

    poses = refined_poses(scene, kept, len(stamps_ns))
    write_pose_tracks(out, {k: list(poses[i]) for i, k in enumerate(object_ids)}, stamps_ns,
                      "T_world_object, metres; refined by the reconstruction; object frame as in pose_init")


def reconstruction_metrics(scene: DecomposedScene, object_ids: list[int], kept: list[int], device: torch.device,
                           history: dict, train_s: float, render_s: float) -> dict:
    """What the ``reconstruct`` stage reports (see ``reconstruct``)."""
    import resource

    last = {k: float(np.mean(v[-50:])) for k, v in history.items() if k != "phase"}
    return {
        "objects": [str(k) for k in object_ids], "frames": len(kept), "device": str(device),
        "iterations": len(history["total"]), "train_s": round(train_s, 1),
        "render_s": round(render_s, 1), "final_losses": last,
        "beta_m": {str(k): float(o.beta()) for k, o in zip(object_ids, scene.objects)},
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),  # this process
    }
