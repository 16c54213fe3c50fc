"""How far `pose_init`'s track is from the truth at each rest, and what each ingredient of the
rest registration is worth.

    .venv/bin/python bench/rest_registration.py [--without KEY=VALUE ...] [--store artifacts]
                                                [ARGS for poke run ...]

Brings the default (or the variant ARGS name) up to `pose_init` only, then once more per
`--without` setting, each given alone on top of ARGS (a `pose_init.rest_registration.` key may
be given without that prefix). The default list takes out, one at a time, what
`stages/tracking/rest_registration.py` names as what makes a rest's registration accurate: the averaged
depth (`view_frames=1`), the visibility test (`visible_tolerance_m=0`), the turned starts
(`yaw_starts_deg=[0]`), the radii down to 2.5 mm (the 15 / 7.5 / 3.75 mm of before), and the
registration itself (`enabled=false`: the chained track alone).

For each run and object (a track matched to the simulated object nearest its first-frame
origin), the rotation (deg) and translation (cm) errors as `evaluate` defines them (relative
to the first kept frame, over the kept frames): mean and max over all frames, and the mean
over each rest segment after the first. It reads the simulator's ground truth: it is an
evaluation, not a stage. Writes `bench/out/rest_registration` (.md and .json).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from poke_runs import output_path, poke, run_versions, version_folder

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stages.evaluation.pose_metrics import relative_pose_errors  # noqa: E402
from stages.tracking.pose_tracks import read_pose_tracks  # noqa: E402
from stages.tracking.rest_registration import RestRegistrationParams, rest_segments  # noqa: E402

PREFIX = "pose_init.rest_registration."
WITHOUT = ("view_frames=1", "visible_tolerance_m=0", "yaw_starts_deg=[0]", "icp_radii_m=[0.015,0.0075,0.00375]",
           "enabled=false")


def match_objects(tracks: dict, gt_frames: list[dict], first: int) -> dict:
    """Track id -> the simulated object whose true position at frame ``first`` is nearest the
    track's origin there (the first mask's centroid)."""
    truth = gt_frames[first]["T_world_object"]
    def distance(name: str, T) -> float:
        return float(np.linalg.norm(np.asarray(truth[name])[:3, 3] - np.asarray(T[first])[:3, 3]))

    return {k: min(truth, key=lambda name: distance(name, T)) for k, T in tracks.items()}


def track_errors(store: Path, extra: list[str]) -> dict:
    """Bring `pose_init` up to date under ``extra``; per object its errors (see the module doc)."""
    versions = run_versions(poke("run", "pose_init", "--store", str(store), *extra))
    pose_dir = version_folder(store, "pose_init", versions["pose_init"])
    manifest = json.loads((pose_dir / "manifest.json").read_text())
    frames_dir = version_folder(store, "frames", manifest["inputs"]["frames"]["version"])
    kept = json.loads(output_path(frames_dir, "frames").read_text())["kept"]
    poke_dir = version_folder(store, "poke", manifest["inputs"]["recording"]["version"])
    gt_frames = json.loads((poke_dir / "gt" / "poses.json").read_text())["frames"]
    tracks = read_pose_tracks(output_path(pose_dir, "poses"))
    out = {"pose_init": versions["pose_init"], "objects": {}}
    min_frames = RestRegistrationParams().min_frames
    for k, name in match_objects(tracks, gt_frames, kept[0]).items():
        track = np.asarray(tracks[k])
        rot, trans = relative_pose_errors([track[t] for t in kept],
                                          [np.array(gt_frames[t]["T_world_object"][name]) for t in kept])
        index = {t: i for i, t in enumerate(kept)}
        rests = []
        for seg in rest_segments(track, kept, min_frames)[1:]:
            ii = [index[t] for t in seg]
            rests.append({"frames": [seg[0], seg[-1]], "rot_deg": round(float(rot[ii].mean()), 3),
                          "trans_cm": round(float(trans[ii].mean()), 3)})
        outcomes = [r["outcome"] for r in manifest["metrics"]["objects"].get(str(k), {}).get("rest_segments", [])]
        out["objects"][name] = {"track": k, "rot_mean_deg": round(float(rot.mean()), 3),
                                "rot_max_deg": round(float(rot.max()), 3),
                                "trans_mean_cm": round(float(trans.mean()), 3),
                                "trans_max_cm": round(float(trans.max()), 3), "rests": rests, "outcomes": outcomes}
    return out


def table(runs: dict[str, dict]) -> list[str]:
    names = list(next(iter(runs.values()))["objects"])
    heads = [f"{n}: rot. mean / max (°); trans. mean / max (cm); per rest (°)" for n in names]
    lines = ["| run | pose_init | " + " | ".join(heads) + " |", "|---|---|" + "---|" * len(names)]
    for label, r in runs.items():
        cells = []
        for n in names:
            o = r["objects"].get(n)
            cells.append("—" if o is None else f"{o['rot_mean_deg']:.3f} / {o['rot_max_deg']:.2f}; "
                         f"{o['trans_mean_cm']:.3f} / {o['trans_max_cm']:.3f}; "
                         + " ".join(f"{x['rot_deg']:.2f}" for x in o["rests"]))
        lines.append(f"| {label} | {r['pose_init']} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--without", nargs="*", default=list(WITHOUT),
                    help="settings run one at a time beside the default "
                         "(KEY=VALUE; the rest_registration prefix may be left out)")
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "rest_registration"))
    args, extra = ap.parse_known_args()
    store = Path(args.store)
    runs = {"default": track_errors(store, extra)}
    print("\n".join(table(runs)), flush=True)
    for setting in args.without:
        key = setting if setting.startswith("pose_init.") else PREFIX + setting
        runs[setting] = track_errors(store, [*extra, "-s", key])
        print(table(runs)[-1], flush=True)
    lines = ["# The initial track at the rests (`bench/rest_registration.py`)", "",
             "Errors relative to the first kept frame, over the kept frames, as `evaluate`'s; per rest: the mean "
             "rotation error over each rest segment after the first. Each row below the default changes one "
             "setting.", "", *table(runs)]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(runs, indent=1))
    print(f"wrote {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
