"""The recorder of a poking session: camera frames at a fixed rate while objects move, joint
states at their own rate, and the simulator's ground truth of every recorded frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.perception.discovery import TrackFrame
from stages.sim.depth_noise import depth_to_millimetres
from stages.sim.world import Observation


class PokeRecorder:
    """Writes frames (at ``fps`` while ``recording``), joint states (at ``joint_rate_hz``) and
    ground truth (segmentation PNGs under ``gt_dir``, object poses in ``gt_frames``).

    ``session`` is a :class:`~stages.sim.session.SimSession`, ``writer`` a
    :class:`~stages.recording.writer.RecordingWriter`; ``tick`` runs at every physics step.
    ``object_labels`` maps a pybullet body id to its label in the segmentation images."""

    def __init__(self, session, writer, fps: float, joint_rate_hz: float, gt_dir: Path,
                 object_labels: dict[int, int]):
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
        self.writer.write_joint_state(self.session.stamp_ns(), arm.joint_names, arm.joint_positions(),
                                      arm.joint_velocities())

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

