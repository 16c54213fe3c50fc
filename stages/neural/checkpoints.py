"""The trained scene on disk (``reconstruct``'s checkpoints), loaded back for ``mesh`` and
``evaluate``, and the refined object poses of every recorded frame.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from stages.neural.scene import DecomposedScene, build_scene


def save_scene(scene: DecomposedScene, out: Path, p, bg_box, object_boxes: dict, object_ids: list[int],
               kept: list[int], T_world_cam: np.ndarray) -> None:
    """``scene.safetensors`` (every tensor) and ``scene.json`` (what rebuilds the modules, the
    kept frames the pose parameters belong to, and the camera pose)."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in scene.state_dict().items()}
    save_file(state, str(out / "scene.safetensors"))
    meta = {"object_ids": object_ids, "background_box": bg_box,
            "object_boxes": {str(k): object_boxes[k] for k in object_ids},
            "frames": int(scene.T_init.shape[1]), "kept": list(map(int, kept)),
            "T_world_cam": np.asarray(T_world_cam).tolist(),
            "object_field": asdict(p.object_field), "background_field": asdict(p.background_field)}
    (out / "scene.json").write_text(json.dumps(meta, indent=1))


def load_scene(checkpoints: Path, device: str | torch.device = "cpu") -> tuple[DecomposedScene, dict]:
    """The trained scene from a ``reconstruct`` checkpoint folder, and its ``scene.json``."""
    from types import SimpleNamespace

    from safetensors.torch import load_file

    meta = json.loads((checkpoints / "scene.json").read_text())
    ids = meta["object_ids"]
    p = SimpleNamespace(object_field=SimpleNamespace(**meta["object_field"]),
                        background_field=SimpleNamespace(**meta["background_field"]))
    T0 = torch.eye(4).expand(len(ids), meta["frames"], 4, 4).clone()
    scene = build_scene(p, meta["background_box"], [meta["object_boxes"][str(k)] for k in ids], T0)
    state = load_file(str(checkpoints / "scene.safetensors"))
    if state["pose_free"].dim() == 2:  # a checkpoint from before per-object gauges: frame 0 held for all
        state["pose_free"] = state["pose_free"].expand(len(ids), -1, -1).clone()
        state["pose_mean_gauge"] = torch.zeros(len(ids), dtype=torch.bool)
    scene.load_state_dict(state)
    for prm in scene.parameters():
        prm.requires_grad_(False)
    return scene.to(device).eval(), meta


def refined_poses(scene: DecomposedScene, kept: list[int], n_frames: int) -> np.ndarray:
    """(K, n_frames, 4, 4) T_world_object for every recorded frame: a dropped frame (no object
    moved) takes the pose of the last kept frame before it."""
    from stages.tracking.pose_tracks import last_kept_index

    with torch.no_grad():
        T = scene.object_poses().cpu().double().numpy()
    return T[:, last_kept_index(kept, n_frames)]
