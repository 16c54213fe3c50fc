"""A gripper that only logs: the dry run beside a dry-run UR5 (``stages.robot.ur_rtde_arm``).
Commands are validated as for a WSG 50 (gap within its stroke, force within its limit) and
appended to ``command_log``; the gap follows the commands."""

from __future__ import annotations

import logging

from stages.robot.gripper import ParallelGripper
from stages.robot.interface import RobotError

log = logging.getLogger(__name__)


class DryRunGripper(ParallelGripper):
    def __init__(self, stroke_m: float = 0.110, max_force_n: float = 80.0):
        self.stroke_m, self.max_force_n = float(stroke_m), float(max_force_n)
        self._gap = self.stroke_m
        #: every command accepted, in order: {"cmd": "open", "gap_m": ..} or {"cmd": "close", "force_n": ..}
        self.command_log: list[dict] = []

    def open_to(self, gap_m: float) -> None:
        if not 0.0 <= gap_m <= self.stroke_m:
            raise RobotError(f"a gap of {gap_m} m is outside the gripper's stroke [0, {self.stroke_m}]")
        self._gap = float(gap_m)
        self.command_log.append({"cmd": "open", "gap_m": round(float(gap_m), 5)})
        log.info("gripper dry run: open to %.4f m", gap_m)

    def close(self, force_n: float) -> None:
        if not 0 < force_n <= self.max_force_n:
            raise RobotError(f"a grip force of {force_n} N is outside (0, {self.max_force_n}]")
        self.command_log.append({"cmd": "close", "force_n": float(force_n)})
        log.info("gripper dry run: close at %.1f N", force_n)

    def gap(self) -> float:
        return self._gap
