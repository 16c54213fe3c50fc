"""Where the reconstruction goes when it starts from the true poses.

    .venv/bin/python bench/oracle_init.py [--gt-labels] [--store artifacts] [ARGS for poke run ...]

Brings the default (or the variant ARGS name, e.g. `-s reconstruct.losses.colour=0`) up to
`evaluate`, then runs the `reconstruct` stage's code once more, outside the store, on the same
inputs and params, with one change: every object's initial track is the ground truth, carried
into `pose_init`'s object frame at the first kept frame (T_t = G_t G_0^-1 T_init,0), so the
object frames, boxes and pose gauges are those of the stored run. With `--gt-labels` the
training labels are the simulator's segmentation (every frame, robot pixels unlabelled)
instead of the flow masks and their rest labels; the frames that share a pose twist stay
those of the flow masks.

Per object it prints the pose errors as `evaluate` defines them (mean / max, and the mean
over each rest segment of `pose_init`'s track), beside the stored run's and `pose_init`'s:
- an error the oracle start keeps small, but the stored run has, is the optimiser's: it
  stays in `pose_init`'s basin (the objective holds the truth, but cannot reach it from init);
- an error the oracle start grows as well is the objective's: its minimum is not at the truth.
Writes `bench/out/oracle_init` (.md and .json); the run's own files go to
`bench/out/oracle_init/` (overwritten). This reads the ground truth on purpose: it is an
evaluation of the objective, not a pipeline stage. Takes one `reconstruct` run (~7 min).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

import numpy as np

from poke_runs import evaluated_folders, output_path, poke, version_folder

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.config import RawConfig, build_schema, resolve  # noqa: E402
from pipeline.context import Context  # noqa: E402
from stages import reconstruct as reconstruct_stage  # noqa: E402
from stages.neural import labels as neural_labels  # noqa: E402
from stages.neural.params import ReconstructParams  # noqa: E402
from stages.evaluation.pose_errors import per_frame_pose_errors  # noqa: E402
from stages.geometry.transforms import invert  # noqa: E402
from stages.tracking.pose_tracks import read_pose_tracks  # noqa: E402
from stages.tracking.rest_registration import RestRegistrationParams, rest_segments  # noqa: E402


def oracle_tracks(init: dict, gt_frames: list[dict], names: dict[str, str], first: int) -> dict:
    """``pose_init``'s poses.json ``objects`` part with each matched object's T_world_object
    replaced by the truth in its object frame: G_t G_first^-1 T_init(first)."""
    out = json.loads(json.dumps(init))
    for k, frames in out.items():
        if k not in names:
            continue
        name = names[k]
        anchor = invert(np.array(gt_frames[first]["T_world_object"][name])) @ np.array(frames[first]["T_world_object"])
        for t, frame in enumerate(frames):
            frame["T_world_object"] = (np.array(gt_frames[t]["T_world_object"][name]) @ anchor).tolist()
    return out


def segmentation_labels(gt_dir: Path, kept: list[int], names: dict[str, str]) -> np.ndarray:
    """(F, H, W) uint8 training labels from the simulator's segmentation: proposal k -> k + 1."""
    import imageio.v3 as iio

    code = np.zeros(256, np.uint8)
    for o in json.loads((gt_dir / "gt.json").read_text())["objects"]:
        for k, name in names.items():
            if name == o["name"]:
                code[o["label"]] = int(k) + 1
    return np.stack([code[iio.imread(gt_dir / "segmentation" / f"{t:06d}.png")] for t in kept])


