"""The poking session behind the ``poke`` stage: robot, recorder, policy and box updates.

:func:`run_poking` pokes every proposal in the paper's order, up to N_p times each, in the
simulator, records it all into a ROS 2 MCAP recording and writes the simulator's ground truth
beside it. World-frame positions are metres, with z perpendicular to the table.
"""

from __future__ import annotations

import json
import logging
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stages.geometry.camera import PinholeCamera
from stages.geometry.registration import one_openmp_thread
from stages.geometry.transforms import make_transform, rotation_about_z, yaw_of
from stages.perception.discovery import Plane, Proposal, ProposalParams, TrackFrame, track_proposal
from stages.poking.ground_truth import ROBOT_LABEL, accumulated_yaw, match_proposals, write_ground_truth
from stages.poking.policy import (PokingParams, candidate_pokes, check_path_clear, clearance_pokes, inside_region,
                                  moved_box_in_view, obstacle_boxes, poke_start_end, poking_order, view_spread_deg)
from stages.poking.recorder import PokeRecorder
from stages.robot.interface import RobotError
from stages.sim.world import SceneParams

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z axis pointing at the table

# what one poke attempt leads to
_NEXT = "next"  # poke the proposal again
_UNSAFE = "unsafe"  # no safe poke now: try the proposal once more at the end
_DONE = "done"  # the proposal is done: it did not move (pruned if it never did), or its descent was stopped


@dataclass
class ProposalState:
    proposal: Proposal
    executed: int = 0
    skipped: int = 0
    stopped: int = 0
    pruned: bool = False
    moved_once: bool = False
    notes: list[str] = field(default_factory=list)
    # its orientations at rest (3, 3) relative to the first, from the tracked motion
    rests: list[np.ndarray] = field(default_factory=lambda: [np.eye(3)])
    last_skip: str = ""  # why its last poke was skipped


def run_poking(*, world_dir: Path, proposals_dir: Path, scene: SceneParams, proposal_params: ProposalParams,
               poking: PokingParams, recording_path: Path, gt_dir: Path, preview_path: Path, log_path: Path,
               previews_dir: Path, progress: Callable[..., Any], log: logging.Logger) -> dict:
    """Poke the proposals of ``proposals_dir`` (the ``proposals`` stage's output) in the world
    of ``world_dir`` (the ``scene`` stage's, with ``world.json``).

    Writes the recording to ``recording_path``, the simulator's ground truth into ``gt_dir``,
    the first frame with every proposal and poke to ``preview_path``, the poke log (one JSON
    object per poke attempt) to ``log_path`` and one preview per executed poke into
    ``previews_dir``. ``progress(total=, desc=, unit=)`` returns a progress bar (``update``,
    ``close``). Returns the metrics: frames, proposals, pruned and discovered proposal ids,
    pokes executed and skipped per proposal, protective stops, and the simulator's count of
    arm contacts with non-target objects and accumulated yaw per object (degrees).
    """
    from stages.recording.writer import RecordingWriter
    from stages.sim.session import open_session

    if scene.robot.backend == "ur_rtde":
        _refuse_real_robot(scene, log)
    plane, proposals = _load_proposals(proposals_dir)
    world_json = world_dir / "world.json"
    desc = json.loads(world_json.read_text())
    gt_dir.mkdir(parents=True, exist_ok=True)
    states = {pr.id: ProposalState(pr) for pr in proposals}
    with open_session(world_json, scene) as session, RecordingWriter(recording_path) as writer:
        run = _PokingRun(session, writer, plane, states, scene, proposal_params, poking, gt_dir, previews_dir, log)
        first_rgb = run.before.rgb
        proposal_objects = match_proposals(proposals_dir, gt_dir, desc)
        order = poking_order(np.array([pr.centre for pr in proposals]), plane.corner_world)
        log.info("poking order: %s", order)
        most = poking.max_iterations if poking.policy == "adaptive" else poking.iterations
        bar = progress(total=len(order) * max(most, poking.iterations), desc="pokes", unit="poke")
        run.poke_all(order, proposal_objects, bar)
        bar.close()
        rec_frames = run.rec.frames
        contacts = dict(run.rec.contact_steps)
        import imageio.v3 as iio

        from stages.perception.previews import draw_proposals

        iio.imwrite(preview_path, draw_proposals(first_rgb, proposals, run.camera, run.world.T_world_cam, plane,
                                                 run.arrows))
        not_poked = run.report_not_poked()
        write_ground_truth(gt_dir, desc, world_dir, run.rec.gt_frames, proposal_objects, contacts,
                           {pid: s.executed for pid, s in states.items()})
    log_path.write_text(json.dumps(run.entries, indent=2))
    yaw_acc = accumulated_yaw(run.entries, proposal_objects)
    return {
        "frames": rec_frames,
        "proposals": len(proposals),
        "pruned": sorted(pid for pid, s in states.items() if s.pruned),
        "discovered": sorted(pid for pid, s in states.items() if s.moved_once),
        "not_poked": not_poked,
        "view_spread_deg": {str(pid): round(run.view_spread(s), 1) for pid, s in states.items()},
        "pokes_executed": {str(pid): s.executed for pid, s in states.items()},
        "pokes_skipped": {str(pid): s.skipped for pid, s in states.items()},
        "protective_stops": sum(s.stopped for s in states.values()),
        "sim": {"contacts_non_target_steps": contacts, "accumulated_yaw_deg": yaw_acc},
    }


