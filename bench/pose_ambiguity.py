"""Whether the objectives prefer an object's true pose where it rests after a push.

    .venv/bin/python bench/pose_ambiguity.py [--object 2 --name duck] [--store artifacts] [ARGS for poke run ...]

Brings the default (or the variant ARGS name) up to `evaluate`, then, for every rest segment
of the object's `pose_init` track after the first (the ones `stages.tracking.rest_registration`
re-registers):
- the earlier rest registration (one frame, the whole model; the rest
  registration now averages the rest's depth, uses the visible model points only and several
  starts: `bench/rest_registration.py`): ICP (point-to-plane, radii 15 / 7.5 / 3.75 mm) of the
  object's proposal points against the segment's middle frame, started once from `pose_init`'s pose
  and once from the true pose; the rotation (deg) and translation (cm) errors of each start
  and end (errors as `evaluate` defines them: relative to the first frame);
- reconstruction: the trained scene's mean colour and depth L1 over the pixels of the
  object's projected box outside the robot's mask, in up to --frames-per-segment kept frames
  spread evenly over the segment, with the object's pose moved from the refined one (alpha 0)
  along the geodesic to the true one (alpha 1).
An objective whose minimum is not at the truth (ICP leaving the true pose, the scene's loss
rising towards it) cannot be fixed by optimising harder. Writes `bench/out/pose_ambiguity`
(.md and .json).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from poke_runs import evaluated_folders

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stages.neural.checkpoints import load_scene  # noqa: E402
from stages.neural.data import load_training_data  # noqa: E402
from stages.neural.mask_rendering import projected_box_rect  # noqa: E402
from stages.neural.params import SampleCounts  # noqa: E402
from stages.neural.renderers import render_rays_chunked  # noqa: E402
from stages.geometry.camera import PinholeCamera  # noqa: E402
from stages.geometry.transforms import invert, rotation_angle, transform_points  # noqa: E402
from stages.tracking.pose_tracks import read_pose_tracks  # noqa: E402
from stages.recording.reader import Recording  # noqa: E402
from stages.geometry.registration import icp  # noqa: E402
from stages.tracking.rest_registration import RestRegistrationParams, evenly_spaced, rest_segments  # noqa: E402
from stages.neural.se3 import se3_exp, se3_log  # noqa: E402

ALPHAS = (0.0, 0.5, 1.0)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(deg, cm) between two T_world_object of the same frame (both in the estimate's object frame)."""
    E = invert(T_est) @ T_true
    return float(np.degrees(rotation_angle(E[:3, :3]))), float(np.linalg.norm(E[:3, 3]) * 100)


def icp_from(model: np.ndarray, scene_w: np.ndarray, T_start: np.ndarray, p: RestRegistrationParams) -> np.ndarray:
    """The earlier rest registration's ICP of ``model`` (N, 3, object frame) placed at ``T_start``
    against the scene points (M, 3, world) near it -> the registered T_world_object."""
    from scipy.spatial import cKDTree

    model_w = transform_points(T_start, model)
    near = cKDTree(model_w).query(scene_w, distance_upper_bound=p.crop_m)[0] < p.crop_m
    C = np.eye(4)
    for radius in (p.crop_m, p.crop_m / 2, p.crop_m / 4):
        C, _, _ = icp(model_w, scene_w[near], C, radius, point_to_plane=True, normal_radius=p.normal_radius_m)
    return C @ T_start


