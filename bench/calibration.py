"""Whether `calibrate` comes back to the camera's transform from starts that are off by
centimetres and degrees.

    .venv/bin/python bench/calibration.py [--offsets 0/0 2/2 5/5 8/8] [--seeds 0 1 2]
        [--store artifacts] [--json bench/out/calibration.json] [ARGS for poke run ...]

Each offset `CM/DEG` moves the start (the recording's /tf_static transform, which in the
simulator is the true one) by CM centimetres and DEG degrees along a direction drawn from each
seed (`calibrate.start_offset_*`), runs the `calibrate` stage on the config's recording
(default: the default scene) and reads how far its result is from the recording's transform,
the residuals at the start and at the result (median depth error over the rendered arm's
pixels, share of them within `calibrate.agree_m`) and the stage's time. Writes the table as
Markdown beside the JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from poke_runs import poke_cmd

REPO = Path(__file__).resolve().parents[1]


def calibrate(store: Path, cm: float, deg: float, seed: int, extra: list[str]) -> dict:
    args = [*extra, "-s", f"calibrate.start_offset_m={cm / 100}", "-s", f"calibrate.start_offset_deg={deg}",
            "-s", f"calibrate.start_offset_seed={seed}", "--store", str(store)]
    subprocess.run([*poke_cmd(), "run", "calibrate", *args], cwd=REPO, check=True, capture_output=True, text=True)
    shown = json.loads(subprocess.run([*poke_cmd(), "show", "calibrate", "--json", *args], cwd=REPO, check=True,
                                      capture_output=True, text=True).stdout)
    result = json.loads((Path(shown["path"]) / "calibration" / "calibration.json").read_text())
    res = result["residuals"]
    return {"offset_cm": cm, "offset_deg": deg, "seed": seed, "error_cm": result["from_recorded"]["cm"],
            "error_deg": result["from_recorded"]["deg"], "frames_used": result["frames_used"],
            "start_depth_mm": res["start"]["median_depth_error_mm"], "start_agree": res["start"]["agreeing_share"],
            "result_depth_mm": res["result"]["median_depth_error_mm"], "result_agree": res["result"]["agreeing_share"],
            "seconds": round(json.loads((Path(shown["path"]) / "manifest.json").read_text())["duration_s"], 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--offsets", nargs="+", default=["0/0", "2/2", "5/5", "8/8"], help="CM/DEG start offsets")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--store", type=Path, default=REPO / "artifacts")
    ap.add_argument("--json", type=Path, default=REPO / "bench" / "out" / "calibration.json")
    args, extra = ap.parse_known_args()
    rows = []
    for offset in args.offsets:
        cm, deg = (float(x) for x in offset.split("/"))
        for seed in (args.seeds if cm or deg else args.seeds[:1]):
            rows.append(calibrate(args.store, cm, deg, seed, extra))
            print(json.dumps(rows[-1]), flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1))
    lines = ["| start off (cm / deg) | seed | result off (cm / deg) | depth error start → result (mm) | "
             "agreeing start → result | s |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['offset_cm']:g} / {r['offset_deg']:g} | {r['seed']} | "
              f"{r['error_cm']:.3f} / {r['error_deg']:.3f} | {r['start_depth_mm']} → {r['result_depth_mm']} | "
              f"{r['start_agree']:.3f} → {r['result_agree']:.3f} | {r['seconds']} |" for r in rows]
    args.json.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
