"""The poking session behind the ``poke`` stage: robot, recorder, policy and box updates."""

from __future__ import annotations

import json
import shutil
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.geometry.camera import PinholeCamera
from stages.sim.depth_noise import depth_to_millimetres
from stages.perception.discovery import Plane, Proposal, ProposalParams, TrackFrame, track_proposal
from stages.geometry.transforms import make_transform, rotation_about_z, yaw_of
from stages.poking.policy import (PokingParams, candidate_pokes, check_path_clear, inside_region, moved_box_in_view,
                                  obstacle_boxes, poke_start_end, poking_order)
from stages.robot.interface import RobotError
from stages.sim.world import Observation, SceneParams

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z axis pointing at the table
ROBOT_LABEL = 255


# ----------------------------------------------------------------------------- recorder
class PokeRecorder:
    """Writes frames (at ``fps`` while ``recording``), joint states and ground truth."""

    def __init__(self, session, writer, fps: float, joint_rate_hz: float, gt_dir: Path, object_labels: dict[int, int]):
        self.session = session
        self.world = session.world
        self.writer = writer
        self.period = 1.0 / fps
        self.js_period = 1.0 / joint_rate_hz
        self.next_frame_t = 0.0
        self.next_js_t = 0.0
        self.recording = False
        self.frames = 0
        self.gt_dir = gt_dir
        (gt_dir / "segmentation").mkdir(parents=True, exist_ok=True)
        self.labels = object_labels  # pybullet body id -> label
        self.gt_frames: list[dict] = []
        self.watch: list[str] = []  # objects whose contact with the arm is counted
        self.contact_steps: dict[str, int] = {}
        self.kept: list[TrackFrame] = []  # frames recorded since start(), for the box update

    def start(self) -> None:
        self.recording = True
        self.kept = []
        self.next_frame_t = self.world.time_s

    def stop(self) -> None:
        self.recording = False

    def tick(self, world) -> None:
        t = world.time_s
        if t + 1e-9 >= self.next_js_t:
            self._joint_state()
            self.next_js_t = t + self.js_period
        if self.recording and t + 1e-9 >= self.next_frame_t:
            self.capture()
        for name, n in world.robot_contacts(self.watch).items() if self.watch else ():
            if n:
                self.contact_steps[name] = self.contact_steps.get(name, 0) + 1

    def _joint_state(self) -> None:
        arm = self.session.arm
        self.writer.write_joint_state(self.session.stamp_ns(), arm.joint_names, arm.joint_positions(), arm.joint_velocities())

    def capture(self) -> Observation:
        """Record one frame now (colour, depth, camera info, joint state, ground truth)."""
        import imageio.v3 as iio

        stamp = self.session.stamp_ns()
        self._joint_state()
        obs = self.world.observe()
        self.writer.write_frame(stamp, obs.rgb, depth_to_millimetres(obs.depth), self.world.camera.K)
        seg = np.zeros(obs.segmentation.shape, dtype=np.uint8)
        body = obs.segmentation & ((1 << 24) - 1)
        for uid, label in self.labels.items():
            seg[(obs.segmentation >= 0) & (body == uid)] = label
        iio.imwrite(self.gt_dir / "segmentation" / f"{self.frames:06d}.png", seg)
        poses = {name: self.world.object_pose(name).tolist() for name in self.world.objects}
        self.gt_frames.append({"index": self.frames, "stamp_ns": stamp, "T_world_object": poses})
        self.frames += 1
        self.next_frame_t = self.world.time_s + self.period
        if self.recording:
            tool = self.session.arm.tool_pose_world()[:3, 3]
            self.kept.append(TrackFrame(obs.rgb, obs.depth, tool))
        return obs


# ----------------------------------------------------------------------------- session
@dataclass
class ProposalState:
    proposal: Proposal
    executed: int = 0
    skipped: int = 0
    stopped: int = 0
    pruned: bool = False
    moved_once: bool = False
    notes: list[str] = field(default_factory=list)


def _load_proposals(folder: Path) -> tuple[Plane, list[Proposal]]:
    plane = Plane.from_dict(json.loads((folder / "plane.json").read_text()))
    points = np.load(folder / "points.npz")
    props = []
    for d in json.loads((folder / "proposals.json").read_text()):
        props.append(Proposal(d["id"], points[f"proposal_{d['id']}"].astype(np.float64), np.array(d["corners"]), d["height_m"]))
    return plane, props


