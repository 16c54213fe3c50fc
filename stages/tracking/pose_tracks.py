"""Per-frame object pose tracks on disk: ``poses.json`` plus one TUM trajectory per object."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.geometry.transforms import transform_to_pose


def write_pose_tracks(out: Path, tracks: dict[int, list[np.ndarray]], stamps_ns, note: str) -> None:
    """``tracks``: object id -> T_world_object (4, 4) for every recorded frame. Writes
    ``poses.json`` ({"frame": note, "objects": {id: [{index, stamp_ns, T_world_object}]}}) and
    ``object_<id>.tum`` (``t tx ty tz qx qy qz qw``, seconds and metres)."""
    out.mkdir(parents=True, exist_ok=True)
    data = {"frame": note, "objects": {}}
    for obj, poses in tracks.items():
        data["objects"][str(obj)] = [{"index": t, "stamp_ns": int(stamps_ns[t]),
                                      "T_world_object": np.asarray(T).tolist()} for t, T in enumerate(poses)]
        lines = []
        for t, T in enumerate(poses):
            pos, q = transform_to_pose(np.asarray(T))
            lines.append(f"{stamps_ns[t] / 1e9:.9f} {pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f} "
                         f"{q[0]:.7f} {q[1]:.7f} {q[2]:.7f} {q[3]:.7f}")
        (out / f"object_{obj}.tum").write_text("\n".join(lines) + "\n")
    (out / "poses.json").write_text(json.dumps(data))


def last_kept_index(kept, n_frames: int) -> np.ndarray:
    """(n_frames,) for every recorded frame, the position in ``kept`` of the last kept frame at
    or before it (0 before the first): a dropped frame (nothing moved) takes that frame's pose."""
    idx = np.searchsorted(np.asarray(kept), np.arange(n_frames), side="right") - 1
    return np.clip(idx, 0, None)


def read_pose_tracks(path: Path) -> dict[int, np.ndarray]:
    """``poses.json`` (or its folder) -> object id -> (n_frames, 4, 4) T_world_object."""
    path = Path(path)
    if path.is_dir():
        path = path / "poses.json"
    objects = json.loads(path.read_text())["objects"]
    return {int(k): np.array([f["T_world_object"] for f in v]) for k, v in objects.items()}
