"""What the geometry metrics give a perfect reconstruction: each ground-truth object's own outer
surface, meshed by marching cubes of its exact signed distance at a voxel size, scored
against the ground truth by `stages.evaluation.mesh_metrics.mesh_metrics` (what `evaluate` uses).

    .venv/bin/python bench/mesh_ceiling.py [--voxels 0.001 0.002] [--store artifacts]
                                           [--json bench/out/mesh_ceiling.json] [-c FILE] [-s KEY=VALUE]

A model made of overlapping closed parts (pybullet's VHACD teddy, the default scene's "cat")
is meshed from the union's signed distance (the smallest over its parts), which is the outer
surface `mesh_metrics` samples. Objects come from the config's `poke` version (its `gt/`
folder; the default config without -c / -s). Besides the metrics it prints the share of
ground-truth surface samples that lie more than 5 mm from the remeshed surface (there should
be none: a large share means the ground truth's samples include surface that no outer mesh has).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from poke_runs import poke_cmd  # noqa: E402


def outer_signed_distance(mesh, points: np.ndarray) -> np.ndarray:
    """Signed distance (N,) metres of ``points`` (N, 3) to the union of ``mesh``'s closed
    parts (negative inside), or to ``mesh`` itself when it is one part."""
    import open3d as o3d

    from stages.evaluation.mesh_metrics import closed_parts

    parts, _ = closed_parts(mesh)
    out = np.full(len(points), np.inf)
    for part in parts or [mesh]:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(part.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(part.faces, np.uint32)))
        out = np.minimum(out, scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy())
    return out


def remesh(mesh, voxel_m: float):
    """Marching cubes of ``mesh``'s outer signed distance on a ``voxel_m`` grid (a trimesh)."""
    import trimesh
    from skimage import measure

    lo, hi = mesh.bounds[0] - 3 * voxel_m, mesh.bounds[1] + 3 * voxel_m
    axes = [np.arange(lo[i], hi[i] + voxel_m, voxel_m) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sd = outer_signed_distance(mesh, grid).reshape([len(a) for a in axes])
    verts, faces, _, _ = measure.marching_cubes(sd, 0.0, spacing=(voxel_m,) * 3)
    return trimesh.Trimesh(verts + lo, faces)


def far_share(mesh_gt, mesh_est, threshold_m: float = 0.005, seed: int = 1) -> float:
    """Share of ``mesh_gt``'s outer surface samples farther than ``threshold_m`` from ``mesh_est``."""
    import open3d as o3d

    from stages.evaluation.mesh_metrics import sample_surface

    points, _ = sample_surface(mesh_gt, 30000, seed)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh_est.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh_est.faces, np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    return float((d > threshold_m).mean())


def main() -> None:
    import trimesh

    from stages.evaluation.mesh_metrics import mesh_metrics

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.001, 0.002])
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--json", default="bench/out/mesh_ceiling.json")
    args, config_args = ap.parse_known_args()  # the rest (-c FILE, -s KEY=VALUE) picks the scene
    poke = subprocess.run([*poke_cmd(), "show", "poke", "--path", "--store", args.store, *config_args], cwd=REPO,
                          capture_output=True, text=True, check=True).stdout.strip()
    gt_dir = Path(poke) / "gt"
    gt = json.loads((gt_dir / "gt.json").read_text())
    rows = []
    for obj in gt["objects"]:
        true = trimesh.load(gt_dir / obj["model"], force="mesh", process=False)
        for voxel in args.voxels:
            est = remesh(true, voxel)
            m = mesh_metrics(est, true, seed=0)
            rows.append({"object": obj["name"], "voxel_mm": voxel * 1000, **{k: round(v, 4) for k, v in m.items()},
                         "gt_samples_over_5mm": round(far_share(true, est), 4)})
            print(json.dumps(rows[-1]), flush=True)
    out = REPO / args.json
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    lines = ["| object | voxel (mm) | C.D. (x1000 m²) | F @ 1 cm | N.C. | GT samples > 5 mm off |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['object']} | {r['voxel_mm']:g} | {r['chamfer']:.4f} | {r['fscore']:.3f} | "
              f"{r['normal_consistency']:.3f} | {r['gt_samples_over_5mm']:.3f} |" for r in rows]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