def _plane_z(plane: Plane, xy: np.ndarray) -> float:
    n = plane.normal
    return float(-(n[0] * xy[0] + n[1] * xy[1] + plane.offset) / n[2])


def _tool_pose(xyz: np.ndarray) -> np.ndarray:
    return make_transform(TOOL_DOWN, xyz)


def run_poking(ctx) -> None:
    from stages.recording.mcap_io import RecordingWriter
    from stages.sim.session import open_session

    scene: SceneParams = ctx.params.scene
    pp: ProposalParams = ctx.params.proposals
    poking: PokingParams = ctx.params.poking
    if scene.robot.backend == "ur_rtde":
        _refuse_real_robot(scene, ctx.log)
    plane, proposals = _load_proposals(ctx.inputs["proposals"])
    world_json = ctx.inputs["world"] / "world.json"
    desc = json.loads(world_json.read_text())
    gt_dir = ctx.outputs["gt"]
    gt_dir.mkdir(parents=True, exist_ok=True)
    log: list[dict] = []
    states = {pr.id: ProposalState(pr) for pr in proposals}
    with open_session(world_json, scene) as session, RecordingWriter(ctx.outputs["recording"]) as writer:
        world, arm = session.world, session.arm
        labels = {uid: k + 1 for k, uid in enumerate(world.objects.values())}
        labels[world.robot_id] = ROBOT_LABEL
        rec = PokeRecorder(session, writer, scene.camera.fps, scene.robot.joint_state_rate_hz, gt_dir, labels)
        world.on_tick.append(rec.tick)
        from stages.sim.session import robot_base_in_world

        T_world_base = robot_base_in_world(scene)
        writer.write_static_transforms(session.stamp_ns(), [
            ("world", "base_link", make_transform(None, scene.robot.base_xyz)),
            ("base_link", "base", make_transform(rotation_about_z(np.pi), None)),
            ("world", "camera_color_optical_frame", world.T_world_cam),
        ])
        camera: PinholeCamera = world.camera
        before = rec.capture()
        first_rgb = before.rgb
        proposal_objects = _match_proposals(ctx.inputs["proposals"], gt_dir, desc)
        order = poking_order(np.array([pr.centre for pr in proposals]), plane.corner_world)
        ctx.log.info("poking order: %s", order)
        home = np.array(scene.robot.home_q)
        ready = np.array(scene.robot.ready_q)
        arrows = []
        total = len(order) * poking.iterations
        bar = ctx.progress(total=total, desc="pokes", unit="poke")
        queue = deque((pid, 0) for pid in order)  # (proposal, its next poke iteration)
        deferred: set[int] = set()
        while queue:
            pid, first_it = queue.popleft()
            st = states[pid]
            target_name = proposal_objects.get(pid)
            for it in range(first_it, poking.iterations):
                geom = poke_start_end(st.proposal.corners, poking.start_distance, poking.poke_distance)
                chosen, reasons = None, []
                for mode, g in candidate_pokes(geom, st.proposal.corners, poking.shortened_pokes):
                    s3 = np.r_[g.start, _plane_z(plane, g.start) + poking.tool_height_m]
                    e3 = np.r_[g.end, _plane_z(plane, g.end) + poking.tool_height_m]
                    ok, why = _check_poke(arm, st, states, s3, e3, plane, pp, poking, scene, ready, world.T_world_cam,
                                          g.contact, camera)
                    if ok:
                        chosen = (mode, g, s3, e3)
                        break
                    reasons.append(f"{mode}: {why}")
                if chosen is None:
                    why = "; ".join(reasons)
                    st.skipped += 1
                    event = {"proposal": pid, "iteration": it, "r_deg": geom.r_deg}
                    ctx.log.warning("proposal %d poke %d skipped: %s", pid, it, why)
                    writer.write_poke_event(session.stamp_ns(), {**event, "phase": "skipped", "reason": why})
                    log.append({**event, "status": "skipped", "reason": why})
                    if pid not in deferred:  # the others may move out of the way: try once more at the end
                        deferred.add(pid)
                        queue.append((pid, it))
                    break
                mode, g, s3, e3 = chosen
                event = {"proposal": pid, "iteration": it, "start": s3.tolist(), "end": e3.tolist(),
                         "r_deg": g.r_deg, "mode": mode}
                bar.update(1)
                T_world_base_inv = np.linalg.inv(T_world_base)
                above = T_world_base_inv @ _tool_pose(np.r_[s3[:2], s3[2] - poking.tool_height_m + poking.approach_height_m])
                q_above, _, _ = arm.inverse_kinematics(above, ready)
                rec.watch = [n for n in world.objects if n != target_name]  # counted until the arm is home
                arm.move_joints(q_above, poking.joint_speed, poking.joint_accel)
                try:
                    arm.move_linear(T_world_base_inv @ _tool_pose(s3), poking.approach_speed, poking.linear_accel)
                except RobotError as exc:  # the descent met something the boxes did not show
                    why = f"the tool's descent to the start point was stopped: {exc}"
                    ctx.log.warning("proposal %d poke %d skipped: %s", pid, it, why)
                    st.skipped += 1
                    writer.write_poke_event(session.stamp_ns(), {**event, "phase": "skipped", "reason": why})
                    log.append({**event, "status": "skipped", "reason": why})
                    _lift_clear(arm, T_world_base, s3, poking, ctx.log)
                    arm.move_joints(home, poking.joint_speed, poking.joint_accel)
                    rec.watch = []
                    before = rec.capture()
                    break
                writer.write_poke_event(session.stamp_ns(), {**event, "phase": "start"})
                rec.start()
                stopped = False
                yaw_before = {n: yaw_of(world.object_pose(n)[:3, :3]) for n in world.objects}
                try:
                    arm.move_linear(T_world_base_inv @ _tool_pose(e3), poking.push_speed, poking.linear_accel)
                except RobotError as exc:
                    stopped = True
                    st.stopped += 1
                    ctx.log.warning("proposal %d poke %d: %s", pid, it, exc)
                world.settle(poking.settle_s)
                _lift_clear(arm, T_world_base, s3, poking, ctx.log)
                rec.stop()
                writer.write_poke_event(session.stamp_ns(), {**event, "phase": "end", "protective_stop": stopped})
                arm.move_joints(home, poking.joint_speed, poking.joint_accel)
                rec.watch = []
                world.settle(0.2)
                after = rec.capture()
                st.executed += 1
                arrows.append((pid, s3, e3))
                yaw_change = {n: float(np.degrees(_wrap(yaw_of(world.object_pose(n)[:3, :3]) - yaw_before[n])))
                              for n in world.objects}
                sequence = [TrackFrame(before.rgb, before.depth), *rec.kept, TrackFrame(after.rgb, after.depth)]
                result = track_proposal(st.proposal, sequence, camera, world.T_world_cam, plane, pp, poking.track,
                                        tool_radius=scene.robot.pusher.radius_m + 0.02)
                entry = {**event, "status": "stopped" if stopped else "executed", "moved": result.moved,
                         "moving_pixels": result.moving_pixels, "translation_m": result.translation_m,
                         "rotation_deg": result.rotation_deg, "flow_inliers": result.flow_inliers,
                         "icp_fitness": result.icp_fitness, "frame_after": rec.frames - 1,
                         "sim_yaw_change_deg": yaw_change}
                log.append(entry)
                _save_poke_preview(ctx.workdir / "pokes" / f"{len(log):02d}_proposal{pid}_poke{it}.png", after.rgb,
                                   [st.proposal, Proposal(pid, result.points, result.corners, st.proposal.height_m)],
                                   camera, world.T_world_cam, (pid, s3, e3))
                before = after
                if not result.moved:
                    if not st.moved_once:
                        st.pruned = True
                        ctx.log.info("proposal %d did not move: negative, pruned", pid)
                        writer.write_poke_event(session.stamp_ns(), {**event, "phase": "pruned"})
                    break
                st.moved_once = True
                st.proposal = Proposal(pid, result.points, result.corners, st.proposal.height_m)
        bar.close()
        rec_frames = rec.frames
        contacts = dict(rec.contact_steps)
        from stages.perception.previews import draw_proposals

        import imageio.v3 as iio

        iio.imwrite(ctx.outputs["preview"], draw_proposals(first_rgb, proposals, camera, world.T_world_cam, plane, arrows))
        _write_gt(gt_dir, desc, ctx.inputs["world"], rec.gt_frames, proposal_objects, states, contacts, log)
    ctx.outputs["log"].write_text(json.dumps(log, indent=2))
    yaw_acc = _accumulated_yaw(log, proposal_objects)
    ctx.metrics.update({
        "frames": rec_frames,
        "proposals": len(proposals),
        "pruned": sorted(pid for pid, s in states.items() if s.pruned),
        "discovered": sorted(pid for pid, s in states.items() if s.moved_once),
        "pokes_executed": {str(pid): s.executed for pid, s in states.items()},
        "pokes_skipped": {str(pid): s.skipped for pid, s in states.items()},
        "protective_stops": sum(s.stopped for s in states.values()),
        "sim": {"contacts_non_target_steps": contacts, "accumulated_yaw_deg": yaw_acc},
    })


