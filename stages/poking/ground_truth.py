"""The simulator's ground truth of a poking session, for evaluation only: which object each
proposal is, the objects' models, per-frame poses (``gt/``), and how far each object turned."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

#: the arm's label in the ground-truth segmentation images (objects are 1, 2, ...)
ROBOT_LABEL = 255


def match_proposals(proposals_dir: Path, gt_dir: Path, desc: dict) -> dict[int, str | None]:
    """Proposal id -> the simulated object most of its first-frame pixels belong to."""
    import imageio.v3 as iio

    labels = iio.imread(proposals_dir / "labels.png")
    seg = iio.imread(gt_dir / "segmentation" / "000000.png")
    names = [o["name"] for o in desc["objects"]]
    out: dict[int, str | None] = {}
    for pid in range(1, int(labels.max()) + 1):
        vals = seg[labels == pid]
        vals = vals[(vals > 0) & (vals != ROBOT_LABEL)]
        out[pid - 1] = names[int(np.bincount(vals).argmax()) - 1] if vals.size else None
    return out


def write_ground_truth(gt_dir: Path, desc: dict, world_dir: Path, frames: list[dict],
                       proposal_objects: dict[int, str | None], contacts: dict[str, int],
                       pokes_executed: dict[int, int] | None = None) -> None:
    """Write ``gt.json`` (objects, proposal id -> object, whether it is movable and how many
    pokes it got, ``contacts``: physics steps of arm contact per non-target object) and
    ``poses.json`` (``frames``: each recorded frame's
    object poses, 4x4 metres) into ``gt_dir``, and
    copy each object's model folder from ``world_dir`` to ``gt_dir/objects/<name>``."""
    objs = []
    for k, o in enumerate(desc["objects"]):
        src = (world_dir / o["model"]).parent
        dst = gt_dir / "objects" / o["name"]
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.urdf"))
        objs.append({"name": o["name"], "label": k + 1, "movable": not o["fixed"],
                     "model": f"objects/{o['name']}/model.obj"})
    gt = {
        "note": "simulator ground truth: only evaluation stages may read this",
        "segmentation": "segmentation/%06d.png: 0 background, k = objects[k-1].label, 255 robot",
        "objects": objs,
        "proposals": {str(pid): {"object": name, "movable": bool(name) and not next(
            o["fixed"] for o in desc["objects"] if o["name"] == name),
            "pokes_executed": (pokes_executed or {}).get(pid, 0)} for pid, name in proposal_objects.items()},
        "contacts_non_target_steps": contacts,
    }
    (gt_dir / "gt.json").write_text(json.dumps(gt, indent=2))
    (gt_dir / "poses.json").write_text(json.dumps({"frames": frames}))


def accumulated_yaw(log: list[dict], proposal_objects: dict[int, str | None]) -> dict[str, float]:
    """Per object name: the sum of |yaw change| (degrees) over the pokes of its proposal, from
    the poke log's ``sim_yaw_change_deg`` (simulator truth)."""
    out: dict[str, float] = {}
    for e in log:
        name = proposal_objects.get(e["proposal"])
        if name and "sim_yaw_change_deg" in e:
            out[name] = out.get(name, 0.0) + abs(e["sim_yaw_change_deg"][name])
    return out

