"""The memorization oracle: the same synthetic set, training and estimation on the simulator's
true models instead of the reconstructed ones (``evaluate_oracle``'s work). The gap between its
figures and ours is what the reconstruction costs memorization.

Everything but the models and the recorded frames' labels is ours: the same params, the same
camera, backgrounds from the same recording (the objects cut out by the true segmentation),
the recorded frames with the true poses and segmentation, on the frames whose masks
``reconstruct`` rendered. The true models are in the test scenes' frames, so the estimates
need no mapping; the objects are the poking session's movable ones.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np


def true_meshes(poke_gt: Path, max_edge_m: float = 0.004, max_faces: int = 12000) -> dict[int, Any]:
    """{world index: trimesh.Trimesh} of the poking session's movable objects' true models
    (object frame, metres), subdivided to edges under ``max_edge_m`` (longer where that would
    give more than about ``max_faces`` faces, which the renderer would decimate) so their
    texture survives as vertex colours (the synthetic renderer colours vertices)."""
    import trimesh

    info = json.loads((Path(poke_gt) / "gt.json").read_text())
    out = {}
    for o in info["objects"]:
        if not o["movable"]:
            continue
        mesh = trimesh.load(Path(poke_gt) / o["model"], force="mesh", process=False)
        edge = max(max_edge_m, float(np.sqrt(mesh.area / (0.2 * max_faces))))
        mesh = mesh.subdivide_to_size(edge, max_iter=12)
        colours = mesh.visual.to_color().vertex_colors
        out[int(o["label"]) - 1] = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False)
    return out


def true_poses_json(poke_gt: Path, path: Path) -> Path:
    """Write the true per-frame poses in ``reconstruct``'s ``poses.json`` layout, keyed by world
    index (the true segmentation's label - 1), to ``path``."""
    info = json.loads((Path(poke_gt) / "gt.json").read_text())
    frames = json.loads((Path(poke_gt) / "poses.json").read_text())["frames"]
    objects = {str(o["label"] - 1): [{"index": t, "T_world_object": f["T_world_object"][o["name"]]}
                                     for t, f in enumerate(frames)] for o in info["objects"]}
    path.write_text(json.dumps({"frame": "simulator truth", "objects": objects}))
    return path


def run_oracle(poke_gt: Path, recording: Path, recon_masks: Path, test_recording: Path, test_gt: Path,
               synth_params, train_params, estimate_params, eval_params, workdir: Path, out_dir: Path, device,
               progress: Callable[..., Any], log: logging.Logger) -> dict:
    """Synthesize, train and estimate on the true models; score like ``evaluate_memorization``.
    Writes ``out_dir/weights/``, ``out_dir/poses/`` and ``out_dir/metrics.json``; -> metrics."""
    from stages.evaluation.memorization_scores import ObjectMapping, score_estimates, write_mapped_results
    from stages.memorization.backgrounds import Backgrounds, folder_images, recorded_backgrounds
    from stages.memorization.bop import read_models_info
    from stages.memorization.recognition import estimate_recording
    from stages.memorization.synthetic_set import build_synthetic_set
    from stages.memorization.training import save_model, train_pvnet
    from stages.memorization.training_data import build_training_set
    from stages.neural.determinism import deterministic_torch
    from stages.recording.reader import Recording

    meshes = true_meshes(poke_gt)
    rec = Recording(recording)
    seg = Path(poke_gt) / "segmentation"
    recorded = recorded_backgrounds(recording, seg, synth_params.background_frames,
                                    synth_params.background_dilation_px, progress)
    backgrounds = Backgrounds(synth_params.image_size, recorded, folder_images(synth_params.background_dir),
                              synth_params.background_mix, synth_params.background_window, synth_params.seed)
    synthetic = workdir / "oracle_synthetic"
    synth_metrics, _ = build_synthetic_set(meshes, rec.K, rec.image_size, backgrounds, synth_params, synthetic,
                                           None, progress, log)
    frames = sorted(int(f.stem) for f in Path(recon_masks).glob("*.png"))
    poses_json = true_poses_json(poke_gt, workdir / "oracle_poses.json")
    data = build_training_set(synthetic, recording, seg, poses_json, train_params, progress, log, frames)
    with deterministic_torch(train_params.threads, train_params.seed):
        model, history = train_pvnet(data, train_params, device, progress, log)
    save_model(model, data, train_params, synth_params.image_size, out_dir / "weights")
    est_metrics = estimate_recording(out_dir / "weights", synthetic / "models", test_recording, estimate_params,
                                     out_dir / "poses", progress, log)
    infos = read_models_info(synthetic / "models" / "models_info.json")
    names = {int(o["obj_id"]): o["name"] for o in json.loads((Path(test_gt) / "objects.json").read_text())["objects"]}
    mapping = {obj_id: ObjectMapping(obj_id, names[obj_id], obj_id, np.eye(4),
                                     bool(len(info.get("symmetries_discrete", []))
                                          or len(info.get("symmetries_continuous", []))))
               for obj_id, info in infos.items()}
    shares, mapped = score_estimates(out_dir / "poses" / "poses.json", test_gt, mapping, eval_params)
    write_mapped_results(mapped, out_dir / "bop")
    metrics = {"objects": shares, "synthesize_seconds": synth_metrics.get("seconds"),
               "train_seconds": round(history["seconds"], 1), "samples": {"synthetic": len(data.synthetic),
                                                                          "recorded": len(data.recorded)},
               "estimate": est_metrics}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