def _lift_clear(arm, T_world_base: np.ndarray, start: np.ndarray, poking: PokingParams, log) -> None:
    """Lift the tool to the approach height. If it is wedged (a protective stop on the way
    up), back off towards the poke's start point first, as an operator would."""
    T_base_world = np.linalg.inv(T_world_base)
    for attempt in range(3):
        here = T_world_base @ arm.tool_pose()
        try:
            if attempt:
                back = here.copy()
                away = start[:2] - here[:2, 3]
                back[:2, 3] += away / max(np.linalg.norm(away), 1e-9) * min(0.03, np.linalg.norm(away))
                back[2, 3] += 0.005
                arm.move_linear(T_base_world @ back, poking.push_speed, poking.linear_accel)
                here = T_world_base @ arm.tool_pose()
            lift = here.copy()
            lift[2, 3] = start[2] + poking.approach_height_m - poking.tool_height_m
            arm.move_linear(T_base_world @ lift, poking.lift_speed, poking.linear_accel)
            return
        except RobotError as exc:
            log.warning("lifting the tool: %s; backing off", exc)
    raise RobotError("the tool stays wedged after a poke: it could not be lifted clear after backing off twice")


def _save_poke_preview(path: Path, rgb, boxes: list[Proposal], camera, T_world_cam, arrow) -> None:
    """The frame after a poke with the box before (id) and after (id + 1 colour), and the poke."""
    import imageio.v3 as iio

    from stages.perception.previews import draw_proposals

    path.parent.mkdir(parents=True, exist_ok=True)
    shown = [Proposal(boxes[0].id, boxes[0].points, boxes[0].corners, boxes[0].height_m),
             Proposal(boxes[1].id + 1, boxes[1].points, boxes[1].corners, boxes[1].height_m)]
    iio.imwrite(path, draw_proposals(rgb, shown, camera, T_world_cam, None, [arrow]))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _accumulated_yaw(log: list[dict], proposal_objects: dict[int, str | None]) -> dict[str, float]:
    """Per object: the sum of |yaw change| over the pokes of its proposal (simulator truth)."""
    out: dict[str, float] = {}
    for e in log:
        name = proposal_objects.get(e["proposal"])
        if name and "sim_yaw_change_deg" in e:
            out[name] = out.get(name, 0.0) + abs(e["sim_yaw_change_deg"][name])
    return out


