"""The MaskFusion-like baseline's TSDF fusion on a synthetic sphere, the ablation variants and their table."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from conftest import POKE_CMD, REPO
from stages.baselines.maskfusion import BaselineTSDFParams, fuse_object
from stages.geometry.transforms import make_transform, rotation_about_z


def _sphere_frames(radius=0.05, centre_world=(0.0, 0.0, 0.6), n=8, w=160, h=120, f=150.0):
    """Depth/colour/mask of a sphere seen by a camera at the origin looking along +z, while the
    object (the sphere, its frame at the centre) turns about the camera's y axis."""
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u, dtype=float)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.asarray(centre_world)
    b = d @ c
    disc = b ** 2 - (c @ c - radius ** 2)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.clip(disc, 0, None)), 0.0)
    depth = (t * d[..., 2]).astype(np.float32)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[hit] = (200, 120, 40)
    frames, poses = [], {}
    for i in range(n):
        R = rotation_about_z(0.3 * i)[[0, 2, 1]][:, [0, 2, 1]]  # about the camera's y axis
        poses[i] = make_transform(R, c)
        frames.append((i, rgb, depth, hit))
    return frames, poses, K, w, h


@pytest.mark.parametrize("track", [False, True])
def test_tsdf_fusion_of_a_sphere_recovers_its_surface(track):
    frames, poses, K, w, h = _sphere_frames()
    p = BaselineTSDFParams(voxel_m=0.002, sdf_trunc_m=0.008, track_against_model=track)
    mesh, fused = fuse_object(frames, K, w, h, np.eye(4), poses, p)
    assert fused == len(frames)
    v = np.asarray(mesh.vertices)
    assert len(v) > 500
    r = np.linalg.norm(v, axis=1)  # the object frame is at the sphere's centre
    assert abs(np.median(r) - 0.05) < 0.002
    assert np.percentile(np.abs(r - 0.05), 90) < 0.004
    # the fused side spans the sphere's visible half or more (the object turned 2.1 rad)
    assert np.ptp(v[:, 0]) > 0.08 and np.ptp(v[:, 2]) > 0.08
    colours = np.asarray(mesh.vertex_colors)
    assert np.allclose(np.median(colours, axis=0), np.array([200, 120, 40]) / 255, atol=0.05)


def _config(*args: str) -> dict:
    out = subprocess.run([*POKE_CMD, "config", "--json", *args], cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_ablation_variants_change_only_the_reconstruction():
    full = _flat(_config("-c", "configs/ablations/full.yaml"))
    assert full == _flat(_config())  # "full" is the default
    expected = {"no_sparsity": {"reconstruct.losses.sparsity"},
                "sparsity_all_frames": {"reconstruct.losses.sparsity_depth"},
                "no_fg_sampling": {"reconstruct.sampling"},
                "no_stagewise": {"reconstruct.schedule.background_iterations", "reconstruct.schedule.object_iterations",
                                 "reconstruct.schedule.joint_iterations", "reconstruct.schedule.freeze_poses_first"},
                "no_rest_prior": {"reconstruct.losses.rest_rotation_prior",
                                  "reconstruct.losses.rest_translation_prior"}}
    for variant, keys in expected.items():
        cfg = _flat(_config("-c", f"configs/ablations/{variant}.yaml"))
        changed = {k for k in set(full) | set(cfg) if full.get(k) != cfg.get(k)}
        assert changed == keys, variant


def test_the_ablation_table_has_table_iii_shape_with_deltas_against_full(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "bench"))
    from ablation import table_iii

    metrics = {
        "full": {"cat": {"rot_mean_deg": 2.5, "trans_mean_cm": 0.3, "fscore": 0.95, "chamfer": 0.04},
                 "duck": {"rot_mean_deg": 1.2, "trans_mean_cm": 0.25, "fscore": 0.9}},
        "no_sparsity": {"cat": {"rot_mean_deg": 2.75, "trans_mean_cm": 0.296, "fscore": 0.9},
                        "duck": {"rot_mean_deg": 1.2, "trans_mean_cm": 0.3, "fscore": None}},
        "no_rest_prior": {"cat": {"rot_mean_deg": 4.0, "trans_mean_cm": 0.5, "fscore": 0.952}},
    }
    head, sep, *rows = table_iii(metrics)
    assert head == ("| variant | cat: rot. mean (°) | cat: trans. mean (cm) | cat: F-score | duck: rot. mean (°) "
                    "| duck: trans. mean (cm) | duck: F-score |")
    assert sep == "|---|" + "---|" * 6
    assert [r.split(" | ")[0] for r in rows] == ["| full", "| no_sparsity", "| no_rest_prior"]
    # the baseline's row has no deltas; the others have theirs, signed, to 3 decimals
    assert rows[0] == "| full | 2.500 | 0.300 | 0.950 | 1.200 | 0.250 | 0.900 |"
    assert rows[1] == ("| no_sparsity | 2.750 (+0.250) | 0.296 (-0.004) | 0.900 (-0.050) | 1.200 (+0.000) "
                       "| 0.300 (+0.050) | — |")
    # an object a variant has no figures for reads as missing
    assert rows[2] == "| no_rest_prior | 4.000 (+1.500) | 0.500 (+0.200) | 0.952 (+0.002) | — | — | — |"
