"""The repository itself: its stages load, its default config validates, `poke` runs on it."""

from __future__ import annotations

import subprocess
import sys

from conftest import POKE_CMD, REPO


def _poke_repo(tmp_path, *args):
    return subprocess.run(
        [*POKE_CMD, *args, "--store", str(tmp_path / "store")],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )


def test_repo_dag_loads_and_default_config_validates(tmp_path):
    proc = _poke_repo(tmp_path, "config")
    assert proc.returncode == 0, proc.stderr
    assert "configs/default.yaml" in proc.stdout
    assert _poke_repo(tmp_path, "dag").returncode == 0


def test_repo_status_on_a_fresh_store_lists_every_stage_as_never_run(tmp_path):
    proc = _poke_repo(tmp_path, "status")
    assert proc.returncode == 0, proc.stderr
    rows = [line.split() for line in proc.stdout.splitlines() if line.strip()]
    assert {"scene", "capture", "proposals", "poke"} <= {row[0] for row in rows}
    assert all("never run" in " ".join(row) for row in rows)


def test_unknown_key_in_repo_config_is_rejected(tmp_path):
    proc = _poke_repo(tmp_path, "status", "-s", "no_such_section.x=1")
    assert proc.returncode == 1
    assert "unknown config key 'no_such_section'" in proc.stderr


def test_importing_stage_declarations_stays_light():
    """`poke status` must start fast: stage modules keep torch/open3d/pybullet imports inside run()."""
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from pipeline.project import Project; Project.find(sys.argv[1]).load_stages();"
        "heavy = [m for m in ('torch', 'open3d', 'pybullet', 'cv2', 'trimesh') if m in sys.modules];"
        "print(','.join(heavy))"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(REPO)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""


def test_every_config_variant_validates(tmp_path):
    variants = sorted(p for p in (REPO / "configs").rglob("*.yaml") if p.name != "default.yaml")
    assert variants
    for path in variants:
        proc = _poke_repo(tmp_path, "config", "-c", str(path.relative_to(REPO)))
        assert proc.returncode == 0, f"{path}: {proc.stderr}"
