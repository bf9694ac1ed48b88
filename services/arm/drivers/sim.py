"""The ``sim`` arm driver: executes in the digital twin (``pomona sim``) over its @sim keys.

The twin owns the world: the arm's joints, the gripper, the apples. This driver sends a
trajectory in chunks of about ``chunk_s`` of robot time (``ks.sim_execute``), so a stop query
or a lost heartbeat takes effect between chunks, at most ``chunk_s`` of robot time late. The
twin judges every chunk and returns its contacts; their times are shifted to the start of the
whole motion. ``time_factor`` 0 runs as fast as the twin can, 1 in real time.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time

import numpy as np
import zenoh
from pomona.common import robot_description as rd
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    Contact,
    ExecuteStatus,
    JointTrajectory,
    SimExecuteReply,
    SimExecuteRequest,
    SimGripperReply,
    SimGripperRequest,
    SimRequest,
    SimState,
)
from pomona.common.transport import TransportError, query

from .base import (
    ArmDriver,
    DriverError,
    ExecutionResult,
    GripperReading,
    GripperResult,
    JointReading,
    StopCheck,
)

log = logging.getLogger("pomona.arm.sim")


def split_trajectory(traj: JointTrajectory, chunk_s: float) -> list[JointTrajectory]:
    """Cut ``traj`` at samples into consecutive pieces of at least ``chunk_s`` (the last may be
    shorter); neighbouring pieces share their boundary sample, each piece's time starts at 0."""
    if not chunk_s > 0:
        raise ValueError(f"chunk_s must be positive, got {chunk_s}")
    t = traj.times_s
    cuts = [0]
    for i in range(1, len(t)):
        if t[i] - t[cuts[-1]] >= chunk_s or i == len(t) - 1:
            cuts.append(i)
    if cuts[-1] != len(t) - 1:
        cuts.append(len(t) - 1)
    out: list[JointTrajectory] = []
    for a, b in itertools.pairwise(cuts):
        sl = slice(a, b + 1)
        out.append(JointTrajectory(label=f"{traj.label}[{len(out)}]", joint_names=list(traj.joint_names),
                                   times_s=t[sl] - t[a], positions_rad=traj.positions_rad[sl],
                                   velocities_rad_s=traj.velocities_rad_s[sl],
                                   accelerations_rad_s2=traj.accelerations_rad_s2[sl]))
    return out


def gripper_motion_s(from_position: float, to_position: float) -> float:
    """Robot time for the fingers to move between two Kortex positions (finger joint at 0.6 rad/s)."""
    return abs(to_position - from_position) * rd.GRIPPER_CLOSED_Q / rd.GRIPPER_SPEED_RAD_S


class SimDriver(ArmDriver):
    name = "sim"

    def __init__(self, session: zenoh.Session, ks: KeySpace, *, time_factor: float = 0.0, chunk_s: float = 0.25,
                 timeout_s: float = 10.0) -> None:
        if time_factor < 0:
            raise ValueError("time_factor must be >= 0")
        self._session = session
        self._ks = ks
        self.time_factor = time_factor
        self.chunk_s = chunk_s
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._busy = False
        self._synced_at = 0.0
        self.sync_period_s = 0.5
        self._sync()

    def _sync(self) -> None:
        """Take the arm and gripper state from the twin (it may have been reset to another scene)."""
        state = self._state()
        width = float(state.gripper_width_m)
        with self._lock:
            self._joints = np.asarray(state.joints_rad, dtype=float)[:6].copy()
            self._gripper = GripperReading(rd.gripper_position_from_width(width), width, False,
                                           state.grasped_apple_id is not None)
            self._synced_at = time.monotonic()

    def refresh(self) -> None:
        self._sync()

    def _maybe_sync(self) -> None:
        with self._lock:
            due = not self._busy and time.monotonic() - self._synced_at > self.sync_period_s
        if due:
            try:
                self._sync()
            except DriverError as exc:  # keep the last known state; the next execute fails loudly
                log.warning("state sync with the twin failed: %s", exc)

    def _state(self) -> SimState:
        try:
            return query(self._session, self._ks.sim_state, SimRequest(action="state"), SimState, self.timeout_s)
        except TransportError as exc:
            raise DriverError(f"the twin does not answer {self._ks.sim_state} (is `pomona sim` running?): {exc}") from exc

    def read_joints(self) -> JointReading:
        self._maybe_sync()
        with self._lock:
            q = self._joints.copy()
        return JointReading(q, np.zeros(6), np.zeros(6))

    def read_gripper(self) -> GripperReading:
        with self._lock:
            return self._gripper

    def execute(self, trajectory: JointTrajectory, should_stop: StopCheck) -> ExecutionResult:
        with self._lock:
            self._busy = True
        try:
            return self._execute(trajectory, should_stop)
        finally:
            with self._lock:
                self._busy = False
                self._synced_at = time.monotonic()

    def _execute(self, trajectory: JointTrajectory, should_stop: StopCheck) -> ExecutionResult:
        contacts: list[Contact] = []
        elapsed = 0.0
        touching: set[tuple[str, str]] = set()  # contacts of the previous chunk
        for piece in split_trajectory(trajectory, self.chunk_s):
            reason = should_stop()
            if reason:
                return ExecutionResult(ExecuteStatus.ABORTED, f"stopped: {reason}", elapsed, self.read_joints().position_rad,
                                       contacts)
            try:
                rep = query(self._session, self._ks.sim_execute,
                            SimExecuteRequest(trajectory=piece, time_factor=self.time_factor), SimExecuteReply,
                            self.timeout_s + piece.duration_s * max(self.time_factor, 0.0) * 2)
            except TransportError as exc:
                raise DriverError(f"twin execute failed: {exc}") from exc
            first_step_s = float(piece.times_s[1])  # the twin's first check is within the first interval
            for c in rep.contacts:
                if c.time_s <= first_step_s + 1e-9 and (c.link, c.object_name) in touching:
                    continue  # the same contact, going on across the chunk boundary
                contacts.append(Contact(time_s=c.time_s + elapsed, link=c.link, object_name=c.object_name,
                                        object_class=c.object_class, hard=c.hard, depth_m=c.depth_m))
            touching = {(c.link, c.object_name) for c in rep.contacts}
            elapsed += rep.sim_duration_s if rep.sim_duration_s > 0 else piece.duration_s
            with self._lock:
                self._joints = np.asarray(rep.final_joints_rad, dtype=float)[:6].copy()
            if not rep.success:
                return ExecutionResult(ExecuteStatus.ABORTED, f"twin: {rep.message}", elapsed,
                                       self.read_joints().position_rad, contacts)
        return ExecutionResult(ExecuteStatus.SUCCEEDED, "done", elapsed, self.read_joints().position_rad, contacts)

    def gripper(self, action: str, width_m: float | None = None, effort: float | None = None) -> GripperResult:
        before = self.read_gripper()
        try:
            rep = query(self._session, self._ks.sim_gripper, SimGripperRequest(action=action, width_m=width_m),
                        SimGripperReply, self.timeout_s)
        except TransportError as exc:
            raise DriverError(f"twin gripper failed: {exc}") from exc
        width = float(rep.width_m)
        reading = GripperReading(rd.gripper_position_from_width(width), width, False, rep.grasped_apple_id is not None)
        with self._lock:
            self._gripper = reading
        return GripperResult(rep.success, rep.message, reading, gripper_motion_s(before.position, reading.position))

    def stop(self) -> None:
        """Takes effect between chunks (the service's stop flag is polled by ``execute``)."""