def scene_loss(scene, data, k: int, frames: list[int], T_target: dict[int, np.ndarray],
               alpha: float) -> tuple[float, float]:
    """Mean colour L1 and depth L1 (mm, where measured) over the object's projected box in
    the scene's kept frames ``frames`` (data holding those frames, in that order), with
    object k's pose moved a share ``alpha`` of the way to ``T_target[i]``."""
    counts = SampleCounts()
    obj = scene.objects[k]
    lo, hi = obj.lo.numpy().astype(np.float64), obj.hi.numpy().astype(np.float64)
    saved = scene.T_init.clone()
    colour = depth = 0.0
    n = nd = 0
    try:
        for j, i in enumerate(frames):
            T_now = scene.object_poses(torch.tensor([i]))[k, 0].double().numpy()
            D = torch.as_tensor(invert(T_now) @ T_target[i])
            T_a = T_now @ se3_exp(alpha * se3_log(D)).numpy()
            xi = se3_exp(scene.frame_twists()[k, i].double()).numpy()
            scene.T_init[k, i] = torch.as_tensor(T_a @ np.linalg.inv(xi), dtype=torch.float32)
            rect = projected_box_rect(T_now, lo, hi, data)
            if rect is None:
                continue
            u0, v0, u1, v1 = rect
            vv, uu = (a.ravel() for a in np.mgrid[v0:v1, u0:u1])
            free = ~data.robot[j, vv, uu].numpy()  # no rays in robot masks, as in training
            vv, uu = vv[free], uu[free]
            b = data.batch(np.full(len(vv), j), vv, uu, "cpu")
            out = render_rays_chunked(scene, b["origins"], b["dirs"], torch.full((len(vv),), i), counts,
                                        depth_hint=b["depth"])
            colour += float((out["rgb"] - b["rgb"]).abs().mean(-1).sum())
            n += len(vv)
            valid = b["depth"] > 0
            depth += float((out["depth"] - b["depth"]).abs()[valid].sum())
            nd += int(valid.sum())
    finally:
        scene.T_init.copy_(saved)
    return colour / max(n, 1), depth / max(nd, 1) * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", type=int, default=2, help="discovered object id (its pose_init track)")
    ap.add_argument("--name", default="duck", help="its ground-truth object's name")
    ap.add_argument("--frames-per-segment", type=int, default=8,
                    help="kept frames of each rest segment the scene's loss is rendered in (spread evenly; "
                         "the box's last rest spans 260 kept frames, which took 20 min at every second one)")
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "pose_ambiguity"))
    args, extra = ap.parse_known_args()
    store = Path(args.store)
    versions, folder = evaluated_folders(store, extra)

    torch.set_grad_enabled(False)
    rec = Recording(folder("poke") / "recording.mcap")
    w, h = rec.image_size
    cam = PinholeCamera(rec.K, w, h)
    T_wc = rec.T_world_cam
    kept = json.loads((folder("frames") / "frames.json").read_text())["kept"]
    gt = json.loads((folder("poke") / "gt" / "poses.json").read_text())["frames"]
    track = np.asarray(read_pose_tracks(folder("pose_init") / "poses")[args.object])
    props = folder("proposals") / "proposals"
    plane = json.loads((props / "plane.json").read_text())
    normal, offset = np.asarray(plane["normal"]), float(plane["offset"])
    with np.load(props / "points.npz") as npz:
        model = transform_points(invert(track[kept[0]]), npz[f"proposal_{args.object}"].astype(np.float64))
    scene, meta = load_scene(folder("reconstruct") / "checkpoints")
    k = meta["object_ids"].index(args.object)
    scene_kept = meta["kept"]
    T_ours = scene.object_poses().double().numpy()[k]
    G = {t: np.array(gt[t]["T_world_object"][args.name]) for t in kept}
    # the truth in the estimate's object frame: attached to the true object at the first frame
    anchor_init = invert(G[kept[0]]) @ track[kept[0]]
    anchor_ours = invert(G[kept[0]]) @ T_ours[0]
    robot_dir = folder("robot_masks") / "masks"
    p = RestRegistrationParams()
    rows = []
    segments = rest_segments(track, kept, p.min_frames)[1:]
    for seg in segments:
        t = seg[len(seg) // 2]
        depth = rec.frame(t).depth.astype(np.float64)
        robot = iio.imread(robot_dir / f"{t:06d}.png") > 0
        pts = transform_points(T_wc, cam.backproject(depth, ~robot)[0])
        pts = pts[pts @ normal + offset > 0.004]
        truth = G[t] @ anchor_init
        row = {"segment": [seg[0], seg[-1]], "frame": t}
        for start, T0 in (("init", track[t]), ("truth", truth)):
            before = pose_error(T0, truth)
            row[f"icp_from_{start}"] = {"start": before, "end": pose_error(icp_from(model, pts, T0, p), truth)}
        idx = evenly_spaced([scene_kept.index(s) for s in seg if s in scene_kept], args.frames_per_segment)
        row["ours"] = pose_error(T_ours[scene_kept.index(t)], G[t] @ anchor_ours)
        data = load_training_data(rec, [scene_kept[i] for i in idx], folder("masks") / "masks", robot_dir,
                                  lambda x, **kw: x)
        target = {i: G[scene_kept[i]] @ anchor_ours for i in idx}
        row["scene_loss"] = {str(a): scene_loss(scene, data, k, idx, target, a) for a in ALPHAS}
        rows.append(row)
        print(json.dumps(row), flush=True)
    lines = [f"# {args.name} (object {args.object}): does each objective prefer the true rest pose?", "",
             f"versions: pose_init {versions['pose_init']}, reconstruct {versions['reconstruct']}", "",
             "| rest segment (frame) | ICP from init: start → end (°, cm) | ICP from truth: end (°, cm) "
             "| ours (°, cm) | "
             "scene colour / depth (mm) L1 at ours → halfway → truth |", "|---|---|---|---|---|"]
    for r in rows:
        a, b = r["icp_from_init"], r["icp_from_truth"]
        sl = " → ".join(f"{c:.5f} / {d:.3f}" for c, d in r["scene_loss"].values())
        lines.append(f"| {r['segment'][0]}–{r['segment'][1]} ({r['frame']}) | "
                     f"{a['start'][0]:.2f}, {a['start'][1]:.3f} → "
                     f"{a['end'][0]:.2f}, {a['end'][1]:.3f} | {b['end'][0]:.2f}, {b['end'][1]:.3f} | "
                     f"{r['ours'][0]:.2f}, {r['ours'][1]:.3f} | {sl} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"versions": versions, "segments": rows}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
