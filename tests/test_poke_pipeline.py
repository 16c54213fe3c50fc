"""The discovery chain end to end on the tiny scene: scene -> capture -> proposals -> poke,
read back with an independent ROS 2 reader; determinism; clear errors on bad scenes; then the
rest of the DAG on the same store (evaluate, and memorization up to evaluate_memorization)."""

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
                          timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"poke {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("store")
    _poke(store, "run", "poke", *TINY)
    return store


def _show(store: Path, spec: str) -> dict:
    return json.loads(_poke(store, "show", spec, "--json").stdout)


def _evaluate_table(store: Path, name: str) -> str:
    """The ``evaluate`` stage's Markdown table ``name`` (an output file, not a document)."""
    return (Path(_show(store, "evaluate")["path"]) / "tables" / (name + ".md")).read_text()


@pytest.mark.slow
def test_tiny_chain_discovers_the_object_and_records_ros2(tiny_store):
    from rosbags.highlevel import AnyReader

    m = _show(tiny_store, "poke")
    metrics = m["metrics"]
    assert metrics["proposals"] == 1 and metrics["discovered"] == [0] and metrics["pruned"] == []
    assert metrics["pokes_executed"] == {"0": 2} and metrics["pokes_skipped"] == {"0": 0}
    frames = metrics["frames"]
    assert frames > 10
    rec = Path(m["path"]) / "recording.mcap"
    with AnyReader([rec]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert types["/camera/color/image_raw"] == "sensor_msgs/msg/Image"
        assert types["/camera/aligned_depth_to_color/image_raw"] == "sensor_msgs/msg/Image"
        assert types["/camera/color/camera_info"] == "sensor_msgs/msg/CameraInfo"
        assert types["/joint_states"] == "sensor_msgs/msg/JointState"
        assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
        assert types["/poke/events"] == "std_msgs/msg/String"
        assert counts["/camera/color/image_raw"] == frames == counts["/camera/aligned_depth_to_color/image_raw"]
        assert counts["/camera/color/camera_info"] == frames
        assert counts["/joint_states"] > frames
        events = []
        wanted = [c for c in reader.connections if c.topic in ("/poke/events", "/camera/color/image_raw")]
        for conn, _, raw in reader.messages(wanted):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/poke/events":
                events.append(json.loads(msg.data))
            else:
                assert (msg.width, msg.height, msg.encoding) == (320, 160, "rgb8")
    phases = [e["phase"] for e in events]
    assert phases.count("start") == 2 and phases.count("end") == 2
    # the gt output is there for evaluation, with a mask and a pose per frame
    gt = Path(m["path"]) / "gt"
    assert len(list((gt / "segmentation").glob("*.png"))) == frames
    assert len(json.loads((gt / "poses.json").read_text())["frames"]) == frames
    assert json.loads((gt / "gt.json").read_text())["proposals"]["0"] == {"object": "box", "movable": True,
                                                                         "pokes_executed": 2}
    assert metrics["sim"]["contacts_non_target_steps"] == {}


@pytest.mark.slow
def test_recording_and_poke_log_are_byte_identical_when_rerun(tiny_store):
    first = Path(_show(tiny_store, "poke")["path"])
    _poke(tiny_store, "run", "poke", "--force", *TINY)
    second = Path(_show(tiny_store, "poke")["path"])
    assert first != second
    for name in ("recording.mcap", "poke_log.json"):
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


@pytest.mark.slow
def test_reader_gives_frames_without_mcap_knowledge(tiny_store):
    import numpy as np

    from stages.recording.reader import Recording

    rec = Recording(Path(_show(tiny_store, "poke")["path"]) / "recording.mcap")
    assert rec.image_size == (320, 160)
    f = rec.frame(3)
    assert f.rgb.shape == (160, 320, 3) and f.depth.dtype == np.float32
    assert np.isnan(f.depth).any() and np.nanmin(f.depth) > 0.3
    assert len(f.joint_names) == 6 and f.joint_positions.shape == (6,)
    cam = rec.T_world_cam
    assert cam[2, 3] > 0.4  # above the table


def test_a_scene_without_objects_is_a_clear_error(tmp_path):
    proc = _poke(tmp_path, "run", "scene", "-s", "scene.objects=[]", check=False)
    assert proc.returncode == 1
    assert "scene.objects is empty" in proc.stderr


def test_a_table_with_nothing_on_it_gives_no_proposals_error(tmp_path):
    proc = _poke(tmp_path, "run", "proposals", *TINY, "-s", "proposals.region_min=[0.8, 0.35]",
                 "-s", "proposals.region_max=[0.85, 0.4]", check=False)
    assert proc.returncode == 1
    assert "no object proposal above the table" in proc.stderr


def test_unreachable_robot_fails_fast_naming_the_address(tmp_path):
    import time

    t0 = time.monotonic()
    proc = _poke(tmp_path, "run", "poke", *TINY, "-s", "scene.robot.backend=ur_rtde",
                 "-s", "scene.robot.host=127.0.0.1", "-s", "scene.robot.connect_timeout_s=3", check=False)
    assert proc.returncode == 1
    assert "127.0.0.1" in proc.stderr and "stage 'poke' failed" in proc.stderr
    assert time.monotonic() - t0 < 60  # scene, capture and proposals run first


def test_ground_truth_is_read_by_evaluation_stages_only():
    from pipeline.project import Project

    dag = Project.find(REPO).dag()
    for stage in dag.stages.values():
        for local, ref in stage.input_refs.items():
            reads_gt = ref.stage in ("poke", "test_scenes", "grasp") and ref.output in (None, "gt")
            if reads_gt:
                assert stage.name.startswith("evaluate"), \
                    f"stage '{stage.name}' input '{local}' reads poke's ground truth"


@pytest.mark.slow
def test_robot_masks_match_the_simulators_segmentation_of_the_arm(tiny_store):
    import imageio.v3 as iio

    _poke(tiny_store, "run", "robot_masks", *TINY, "-s", "robot_masks.dilation_px=0")
    masks = Path(_show(tiny_store, "robot_masks")["path"]) / "masks"
    gt = Path(_show(tiny_store, "poke")["path"]) / "gt" / "segmentation"
    files = sorted(masks.glob("*.png"))
    assert len(files) == _show(tiny_store, "poke")["metrics"]["frames"]
    tp = fp = fn = 0
    for f in files:
        ours, truth = iio.imread(f) > 0, iio.imread(gt / f.name) == 255
        tp, fp, fn = tp + (ours & truth).sum(), fp + (ours & ~truth).sum(), fn + (~ours & truth).sum()
    assert tp > 1000
    assert tp / (tp + fn) > 0.99  # every arm pixel is masked
    assert tp / (tp + fp) > 0.95  # the rest: arm parts hidden behind the object
    # the rendered arm depth agrees with the recorded depth where the arm is seen
    from stages.recording.reader import Recording
    from stages.robot.arm_masks import load_arm_depth

    rec = Recording(Path(_show(tiny_store, "poke")["path"]) / "recording.mcap")
    depth_dir = Path(_show(tiny_store, "robot_masks")["path"]) / "depth"
    diffs = []
    for f in files[::3]:
        i = int(f.stem)
        arm, measured = load_arm_depth(depth_dir, i), rec.frame(i).depth
        seen = (iio.imread(gt / f.name) == 255) & np.isfinite(arm) & np.isfinite(measured) & (measured > 0)
        diffs.append(np.abs(arm[seen] - measured[seen]))
    diffs = np.concatenate(diffs)
    assert len(diffs) > 500 and np.median(diffs) < 0.01


@pytest.mark.slow
def test_calibration_from_the_arm_comes_back_from_a_start_4_cm_and_4_deg_off(tiny_store):
    offset = ["-s", "calibrate.start_offset_m=0.04", "-s", "calibrate.start_offset_deg=4", "-s", "calibrate.frames=12"]
    _poke(tiny_store, "run", "calibrate", *TINY, *offset)
    m = json.loads(_poke(tiny_store, "show", "calibrate", "--json", *TINY, *offset).stdout)
    result = json.loads((Path(m["path"]) / "calibration" / "calibration.json").read_text())
    assert result["start_from_recorded"] == {"cm": 4.0, "deg": 4.0}
    # the simulator's /tf_static is the true transform
    assert result["from_recorded"]["cm"] < 0.3 and result["from_recorded"]["deg"] < 0.3, result["from_recorded"]
    res = result["residuals"]
    assert res["result"]["agreeing_share"] > 0.9 > res["start"]["agreeing_share"]
    assert res["result"]["median_depth_error_mm"] < 5.0 < res["start"]["median_depth_error_mm"]
    T = np.asarray(result["T_world_cam"])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert (Path(m["path"]) / "calibration" / "outline.png").stat().st_size > 1000
    # with configs/variants/calibrated.yaml the later stages read calibrate's recording, whose
    # /tf_static has the calibrated camera: the arm's masks come out as from the recorded one
    calibrated = [*TINY, "-c", "configs/variants/calibrated.yaml", *offset]
    _poke(tiny_store, "run", "robot_masks", *calibrated)
    _poke(tiny_store, "run", "robot_masks", *TINY)
    masks = json.loads(_poke(tiny_store, "show", "robot_masks", "--json", *calibrated).stdout)
    assert masks["inputs"]["recording"]["stage"] == "calibrate"
    import imageio.v3 as iio

    plain = Path(json.loads(_poke(tiny_store, "show", "robot_masks", "--json", *TINY).stdout)["path"]) / "masks"
    ious = []
    for png in sorted(plain.glob("*.png"))[::5]:
        a, b = iio.imread(png) > 0, iio.imread(Path(masks["path"]) / "masks" / png.name) > 0
        if a.any():
            ious.append((a & b).sum() / (a | b).sum())
    assert ious and min(ious) > 0.9, ious


@pytest.mark.slow
def test_flow_is_stored_per_pair_and_quiet_on_the_static_background(tiny_store):
    import imageio.v3 as iio
    import numpy as np

    from stages.perception.optical_flow import load_flow

    _poke(tiny_store, "run", "flow", *TINY)
    m = _show(tiny_store, "flow")
    folder = Path(m["path"]) / "flow"
    pairs = json.loads((folder / "pairs.json").read_text())["pairs"]
    frames = _show(tiny_store, "poke")["metrics"]["frames"]
    assert len(pairs) == frames - 1 and pairs[0]["from"] == 0 and pairs[-1]["to"] == frames - 1
    gt = Path(_show(tiny_store, "poke")["path"]) / "gt" / "segmentation"
    moving_seen = False
    for pair in pairs:
        f = load_flow(folder, pair["from"])
        assert f.shape == (160, 320, 2)
        a, b = iio.imread(gt / f"{pair['from']:06d}.png"), iio.imread(gt / f"{pair['to']:06d}.png")
        background = (a == 0) & (b == 0)
        norm = np.linalg.norm(f, axis=2)
        assert np.median(norm[background]) < 0.3
        obj = (a == 1) & (b == 1)
        moving_seen |= bool(obj.sum() > 50 and np.median(norm[obj]) > 0.5)
    assert moving_seen  # the poked box moves in some pair


def test_dis_flow_recovers_a_known_shift():
    import numpy as np

    from stages.sim.object_models import procedural_texture
    from stages.perception.optical_flow import dis_flow

    img = procedural_texture(3, 256)
    shifted = np.roll(img, (2, 3), axis=(0, 1))  # 3 px right, 2 px down
    f = dis_flow(img, shifted)
    inner = f[20:-20, 20:-20]
    assert np.allclose(np.median(inner.reshape(-1, 2), axis=0), [3, 2], atol=0.1)


@pytest.mark.slow
def test_initial_masks_and_poses_are_scored_against_ground_truth(tiny_store):
    _poke(tiny_store, "run", "evaluate", *TINY)
    frames = _show(tiny_store, "frames")["metrics"]
    assert 0 < frames["kept"] < frames["total"]
    init = _show(tiny_store, "evaluate")["metrics"]["init"]["objects"]
    assert set(init) == {"box"}
    box = init["box"]
    assert box["mask_iou"] > 0.5
    assert box["trans_mean_cm"] < 2.0 and box["rot_mean_deg"] < 15.0
    segments = _show(tiny_store, "pose_init")["metrics"]["objects"]["0"]["rest_segments"]
    outcomes = {"registered", "rotation only", "turned", "too few points", "poor fit", "too large"}
    assert segments and {s["outcome"] for s in segments} <= outcomes
    assert all(s["frames"][0] <= s["frames"][1] for s in segments)
    poses = Path(_show(tiny_store, "pose_init")["path"]) / "poses"
    tum = (poses / "object_0.tum").read_text().splitlines()
    assert len(tum) == _show(tiny_store, "poke")["metrics"]["frames"] and len(tum[0].split()) == 8
    table = _evaluate_table(tiny_store, "init")
    assert "| box |" in table


@pytest.mark.slow
def test_tiny_reconstruction_learns_and_its_mesh_lies_on_the_box(tiny_store):
    import trimesh

    _poke(tiny_store, "run", "evaluate", *TINY)
    rec = _show(tiny_store, "reconstruct")
    history = json.loads((Path(rec["path"]) / "previews" / "losses.json").read_text())
    joint = [x for x, ph in zip(history["total"], history["phase"]) if ph == "joint"]
    assert len(joint) == 160
    assert np.mean(joint[-20:]) < 0.8 * np.mean(joint[:20])  # the loss falls
    ckpt = Path(rec["path"]) / "checkpoints"
    assert (ckpt / "scene.safetensors").stat().st_size > 10_000 and (ckpt / "scene.json").exists()
    assert len(list((Path(rec["path"]) / "masks").glob("*.png"))) == _show(tiny_store, "frames")["metrics"]["kept"]
    assert (Path(rec["path"]) / "previews" / "losses.png").stat().st_size > 1000
    mesh_dir = Path(_show(tiny_store, "mesh")["path"]) / "meshes"
    mesh = trimesh.load(mesh_dir / "object_0.ply", force="mesh")
    assert len(mesh.faces) > 500
    assert (mesh_dir / "object_0.glb").exists() and (mesh_dir / "object_0_turntable.png").exists()
    ev = _show(tiny_store, "evaluate")["metrics"]
    box = ev["objects"]["box"]
    assert set(box) >= {"rot_mean_deg", "rot_max_deg", "trans_mean_cm", "trans_max_cm", "chamfer", "fscore",
                        "normal_consistency", "mask_iou"}
    assert box["fscore"] > 0.3 and box["chamfer"] < 1.0  # near the true box (loose: a tiny, short run)
    assert box["mask_iou"] > 0.5
    assert ev["discovery"] == {"movable_found": 1, "movable": 1, "immovable_pruned": 0, "immovable": 0,
                               "not_poked": 0}
    table = _evaluate_table(tiny_store, "reconstruction")
    assert "| box | ours |" in table and "Table II" in table
    # the tiny scene's box stays in view: every kept frame counts, and the in-view figures are the figures
    assert box["in_view_frames"] == _show(tiny_store, "frames")["metrics"]["kept"]
    assert box["trans_mean_cm_in_view"] == box["trans_mean_cm"] and "Table I, in view" in table


@pytest.mark.slow
def test_tiny_memorization_chain_writes_bop_sets_weights_and_scores(tiny_store):
    from stages.memorization.bop import read_results_csv, read_scene_camera, read_scene_gt

    _poke(tiny_store, "run", "evaluate_memorization", *TINY)
    syn = Path(_show(tiny_store, "synthesize")["path"])
    synthetic = next(p for p in syn.rglob("objects.json") if p.parent.name == "synthetic").parent
    scene = next((synthetic / "train_synt").iterdir())
    cams, gts = read_scene_camera(scene / "scene_camera.json"), read_scene_gt(scene / "scene_gt.json")
    assert len(gts) == 24 and set(cams) == set(gts)
    assert all(np.allclose(g[0]["cam_R_m2c"] @ g[0]["cam_R_m2c"].T, np.eye(3), atol=1e-6) for g in gts.values())

    train = _show(tiny_store, "train_pvnet")
    assert train["metrics"]["samples"]["synthetic"] == 24
    assert train["metrics"]["loss_last"] < train["metrics"]["loss_first"]
    weights = Path(train["path"])
    assert next(weights.rglob("pvnet.safetensors")).stat().st_size > 10_000
    assert next(weights.rglob("losses.png")).stat().st_size > 1000

    est = _show(tiny_store, "estimate_pose")
    assert est["metrics"]["images"] == 4
    est_dir = Path(est["path"])
    for name in ("results_rgb.csv", "results_icp.csv"):
        rows = read_results_csv(next(est_dir.rglob(name)))
        assert all(np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-6) for r in rows)
    assert len(list(est_dir.rglob("previews/*.png"))) == 4

    ev = _show(tiny_store, "evaluate_memorization")
    box = ev["metrics"]["objects"]["box"]
    assert box["targets"] >= 1
    assert all(0.0 <= box[k] <= 1.0 for k in ("add_rgb", "add_icp", "cm5deg_icp", "proj5px_rgb", "found"))
    assert set(ev["metrics"]["oracle"]["objects"]) == {"box"}
    table = (Path(ev["path"]) / "tables" / "memorization.md").read_text()
    assert table.startswith("| object |") and "| box | oracle |" in table


