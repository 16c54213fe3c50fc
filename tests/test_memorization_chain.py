"""The memorization chain end to end on the tiny scene: test_scenes -> synthesize -> train_pvnet
-> estimate_pose -> evaluate_memorization, as real `poke` subprocesses on a fresh store."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import POKE_CMD, REPO

TINY = ["-c", "configs/tiny.yaml"]


def _poke(store: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([*POKE_CMD, *args, "--store", str(store)], cwd=REPO, capture_output=True, text=True,
                          timeout=1500)
    if check and proc.returncode != 0:
        raise AssertionError(f"poke {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def _show(store: Path, spec: str) -> dict:
    return json.loads(_poke(store, "show", spec, "--json", *TINY).stdout)


@pytest.fixture(scope="module")
def memorized(tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("memorization_store")
    _poke(store, "run", "evaluate_memorization", *TINY)
    return store


@pytest.mark.slow
def test_tiny_chain_writes_bop_sets_weights_and_scores(memorized):
    from stages.memorization.bop import read_results_csv, read_scene_camera, read_scene_gt

    syn = Path(_show(memorized, "synthesize")["path"])
    synthetic = next(p for p in syn.rglob("objects.json") if p.parent.name == "synthetic").parent
    scene = next((synthetic / "train_synt").iterdir())
    cams, gts = read_scene_camera(scene / "scene_camera.json"), read_scene_gt(scene / "scene_gt.json")
    assert len(gts) == 24 and set(cams) == set(gts)
    assert all(np.allclose(g[0]["cam_R_m2c"] @ g[0]["cam_R_m2c"].T, np.eye(3), atol=1e-6) for g in gts.values())

    train = _show(memorized, "train_pvnet")
    assert train["metrics"]["samples"]["synthetic"] == 24
    assert train["metrics"]["loss_last"] < train["metrics"]["loss_first"]
    weights = Path(train["path"])
    assert next(weights.rglob("pvnet.safetensors")).stat().st_size > 10_000
    assert next(weights.rglob("losses.png")).stat().st_size > 1000

    est = _show(memorized, "estimate_pose")
    assert est["metrics"]["images"] == 4
    est_dir = Path(est["path"])
    for name in ("results_rgb.csv", "results_icp.csv"):
        rows = read_results_csv(next(est_dir.rglob(name)))
        assert all(np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-6) for r in rows)
    assert len(list(est_dir.rglob("previews/*.png"))) == 4

    ev = _show(memorized, "evaluate_memorization")
    box = ev["metrics"]["objects"]["box"]
    assert box["targets"] >= 1
    assert all(0.0 <= box[k] <= 1.0 for k in ("add_rgb", "add_icp", "cm5deg_icp", "proj5px_rgb", "found"))
    assert (Path(ev["path"]) / "tables" / "memorization.md").read_text().startswith("| object |")


def test_no_memorization_stage_but_evaluation_reads_any_ground_truth():
    from pipeline.project import Project

    dag = Project.find(REPO).dag()
    for stage in dag.stages.values():
        for local, ref in stage.input_refs.items():
            if ref.output == "gt":
                assert stage.name.startswith("evaluate"), f"stage '{stage.name}' input '{local}' reads {ref}"