def _check_poke(arm, st: ProposalState, states: dict[int, ProposalState], s3, e3, plane: Plane,
                pp: ProposalParams, poking: PokingParams, scene: SceneParams, ready_q,
                T_world_cam: np.ndarray, contact: np.ndarray | None = None,
                camera: PinholeCamera | None = None) -> tuple[bool, str]:
    """Safety of one poke: table, other proposals, the pushed proposal staying in view, and
    the arm's reach along the path."""
    lo, hi = np.array(pp.region_min), np.array(pp.region_max)
    if not inside_region(np.array([s3, e3]), lo, hi):
        return False, "the poke leaves the table region (proposals.region_min/max)"
    seen = {pid: s.proposal.corners for pid, s in states.items()}  # pruned ones are still in the way
    boxes = obstacle_boxes(seen, T_world_cam[:3, 3], keep=st.proposal.id)
    own_extent = obstacle_boxes(seen, T_world_cam[:3, 3], keep=-1)[st.proposal.id]
    heights = {pid: s.proposal.height_m for pid, s in states.items()}
    free_length = scene.robot.pusher.length_m + poking.tool_height_m
    ok, why = check_path_clear(s3[:2], e3[:2], st.proposal.id, boxes, heights, scene.robot.pusher.radius_m,
                               free_length, poking, contact, own_extent)
    if not ok:
        return False, why
    if camera is not None and contact is not None and poking.keep_in_view_margin_px >= 0:
        shift = np.asarray(e3[:2]) - np.asarray(contact)[:2]
        ok, why = moved_box_in_view(own_extent, shift, [_plane_z(plane, c + shift) for c in own_extent[:, :2]],
                                    st.proposal.height_m, camera, T_world_cam, poking.keep_in_view_margin_px)
        if not ok:
            return False, why
    from stages.sim.session import robot_base_in_world

    T_base_world = np.linalg.inv(robot_base_in_world(scene))
    lift = poking.approach_height_m - poking.tool_height_m
    n = max(2, int(np.ceil(np.linalg.norm(e3 - s3) / poking.path_check_step_m)) + 1)
    waypoints = [s3 + [0, 0, lift]] + [s3 + (e3 - s3) * t for t in np.linspace(0, 1, n)] + [e3 + [0, 0, lift]]
    seed = np.asarray(ready_q)
    for w in waypoints:
        reach, why = arm.can_reach(T_base_world @ _tool_pose(w), seed)
        if not reach:
            return False, f"the arm cannot reach {np.round(w, 3).tolist()}: {why}"
        seed, _, _ = arm.inverse_kinematics(T_base_world @ _tool_pose(w), seed)
    return True, ""


