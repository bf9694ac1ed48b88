"""What every arm driver provides to the arm service (sim: the twin; kortex: a real Gen3 Lite).

A driver executes one trajectory at a time (the service guarantees that), polls ``should_stop``
while it moves and stops the arm when it returns a reason, and reports robot time.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pomona.common.messages import Contact, ExecuteStatus, JointTrajectory

StopCheck = Callable[[], str | None]  # returns a reason to stop, or None to go on


class DriverError(RuntimeError):
    """The driver could not talk to its arm (connection, SDK missing, twin not answering)."""


@dataclass(frozen=True)
class JointReading:
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    effort: np.ndarray


@dataclass(frozen=True)
class GripperReading:
    position: float  # Kortex convention: 0 = open, 1 = closed
    width_m: float
    is_moving: bool = False
    object_detected: bool = False


@dataclass(frozen=True)
class ExecutionResult:
    status: ExecuteStatus
    message: str
    duration_s: float  # robot time the motion took
    final_rad: np.ndarray
    contacts: list[Contact] = field(default_factory=list)


@dataclass(frozen=True)
class GripperResult:
    success: bool
    message: str
    reading: GripperReading
    duration_s: float = 0.0  # robot time


class ArmDriver(abc.ABC):
    name: str = ""

    @abc.abstractmethod
    def read_joints(self) -> JointReading: ...

    @abc.abstractmethod
    def read_gripper(self) -> GripperReading: ...

    @abc.abstractmethod
    def execute(self, trajectory: JointTrajectory, should_stop: StopCheck) -> ExecutionResult: ...

    @abc.abstractmethod
    def gripper(self, action: str, width_m: float | None = None, effort: float | None = None) -> GripperResult: ...

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop any motion now (called from another thread than ``execute``)."""

    def refresh(self) -> None:  # noqa: B027 (optional hook)
        """Re-read the state from the arm before a motion is checked (sim: the twin may have been reset)."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Release connections."""
