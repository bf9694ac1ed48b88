"""The ``kortex`` arm driver: a real Kinova Gen3 Lite through Kinova's Kortex Python API.

NOT RUN ON HARDWARE. The calls follow Kinova's own examples (see
``../shared/reference/kinova-gen3-lite-facts.md`` section 5); the tests drive this driver with a
recording fake of the Kortex ``BaseClient`` and check the conversions and the call sequence only.

``kortex_api`` is not on PyPI (Kinova ships a wheel); it is imported in :func:`connect` only, so
nothing else needs it.

- Trajectories: our timed joint trajectory becomes a ``WaypointList`` of ``AngularWaypoint``\\ s
  (angles in degrees in [0, 360), ``duration`` = time since the previous waypoint), without
  blending, so the arm passes through the planner's samples. The first sample is the current
  state and is not sent. It is validated with ``ValidateWaypointList`` (a non-empty
  ``trajectory_error_report`` refuses it), executed with ``ExecuteWaypointTrajectory``, and the
  driver waits for ``ACTION_END`` or ``ACTION_ABORT`` from ``OnNotificationActionTopic``,
  polling the stop check; a stop calls ``base.Stop()``.
- Gripper: ``SendGripperCommand`` in ``GRIPPER_POSITION`` mode (0 open, 1 closed), then
  ``GetMeasuredGripperMovement`` is polled until the fingers stop. A close that stops short of
  its target by more than ``object_margin`` means an object is between the fingers.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pomona.common import robot_description as rd
from pomona.common.messages import ExecuteStatus, JointTrajectory

from .base import (
    ArmDriver,
    DriverError,
    ExecutionResult,
    GripperReading,
    GripperResult,
    JointReading,
    StopCheck,
)

FINGER_ID = 1


def rad_to_kortex_deg(q_rad: np.ndarray) -> np.ndarray:
    """Joint angles in rad to Kortex degrees in [0, 360)."""
    d = np.degrees(np.asarray(q_rad, dtype=float)) % 360.0
    return np.where(d >= 360.0 - 1e-9, 0.0, d)


def kortex_deg_to_rad(d_deg: np.ndarray) -> np.ndarray:
    """Kortex degrees (any turn) to rad in (-pi, pi]."""
    r = np.radians(np.asarray(d_deg, dtype=float))
    w = (r + math.pi) % (2 * math.pi) - math.pi
    return np.where(w <= -math.pi + 1e-12, math.pi, w)


@dataclass(frozen=True)
class Waypoint:
    angles_deg: tuple[float, ...]
    duration_s: float  # since the previous waypoint


def trajectory_to_waypoints(traj: JointTrajectory, max_waypoints: int = 200,
                            min_interval_s: float = 0.02) -> list[Waypoint]:
    """The trajectory's samples after the first, thinned to at most ``max_waypoints`` and to
    intervals of at least ``min_interval_s`` (the last sample is always kept)."""
    if max_waypoints < 1:
        raise ValueError("max_waypoints must be >= 1")
    t = traj.times_s
    idx = [0]
    for i in range(1, len(t)):
        if t[i] - t[idx[-1]] >= min_interval_s or i == len(t) - 1:
            idx.append(i)
    body = idx[1:]
    if len(body) > max_waypoints:
        pick = np.linspace(0, len(body) - 1, max_waypoints).round().astype(int)
        body = [body[k] for k in sorted(set(pick.tolist()))]
    out, prev = [], 0
    for i in body:
        out.append(Waypoint(tuple(float(x) for x in rad_to_kortex_deg(traj.positions_rad[i])), float(t[i] - t[prev])))
        prev = i
    return out


def build_waypoint_list(pb: Any, waypoints: list[Waypoint]) -> Any:
    """A ``Base_pb2.WaypointList`` of angular waypoints (no blending, per-waypoint durations)."""
    wl = pb.WaypointList()
    wl.duration = 0.0
    wl.use_optimal_blending = False
    for k, wp in enumerate(waypoints):
        w = wl.waypoints.add()
        w.name = f"waypoint_{k}"
        w.angular_waypoint.angles.extend(list(wp.angles_deg))
        w.angular_waypoint.duration = wp.duration_s
    return wl


def gripper_command(pb: Any, position: float) -> Any:
    if not 0.0 <= position <= 1.0:
        raise ValueError(f"gripper position must be in [0, 1], got {position}")
    cmd = pb.GripperCommand()
    cmd.mode = pb.GRIPPER_POSITION
    f = cmd.gripper.finger.add()
    f.finger_identifier = FINGER_ID
    f.value = float(position)
    return cmd


class KortexDriver(ArmDriver):
    name = "kortex"

    def __init__(self, base: Any, pb: Any, *, max_waypoints: int = 200, action_margin_s: float = 10.0,
                 gripper_timeout_s: float = 4.0, object_margin: float = 0.03, poll_s: float = 0.02,
                 sleep: Callable[[float], None] = time.sleep, on_close: Callable[[], None] | None = None) -> None:
        self.base = base
        self.pb = pb
        self.max_waypoints = max_waypoints
        self.action_margin_s = action_margin_s
        self.gripper_timeout_s = gripper_timeout_s
        self.object_margin = object_margin
        self.poll_s = poll_s
        self._sleep = sleep
        self._on_close = on_close
        self._object = False

    # ---------------------------------------------------------------- state
    def read_joints(self) -> JointReading:
        angles = self.base.GetMeasuredJointAngles()
        by_id = {int(j.joint_identifier): float(j.value) for j in angles.joint_angles}
        if sorted(by_id) != list(range(6)):
            raise DriverError(f"GetMeasuredJointAngles returned joints {sorted(by_id)}, expected 0..5")
        q = kortex_deg_to_rad(np.array([by_id[i] for i in range(6)]))
        return JointReading(q, np.zeros(6), np.zeros(6))

    def _gripper_position(self) -> float:
        meas = self.base.GetMeasuredGripperMovement(self.pb.GripperRequest(mode=self.pb.GRIPPER_POSITION))
        return float(meas.finger[0].value)

    def read_gripper(self) -> GripperReading:
        r = min(max(self._gripper_position(), 0.0), 1.0)
        return GripperReading(r, rd.gripper_width_from_position(r), False, self._object)

    # ---------------------------------------------------------------- motion
    def execute(self, trajectory: JointTrajectory, should_stop: StopCheck) -> ExecutionResult:
        pb = self.pb
        wl = build_waypoint_list(pb, trajectory_to_waypoints(trajectory, self.max_waypoints))
        report = self.base.ValidateWaypointList(wl)
        errors = list(report.trajectory_error_report.trajectory_error_elements)
        if errors:
            return ExecutionResult(ExecuteStatus.REFUSED, f"ValidateWaypointList: {len(errors)} error(s): "
                                   + "; ".join(str(e) for e in errors[:3]), 0.0, self.read_joints().position_rad)
        done = threading.Event()
        outcome: dict[str, Any] = {}

        def on_action(notification: Any) -> None:
            if notification.action_event in (pb.ACTION_END, pb.ACTION_ABORT):
                outcome["event"] = notification.action_event
                done.set()

        handle = self.base.OnNotificationActionTopic(on_action, pb.NotificationOptions())
        t0 = time.monotonic()
        deadline = t0 + trajectory.duration_s + self.action_margin_s
        status, message = ExecuteStatus.SUCCEEDED, "done"
        try:
            self.base.ExecuteWaypointTrajectory(wl)
            while not done.wait(self.poll_s):
                reason = should_stop()
                if reason:
                    self.base.Stop()
                    status, message = ExecuteStatus.ABORTED, f"stopped: {reason}"
                    break
                if time.monotonic() > deadline:
                    self.base.Stop()
                    status, message = ExecuteStatus.ABORTED, "no ACTION_END in time"
                    break
            else:
                if outcome.get("event") == pb.ACTION_ABORT:
                    reason = should_stop()  # a stop from another thread aborts the action too
                    status, message = ExecuteStatus.ABORTED, (f"stopped: {reason}" if reason
                                                              else "the arm sent ACTION_ABORT")
        finally:
            self.base.Unsubscribe(handle)
        return ExecutionResult(status, message, time.monotonic() - t0, self.read_joints().position_rad)

    def gripper(self, action: str, width_m: float | None = None, effort: float | None = None) -> GripperResult:
        if action == "open":
            target = 0.0
        elif action == "close":
            target = 1.0 if width_m is None else rd.gripper_position_from_width(width_m)
        else:
            raise ValueError(f"gripper action must be 'open' or 'close', got {action!r}")
        t0 = time.monotonic()
        self.base.SendGripperCommand(gripper_command(self.pb, target))
        last, still = self._gripper_position(), 0
        while time.monotonic() - t0 < self.gripper_timeout_s and still < 3:
            self._sleep(self.poll_s)
            now = self._gripper_position()
            still = still + 1 if abs(now - last) < 0.002 else 0
            last = now
        reached = abs(last - target) <= self.object_margin
        self._object = action == "close" and last < target - self.object_margin
        note = "" if effort is None else " (effort ignored: Kortex GRIPPER_FORCE is not implemented)"
        r = min(max(last, 0.0), 1.0)
        reading = GripperReading(r, rd.gripper_width_from_position(r), False, self._object)
        ok = reached or self._object
        msg = ("object between the fingers" if self._object else "reached" if reached else
               f"stopped at {last:.3f}, target {target:.3f}") + note
        return GripperResult(ok, msg, reading, time.monotonic() - t0)

    def stop(self) -> None:
        self.base.Stop()

    def close(self) -> None:
        if self._on_close is not None:
            self._on_close()


def connect(ip: str = "192.168.1.10", user: str = "admin", password: str = "admin", port: int = 10000,
            session_timeout_ms: int = 60000, **driver_kwargs: Any) -> KortexDriver:
    """Open a TCP session to a Gen3 Lite (Kinova's ``utilities.py`` pattern) and return the driver."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.messages import Base_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
    except ImportError as exc:
        raise DriverError("the kortex driver needs Kinova's kortex_api wheel (not on PyPI: install "
                          "kortex_api-2.x-py3-none-any.whl from Kinova), import failed: " + str(exc)) from exc
    transport = TCPTransport()
    router = RouterClient(transport, RouterClient.basicErrorCallback)
    transport.connect(ip, port)
    info = Session_pb2.CreateSessionInfo()
    info.username, info.password = user, password
    info.session_inactivity_timeout = session_timeout_ms
    info.connection_inactivity_timeout = 2000
    manager = SessionManager(router)
    manager.CreateSession(info)
    base = BaseClient(router)
    base.SetServoingMode(Base_pb2.ServoingModeInformation(servoing_mode=Base_pb2.SINGLE_LEVEL_SERVOING))

    def _close() -> None:
        manager.CloseSession()
        transport.disconnect()

    return KortexDriver(base, Base_pb2, on_close=_close, **driver_kwargs)