def _match_proposals(proposals_dir: Path, gt_dir: Path, desc: dict) -> dict[int, str | None]:
    """Proposal id -> the simulated object most of its first-frame pixels belong to."""
    import imageio.v3 as iio

    labels = iio.imread(proposals_dir / "labels.png")
    seg = iio.imread(gt_dir / "segmentation" / "000000.png")
    names = [o["name"] for o in desc["objects"]]
    out: dict[int, str | None] = {}
    for pid in range(1, int(labels.max()) + 1):
        vals = seg[labels == pid]
        vals = vals[(vals > 0) & (vals != ROBOT_LABEL)]
        out[pid - 1] = names[int(np.bincount(vals).argmax()) - 1] if vals.size else None
    return out


def _write_gt(gt_dir: Path, desc: dict, world_dir: Path, frames: list[dict], proposal_objects: dict,
              states: dict, contacts: dict, log: list[dict]) -> None:
    objs = []
    for k, o in enumerate(desc["objects"]):
        src = (world_dir / o["model"]).parent
        dst = gt_dir / "objects" / o["name"]
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.urdf"))
        objs.append({"name": o["name"], "label": k + 1, "movable": not o["fixed"], "model": f"objects/{o['name']}/model.obj"})
    gt = {
        "note": "simulator ground truth: only evaluation stages may read this",
        "segmentation": "segmentation/%06d.png: 0 background, k = objects[k-1].label, 255 robot",
        "objects": objs,
        "proposals": {str(pid): {"object": name, "movable": bool(name) and not next(
            o["fixed"] for o in desc["objects"] if o["name"] == name)} for pid, name in proposal_objects.items()},
        "contacts_non_target_steps": contacts,
    }
    (gt_dir / "gt.json").write_text(json.dumps(gt, indent=2))
    (gt_dir / "poses.json").write_text(json.dumps({"frames": frames}))


def _refuse_real_robot(scene: SceneParams, log) -> None:
    """A real UR5: connect (fails within seconds naming the address), then say what is missing."""
    from stages.robot.interface import MotionLimits, Workspace
    from stages.robot.ur_rtde_arm import URRtdeArm, URRtdeConfig

    r = scene.robot
    cfg = URRtdeConfig(
        host=r.host, connect_timeout_s=r.connect_timeout_s, dry_run=r.dry_run,
        tcp_offset=(0.0, 0.0, r.pusher.length_m, 0.0, 0.0, 0.0), home_q=tuple(r.home_q),
        workspace=Workspace(r.workspace_min, r.workspace_max),
        limits=MotionLimits(r.max_linear_speed, r.max_linear_accel, r.max_joint_speed, r.max_joint_accel),
    )
    with URRtdeArm(cfg):
        raise RobotError(
            f"connected to the UR5 at {r.host}, but recording a real robot needs an RGB-D camera driver, which "
            f"this stage does not have: record a ROS 2 bag of your poking session instead and ingest it"
        )
