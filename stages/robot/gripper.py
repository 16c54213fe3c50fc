"""A parallel-jaw gripper on the arm's flange, behind one interface (the simulated WSG 50:
``stages.robot.pybullet_gripper``)."""

from __future__ import annotations

from abc import ABC, abstractmethod


class ParallelGripper(ABC):
    """A parallel-jaw gripper. Moves block until done."""

    @abstractmethod
    def open_to(self, gap_m: float) -> None:
        """Move the pads ``gap_m`` apart (m)."""

    @abstractmethod
    def close(self, force_n: float) -> None:
        """Close the pads with ``force_n`` per finger until they stop (on the object or closed)."""

    @abstractmethod
    def gap(self) -> float:
        """The pads' gap now (m): a few mm when closed on nothing."""