def error_summary(track: dict, gt_frames: list[dict], name: str, kept: list[int], segments: list[list[int]]) -> dict:
    rot, trans = per_frame_pose_errors(track, gt_frames, name, kept)
    index = {t: i for i, t in enumerate(kept)}
    return {"rot_mean_deg": round(float(rot.mean()), 3), "rot_max_deg": round(float(rot.max()), 3),
            "trans_mean_cm": round(float(trans.mean()), 3), "trans_max_cm": round(float(trans.max()), 3),
            "rests": [{"frames": [s[0], s[-1]], "rot_deg": round(float(rot[[index[t] for t in s]].mean()), 3),
                       "trans_cm": round(float(trans[[index[t] for t in s]].mean()), 3)} for s in segments]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gt-labels", action="store_true", help="train on the simulator's segmentation as labels")
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "oracle_init"))
    args, extra = ap.parse_known_args()
    store = Path(args.store)
    versions, folder = evaluated_folders(store, extra)

    recon = folder("reconstruct")
    manifest = json.loads((recon / "manifest.json").read_text())
    inputs = {}
    for key, ref in manifest["inputs"].items():
        inputs[key] = output_path(version_folder(store, ref["stage"], ref["version"]), ref["output"])
    schema = build_schema([("reconstruct", "reconstruct", ReconstructParams)])
    params = resolve(RawConfig(data={"reconstruct": manifest["params"]["reconstruct"]}), schema).params
    evaluation = json.loads(poke("show", f"evaluate@{versions['evaluate']}", "--json", "--store", str(store)))
    names = {str(r["proposal"]): name for name, r in evaluation["metrics"]["objects"].items()}
    gt_dir = folder("poke") / "gt"
    gt_frames = json.loads((gt_dir / "poses.json").read_text())["frames"]
    kept = json.loads(inputs["frames"].read_text())["kept"]

    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    (out / "init").mkdir(parents=True)
    init = json.loads((inputs["poses"] / "poses.json").read_text())
    init["objects"] = oracle_tracks(init["objects"], gt_frames, names, kept[0])
    init["note"] = "ground truth in pose_init's object frames (bench/oracle_init.py)"
    (out / "init" / "poses.json").write_text(json.dumps(init))
    inputs["poses"] = out / "init"
    if args.gt_labels:
        labels = segmentation_labels(gt_dir, kept, names)
        # neural_labels.training_labels calls it once, on the flow labels
        neural_labels.rest_frame_labels = lambda *a, **kw: labels
    log = logging.getLogger("oracle_init")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    outputs = {k: k for k in reconstruct_stage.STAGE.outputs}
    ctx = Context("reconstruct", "oracle", params, inputs, {}, outputs, out, log)
    for path in ctx.outputs.values():
        path.mkdir(parents=True, exist_ok=True)
    reconstruct_stage.run(ctx)

    runs = {"init": read_pose_tracks(folder("pose_init") / "poses"), "stored": read_pose_tracks(recon / "poses"),
            "oracle start": read_pose_tracks(ctx.outputs["poses"])}
    rows = {}
    for k, name in names.items():
        segments = rest_segments(np.asarray(runs["init"][int(k)]), kept, RestRegistrationParams().min_frames)
        rows[name] = {run: error_summary(tr[int(k)], gt_frames, name, kept, segments) for run, tr in runs.items()}
    title = "training labels: the simulator's segmentation" if args.gt_labels else "training labels: the stored run's"
    lines = ["# Reconstruction from the true poses", "", f"versions: {json.dumps(versions)}", "", title, "",
             "| object | run | rotation mean / max (°) | translation mean / max (cm) "
             "| per rest: rotation (°) / translation (cm) |",
             "|---|---|---|---|---|"]
    for name, by_run in rows.items():
        for run, r in by_run.items():
            rests = "; ".join(f"{s['frames'][0]}–{s['frames'][1]} {s['rot_deg']:.2f} / {s['trans_cm']:.3f}"
                              for s in r["rests"])
            lines.append(f"| {name} | {run} | {r['rot_mean_deg']:.3f} / {r['rot_max_deg']:.2f} | "
                         f"{r['trans_mean_cm']:.3f} / {r['trans_max_cm']:.3f} | {rests} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"versions": versions, "gt_labels": args.gt_labels,
                                                    "extra_args": extra, "objects": rows,
                                                    "train_s": ctx.metrics.get("train_s")}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