class _PokingRun:
    """One session's pokes: the simulator and its arm, the recorder, the proposals' states,
    the poke log (``entries``) and the pokes drawn on the preview (``arrows``).

    Setting up registers the recorder on the physics steps, writes ``/tf_static`` and records
    the first frame (``before``, the frame every box update starts from)."""

    def __init__(self, session, writer, plane: Plane, states: dict[int, ProposalState], scene: SceneParams,
                 pp: ProposalParams, poking: PokingParams, gt_dir: Path, previews_dir: Path, log: logging.Logger):
        from stages.sim.session import robot_base_in_world

        self.session, self.writer, self.plane, self.states = session, writer, plane, states
        self.scene, self.pp, self.poking, self.previews_dir, self.log = scene, pp, poking, previews_dir, log
        self.world, self.arm = session.world, session.arm
        labels = {uid: k + 1 for k, uid in enumerate(self.world.objects.values())}
        labels[self.world.robot_id] = ROBOT_LABEL
        self.rec = PokeRecorder(session, writer, scene.camera.fps, scene.robot.joint_state_rate_hz, gt_dir, labels)
        self.world.on_tick.append(self.rec.tick)
        self.T_world_base = robot_base_in_world(scene)
        writer.write_static_transforms(session.stamp_ns(), [
            ("world", "base_link", make_transform(None, scene.robot.base_xyz)),
            ("base_link", "base", make_transform(rotation_about_z(np.pi), None)),
            ("world", "camera_color_optical_frame", self.world.T_world_cam),
        ])
        self.camera: PinholeCamera = self.world.camera
        self.before = self.rec.capture()
        self.home = np.array(scene.robot.home_q)
        self.ready = np.array(scene.robot.ready_q)
        self.arrows: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.entries: list[dict] = []

    def poke_all(self, order: list[int], proposal_objects: dict[int, str | None], bar) -> None:
        """Poke the proposals in ``order``; one without a safe poke is tried again at the end
        (the others may have moved out of the way): once with the paper's policy, and with the
        adaptive one again whenever some poke ran since it was put back."""
        queue = deque((pid, 0) for pid in order)  # (proposal, its next poke iteration)
        deferred: dict[int, int] = {}  # proposal -> pokes executed in all when it was put back
        adaptive = self.poking.policy == "adaptive"
        while queue:
            pid, first_it = queue.popleft()
            target_name = proposal_objects.get(pid)
            it = first_it
            while self._wants_another_poke(self.states[pid], it):
                outcome = self._poke_once(pid, it, target_name, bar)
                if outcome == _UNSAFE:
                    done = self._executed_total()
                    if pid not in deferred or (adaptive and deferred[pid] < done):
                        deferred[pid] = done
                        queue.append((pid, it))
                    break
                if outcome == _DONE:
                    break
                it += 1

    def _executed_total(self) -> int:
        return sum(s.executed for s in self.states.values())

    def _wants_another_poke(self, st: ProposalState, it: int) -> bool:
        """Poke ``it`` is due: under N_p, or (adaptive policy) under ``max_iterations`` while the
        proposal has moved but been seen from too narrow a spread of directions."""
        p = self.poking
        if it < p.iterations:
            return True
        return (p.policy == "adaptive" and it < p.max_iterations and st.moved_once
                and self.view_spread(st) < p.min_view_spread_deg)

    def view_spread(self, st: ProposalState) -> float:
        """The spread (deg) of the camera's viewing directions in the proposal's own frame."""
        view = self.world.T_world_cam[:3, 3] - st.proposal.points.mean(axis=0)
        return view_spread_deg(st.rests, view)

    def report_not_poked(self) -> list[int]:
        """Proposals without an executed poke that were not pruned: logged, written to the poke
        log and the recording as ``not poked`` with the reason; their ids."""
        out = []
        for pid, st in self.states.items():
            if st.executed or st.pruned:
                continue
            why = st.last_skip or "no poke was attempted"
            self.log.warning("proposal %d was never poked (neither movable nor pruned): %s", pid, why)
            event = {"proposal": pid, "phase": "not_poked", "reason": why}
            self.writer.write_poke_event(self.session.stamp_ns(), event)
            self.entries.append({"proposal": pid, "status": "not poked", "reason": why})
            out.append(pid)
        return out

    def _poke_once(self, pid: int, it: int, target_name: str | None, bar) -> str:
        """Poke ``it`` of proposal ``pid``: choose a safe poke, execute it, update the box."""
        st = self.states[pid]
        geom = poke_start_end(st.proposal.corners, self.poking.start_distance, self.poking.poke_distance)
        chosen, why = self._choose_poke(st, geom)
        if chosen is None:
            st.skipped += 1
            st.last_skip = why
            event = {"proposal": pid, "iteration": it, "r_deg": geom.r_deg}
            self.log.warning("proposal %d poke %d skipped: %s", pid, it, why)
            self._record_skip(event, why)
            return _UNSAFE
        mode, g, s3, e3 = chosen
        event = {"proposal": pid, "iteration": it, "start": s3.tolist(), "end": e3.tolist(),
                 "r_deg": g.r_deg, "mode": mode}
        bar.update(1)
        if not self._descend(st, event, s3, target_name):
            return _DONE
        stopped, after, yaw_change = self._push(st, event, s3, e3)
        result = self._update_box(st, event, s3, e3, stopped, after, yaw_change)
        if not result.moved:
            if not st.moved_once:
                st.pruned = True
                self.log.info("proposal %d did not move: negative, pruned", pid)
                self.writer.write_poke_event(self.session.stamp_ns(), {**event, "phase": "pruned"})
            return _DONE
        st.moved_once = True
        st.rests.append(result.T_world[:3, :3] @ st.rests[-1])
        st.proposal = Proposal(pid, result.points, result.corners, st.proposal.height_m)
        return _NEXT

    def _choose_poke(self, st: ProposalState, geom) -> tuple[tuple | None, str]:
        """The first safe candidate poke as (mode, geometry, start (3,), end (3,)) with the tool
        height above the plane, or None and why each candidate is unsafe."""
        poking, plane = self.poking, self.plane
        reasons = []
        candidates = candidate_pokes(geom, st.proposal.corners, poking.shortened_pokes)
        if poking.policy == "adaptive":
            candidates += self._clearance_candidates(st)
        for mode, g in candidates:
            s3 = np.r_[g.start, _plane_z(plane, g.start) + poking.tool_height_m]
            e3 = np.r_[g.end, _plane_z(plane, g.end) + poking.tool_height_m]
            ok, why = _check_poke(self.arm, st, self.states, s3, e3, plane, self.pp, poking, self.scene, self.ready,
                                  self.world.T_world_cam, g.contact, self.camera)
            if ok:
                return (mode, g, s3, e3), ""
            kind = mode.split("-")[0]
            if kind not in ("clearance", "recentre") or not any(r.startswith(kind) for r in reasons):
                reasons.append(f"{mode}: {why}")  # the first push of a kind stands for all of its kind
        return None, "; ".join(reasons)

    def _clearance_candidates(self, st: ProposalState) -> list[tuple[str, object]]:
        """Pushes away from the neighbours, then towards the table region's middle (full, then
        shortened)."""
        seen = {pid: s.proposal.corners for pid, s in self.states.items()}
        boxes = obstacle_boxes(seen, self.world.T_world_cam[:3, 3], keep=st.proposal.id)
        others = [b for pid, b in boxes.items() if pid != st.proposal.id]
        centre = (np.asarray(self.pp.region_min, dtype=float) + np.asarray(self.pp.region_max, dtype=float)) / 2
        out = []
        for f in (1.0, *self.poking.shortened_pokes):
            out += [(mode if f == 1.0 else f"{mode}-x{f:g}", g)
                    for mode, g, _ in clearance_pokes(st.proposal.corners, others, self.poking, f, centre)]
        return out

    def _record_skip(self, event: dict, why: str) -> None:
        self.writer.write_poke_event(self.session.stamp_ns(), {**event, "phase": "skipped", "reason": why})
        self.entries.append({**event, "status": "skipped", "reason": why})

    def _descend(self, st: ProposalState, event: dict, s3: np.ndarray, target_name: str | None) -> bool:
        """Move above the start point ``s3`` and down to it. False (the poke is skipped, the arm
        back home) if the descent is stopped by something the boxes did not show."""
        arm, poking = self.arm, self.poking
        T_world_base_inv = np.linalg.inv(self.T_world_base)
        above = T_world_base_inv @ _tool_pose(np.r_[s3[:2], s3[2] - poking.tool_height_m + poking.approach_height_m])
        q_above, _, _ = arm.inverse_kinematics(above, self.ready)
        self.rec.watch = [n for n in self.world.objects if n != target_name]  # counted until the arm is home
        arm.move_joints(q_above, poking.joint_speed, poking.joint_accel)
        try:
            arm.move_linear(T_world_base_inv @ _tool_pose(s3), poking.approach_speed, poking.linear_accel)
        except RobotError as exc:  # the descent met something the boxes did not show
            why = f"the tool's descent to the start point was stopped: {exc}"
            self.log.warning("proposal %d poke %d skipped: %s", event["proposal"], event["iteration"], why)
            st.skipped += 1
            self._record_skip(event, why)
            _lift_clear(arm, self.T_world_base, s3, poking, self.log)
            arm.move_joints(self.home, poking.joint_speed, poking.joint_accel)
            self.rec.watch = []
            self.before = self.rec.capture()
            return False
        return True

    def _push(self, st: ProposalState, event: dict, s3: np.ndarray, e3: np.ndarray):
        """Push from ``s3`` to ``e3`` while recording, lift, go home and record the frame after:
        (whether a protective stop ended the push, that frame, each object's yaw change (deg))."""
        arm, poking, world = self.arm, self.poking, self.world
        T_world_base_inv = np.linalg.inv(self.T_world_base)
        self.writer.write_poke_event(self.session.stamp_ns(), {**event, "phase": "start"})
        self.rec.start()
        stopped = False
        yaw_before = {n: yaw_of(world.object_pose(n)[:3, :3]) for n in world.objects}
        try:
            arm.move_linear(T_world_base_inv @ _tool_pose(e3), poking.push_speed, poking.linear_accel)
        except RobotError as exc:
            stopped = True
            st.stopped += 1
            self.log.warning("proposal %d poke %d: %s", event["proposal"], event["iteration"], exc)
        world.settle(poking.settle_s)
        _lift_clear(arm, self.T_world_base, s3, poking, self.log)
        self.rec.stop()
        self.writer.write_poke_event(self.session.stamp_ns(), {**event, "phase": "end", "protective_stop": stopped})
        arm.move_joints(self.home, poking.joint_speed, poking.joint_accel)
        self.rec.watch = []
        world.settle(0.2)
        after = self.rec.capture()
        st.executed += 1
        self.arrows.append((event["proposal"], s3, e3))
        yaw_change = {n: float(np.degrees(_wrap(yaw_of(world.object_pose(n)[:3, :3]) - yaw_before[n])))
                      for n in world.objects}
        return stopped, after, yaw_change

    def _update_box(self, st: ProposalState, event: dict, s3: np.ndarray, e3: np.ndarray, stopped: bool, after,
                    yaw_change: dict[str, float]):
        """Track the proposal from the frame before the poke through the recorded ones to
        ``after``, log the poke and save its preview; the tracking result."""
        pid, it = event["proposal"], event["iteration"]
        rec, camera, T_world_cam = self.rec, self.camera, self.world.T_world_cam
        sequence = [TrackFrame(self.before.rgb, self.before.depth), *rec.kept, TrackFrame(after.rgb, after.depth)]
        with one_openmp_thread():  # open3d's ICP sums over threads in whatever order they finish
            result = track_proposal(st.proposal, sequence, camera, T_world_cam, self.plane, self.pp,
                                    self.poking.track, tool_radius=self.scene.robot.pusher.radius_m + 0.02)
        entry = {**event, "status": "stopped" if stopped else "executed", "moved": result.moved,
                 "moving_pixels": result.moving_pixels, "translation_m": result.translation_m,
                 "rotation_deg": result.rotation_deg, "flow_inliers": result.flow_inliers,
                 "icp_fitness": result.icp_fitness, "frame_after": rec.frames - 1,
                 "sim_yaw_change_deg": yaw_change}
        self.entries.append(entry)
        _save_poke_preview(self.previews_dir / f"{len(self.entries):02d}_proposal{pid}_poke{it}.png", after.rgb,
                           [st.proposal, Proposal(pid, result.points, result.corners, st.proposal.height_m)],
                           camera, T_world_cam, (pid, s3, e3))
        self.before = after
        return result


def _load_proposals(folder: Path) -> tuple[Plane, list[Proposal]]:
    plane = Plane.from_dict(json.loads((folder / "plane.json").read_text()))
    points = np.load(folder / "points.npz")
    props = []
    for d in json.loads((folder / "proposals.json").read_text()):
        props.append(Proposal(d["id"], points[f"proposal_{d['id']}"].astype(np.float64), np.array(d["corners"]),
                              d["height_m"]))
    return plane, props


def _plane_z(plane: Plane, xy: np.ndarray) -> float:
    n = plane.normal
    return float(-(n[0] * xy[0] + n[1] * xy[1] + plane.offset) / n[2])


def _tool_pose(xyz: np.ndarray) -> np.ndarray:
    return make_transform(TOOL_DOWN, xyz)


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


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