@pytest.mark.slow
def test_grasps_planned_on_the_tiny_box_mesh_close_across_it_from_above(tiny_store):
    _poke(tiny_store, "run", "grasp_plan", *TINY, "-s", "grasp_plan.samples=600", "-s", "grasp_plan.max_grasps=5")
    m = _show(tiny_store, "grasp_plan")
    box = m["metrics"]["objects"]["0"]
    assert box["grasps"] == 5 and box["reason"] is None and box["best_tilt_deg"] <= 30.0
    out = Path(m["path"]) / "grasps"
    record = json.loads((out / "object_0.json").read_text())
    # the true box is 12 x 8 x 6 cm: from above, the jaw closes across its 8 cm side (the 12 cm
    # one is beyond the stroke less the clearance)
    assert 0.07 < record["grasps"][0]["width_m"] < 0.09
    assert record["counts"]["collision_free"] == 5 and (out / "object_0.png").stat().st_size > 5000


@pytest.mark.slow
def test_the_tiny_box_is_grasped_in_the_test_scenes_and_scored_beside_the_oracle(tiny_store):
    from stages.robot.interface import Workspace
    from stages.sim.world import RobotParams

    _poke(tiny_store, "run", "evaluate_grasp", *TINY)
    grasp = _show(tiny_store, "grasp")
    trials = json.loads((Path(grasp["path"]) / "trials" / "trials.json").read_text())["trials"]
    assert len(trials) == grasp["metrics"]["trials"] >= 1 and grasp["metrics"]["sim_s_max"] <= 20.0
    r = RobotParams()
    box = Workspace(r.workspace_min, r.workspace_max)
    for t in trials:  # every commanded tool pose lies in the workspace
        for c in t.get("commands", []):
            box.check(np.asarray(c["T_base_tool"]), c["what"])
    m = _show(tiny_store, "evaluate_grasp")["metrics"]
    obj = m["objects"]["box"]
    assert obj["trials"] == 2 and set(obj) >= {"success_rate", "oracle_success_rate", "failures"}
    assert obj["oracle_success_rate"] == 100.0  # the true box at its true pose: the planner and gripper work
    assert obj["success_rate"] == 100.0 * obj["successes"] / obj["trials"]
    assert sum(obj["failures"].values()) == obj["trials"] - obj["successes"]
    assert m["calibration"]["trans_err_mm"] < 3.0 and m["calibration"]["rot_err_deg"] < 0.3
    table = (Path(_show(tiny_store, "evaluate_grasp")["path"]) / "tables" / "grasp.md").read_text()
    assert "| box |" in table and "Calibration" in table
    # with calibrate's camera pose in place of the recording's: the same objects, the grasps within a few mm
    calibrated = ["-s", "grasp.camera=calibrated"]
    _poke(tiny_store, "run", "grasp", *TINY, *calibrated)
    shown = json.loads(_poke(tiny_store, "show", "grasp", "--json", *TINY, *calibrated).stdout)
    cal = json.loads((Path(shown["path"]) / "trials" / "trials.json").read_text())["trials"]
    for a, b in zip(trials, cal):
        assert a["obj_id"] == b["obj_id"]
        shift = np.linalg.norm(np.asarray(a["T_world_object"])[:3, 3] - np.asarray(b["T_world_object"])[:3, 3])
        assert shift < 0.005
    # the same grasps to a dry-run UR5 through ur-rtde: every move logged, inside the workspace
    dry = ["-s", "grasp.backend=ur_rtde_dry_run"]
    _poke(tiny_store, "run", "grasp", *TINY, *dry)
    shown = json.loads(_poke(tiny_store, "show", "grasp", "--json", *TINY, *dry).stdout)
    dry_trials = json.loads((Path(shown["path"]) / "trials" / "trials.json").read_text())["trials"]
    assert [t["obj_id"] for t in dry_trials] == [t["obj_id"] for t in trials]
    for t in (t for t in dry_trials if t["executed"]):
        assert [c["cmd"] for c in t["arm_commands"]] == ["moveL"] * 4  # above, approach start, grasp, lift
        assert [c["cmd"] for c in t["gripper_commands"]] == ["open", "close"]
        for c in t["arm_commands"]:
            assert all(lo <= x <= hi for x, lo, hi in zip(c["pose"][:3], r.workspace_min, r.workspace_max))
