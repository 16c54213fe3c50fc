"""The generated scene family (``scene.generator``): a seed draws the same scene every time,
within the configured ranges, with the placement region in the camera's view; the ``scene``
stage builds a world from it whose objects stand on the table in view of the camera."""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import POKE_CMD, REPO
from stages.sim.scene_generator import GeneratorParams, draw_scene, footprint_radius, region_in_view
from stages.sim.world import CameraParams, SceneParams

REGION = ((0.35, -0.3), (0.75, 0.3))


def test_a_seed_draws_the_same_scene_within_the_configured_ranges():
    cam = CameraParams()
    p = GeneratorParams(enabled=True)
    kinds, cameras = set(), set()
    for seed in range(16):
        g = dataclasses.replace(p, seed=seed)
        a, b = draw_scene(g, cam, *REGION), draw_scene(g, cam, *REGION)
        assert a == b, seed
        movable = [o for o in a.objects if not o.fixed]
        fixed = [o for o in a.objects if o.fixed]
        assert 1 <= len(movable) <= 5 and 0 <= len(fixed) <= 2, (seed, a.kinds)
        names = [o.name for o in a.objects]
        assert len(set(names)) == len(names)
        radii = [footprint_radius(o) for o in a.objects]
        # the largest side of each object within size_m (a footprint disc's radius is at
        # most half the diagonal of a square of that side)
        assert max(radii) <= max(p.size_m) * np.sqrt(2) / 2 + 1e-3, (seed, radii)
        cover = sum(np.pi * (r + a.gap_m / 2) ** 2 for r in radii) / (0.4 * 0.6)
        assert cover <= p.max_cover or len(movable) == 1, (seed, cover)
        assert p.gap_m[0] <= a.gap_m <= p.gap_m[1]
        assert region_in_view(a.camera_position, a.look_at, cam, *REGION)
        assert np.linalg.norm(a.light_direction) == pytest.approx(1.0, abs=1e-3) and a.light_direction[2] > 0
        kinds.add(tuple(sorted(k.split("_")[0] for k in a.kinds)))
        cameras.add(a.camera_position)
    assert len(kinds) >= 12 and len(cameras) == 16  # a family, not one scene


def test_the_default_camera_sees_the_default_region_and_an_empty_pool_is_refused():
    cam = CameraParams()
    assert region_in_view(cam.position, cam.look_at, cam, *REGION)
    assert not region_in_view((0.75, 0.0, 0.3), (0.55, 0.0, 0.0), cam, *REGION)  # 36 cm away: too close
    with pytest.raises(ValueError, match="scene.generator.pool is empty"):
        draw_scene(GeneratorParams(enabled=True, pool=[]), cam)


def _world_of(store: Path, seed: int) -> Path:
    args = ["-c", "configs/scenes/generated.yaml", "-s", f"scene.generator.seed={seed}", "--store", str(store)]
    proc = subprocess.run([*POKE_CMD, "run", "scene", *args], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    show = subprocess.run([*POKE_CMD, "show", "scene", "--path", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=60, check=True)
    return Path(show.stdout.strip()) / "world" / "world.json"


@pytest.mark.parametrize("seed", [2, 8])
def test_a_generated_world_has_the_drawn_objects_on_the_table_in_view(tmp_path, seed):
    from stages.sim.session import open_session

    world_json = _world_of(tmp_path, seed)
    desc = json.loads(world_json.read_text())
    scene = SceneParams(generator=GeneratorParams(enabled=True, seed=seed))
    drawn = draw_scene(scene.generator, scene.camera, scene.placement.region_min, scene.placement.region_max)
    assert [o["name"] for o in desc["objects"]] == [o.name for o in drawn.objects]
    assert [o["fixed"] for o in desc["objects"]] == [o.fixed for o in drawn.objects]
    assert desc["light_direction"] == pytest.approx(list(drawn.light_direction))
    assert np.allclose(np.array(desc["camera"]["T_world_cam"])[:3, 3], drawn.camera_position)
    with open_session(world_json, scene) as session:
        world = session.world
        world.settle(2.0)
        _, depth, seg = world.render()
        for name, uid in world.objects.items():
            T = world.object_pose(name)
            assert 0.0 < T[2, 3] < 0.2 and 0.3 < T[0, 3] < 0.8 and abs(T[1, 3]) < 0.35, (name, T[:3, 3])
            assert (seg == uid).sum() > 150, (name, int((seg == uid).sum()))
        assert np.isfinite(depth[seg >= 0]).all()


@pytest.mark.slow
def test_bench_scenes_pokes_a_generated_scene_and_reports_its_aggregate(tmp_path):
    """bench/scenes.py on one small generated scene, poking only: a movable object and a
    fixed one, both poked; the one found, the other pruned; the JSON's aggregate says so."""
    import sys

    out = tmp_path / "scenes.json"
    region = ["-s", "scene.placement.region_min=[0.4,-0.16]", "-s", "scene.placement.region_max=[0.66,0.16]"]
    proc = subprocess.run(
        [sys.executable, "bench/scenes.py", "--seeds", "3", "--until", "poke", "--store", str(tmp_path / "store"),
         "--json", str(out), "-c", "configs/tiny.yaml", "-s", "scene.generator.movable=[1,1]",
         "-s", "scene.generator.fixed=[1,1]", "-s", "poking.iterations=1", *region],
        cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    (scene,) = report["scenes"]
    assert scene["seed"] == 3 and scene["movable"] == 1 and scene["fixed"] == 1
    agg = report["aggregate"]
    assert agg["movable_found_share"] == 1.0 and agg["fixed_pruned_share"] == 1.0 and agg["not_poked"] == 0
    assert 0 < agg["pokes_executed_share"] <= 1.0
    # the adaptive policy poked the movable object past N_p = 1 while it was seen from too few sides
    assert scene["pokes_executed"] >= 3
