# ruff: noqa: N802, RUF012  (Kinova's method names; protobuf-like class tables)
"""A recording fake of Kinova's Kortex ``BaseClient`` and the ``Base_pb2`` messages it uses.

Kinova's SDK is not installable here, so the kortex driver is tested against this stand-in. It
mimics the protobuf surface the driver touches (attribute fields, ``repeated.add()``/``extend``,
keyword constructors, the enum constants) and the BaseClient calls of the Kinova examples. Every
call is recorded in ``calls`` as ``(name, argument)``. A waypoint trajectory "moves" by setting
the measured angles to the last waypoint after ``sum(durations) * time_scale`` seconds, then
sends ACTION_END (or ACTION_ABORT when ``abort_next`` is set) to the subscribed callback.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace
from typing import Any


class Repeated(list):
    def __init__(self, factory=None):
        super().__init__()
        self._factory = factory

    def add(self, **kw):
        item = self._factory(**kw)
        self.append(item)
        return item


class Msg:
    """A protobuf-like message: unknown attributes are sub-messages, ``_repeated`` are lists."""

    _repeated: dict[str, Any] = {}

    def __init__(self, **kw):
        for name, factory in self._repeated.items():
            object.__setattr__(self, name, Repeated(factory))
        for k, v in kw.items():
            setattr(self, k, v)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        sub = Msg()
        object.__setattr__(self, name, sub)
        return sub


class AngularWaypoint(Msg):
    _repeated = {"angles": float, "maximum_velocities": float}

    def __init__(self, **kw):
        self.duration = 0.0
        super().__init__(**kw)


class Waypoint(Msg):
    def __init__(self, **kw):
        self.name = ""
        self.angular_waypoint = AngularWaypoint()
        super().__init__(**kw)


class WaypointList(Msg):
    _repeated = {"waypoints": Waypoint}

    def __init__(self, **kw):
        self.duration = 0.0
        self.use_optimal_blending = True
        super().__init__(**kw)


class Finger(Msg):
    def __init__(self, **kw):
        self.finger_identifier = 0
        self.value = 0.0
        super().__init__(**kw)


class Gripper(Msg):
    _repeated = {"finger": Finger}


class GripperCommand(Msg):
    def __init__(self, **kw):
        self.mode = 0
        self.gripper = Gripper()
        self.duration = 0.0
        super().__init__(**kw)


class GripperRequest(Msg):
    def __init__(self, **kw):
        self.mode = 0
        super().__init__(**kw)


class NotificationOptions(Msg):
    pass


pb = SimpleNamespace(
    WaypointList=WaypointList, GripperCommand=GripperCommand, GripperRequest=GripperRequest,
    NotificationOptions=NotificationOptions,
    GRIPPER_FORCE=1, GRIPPER_SPEED=2, GRIPPER_POSITION=3,
    ACTION_START=0, ACTION_END=1, ACTION_ABORT=2, ACTION_PAUSE=3,
)


class FakeBase:
    """Records calls; moves instantly-ish (``time_scale`` seconds per second of trajectory)."""

    def __init__(self, angles_deg=(0.0, 344.0, 75.0, 0.0, 300.0, 0.0), time_scale: float = 0.0,
                 object_at: float | None = None) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.angles_deg = list(angles_deg)
        self.gripper = 0.0
        self.time_scale = time_scale
        self.object_at = object_at  # a closing gripper stops here (an apple between the fingers)
        self.validation_errors: list[str] = []
        self.abort_next = False
        self._callbacks: dict[int, Any] = {}
        self._next_handle = 1
        self._stop = threading.Event()
        self._lock = threading.Lock()

    # -- notifications
    def OnNotificationActionTopic(self, callback, options):
        self.calls.append(("OnNotificationActionTopic", options))
        h = self._next_handle
        self._next_handle += 1
        self._callbacks[h] = callback
        return SimpleNamespace(identifier=h)

    def Unsubscribe(self, handle):
        self.calls.append(("Unsubscribe", handle.identifier))
        self._callbacks.pop(handle.identifier, None)

    def _notify(self, event):
        for cb in list(self._callbacks.values()):
            cb(SimpleNamespace(action_event=event))

    # -- motion
    def ValidateWaypointList(self, wl):
        self.calls.append(("ValidateWaypointList", wl))
        return SimpleNamespace(trajectory_error_report=SimpleNamespace(
            trajectory_error_elements=list(self.validation_errors)))

    def ExecuteWaypointTrajectory(self, wl):
        self.calls.append(("ExecuteWaypointTrajectory", wl))
        self._stop.clear()
        total = sum(w.angular_waypoint.duration for w in wl.waypoints)
        target = list(wl.waypoints[-1].angular_waypoint.angles)
        abort = self.abort_next
        self.abort_next = False

        def run():
            self._notify(pb.ACTION_START)
            if self._stop.wait(total * self.time_scale):
                self._notify(pb.ACTION_ABORT)
                return
            if abort:
                self._notify(pb.ACTION_ABORT)
                return
            with self._lock:
                self.angles_deg = target
            self._notify(pb.ACTION_END)

        threading.Thread(target=run, daemon=True).start()

    def Stop(self):
        self.calls.append(("Stop", None))
        self._stop.set()

    def GetMeasuredJointAngles(self):
        with self._lock:
            angles = list(self.angles_deg)
        return SimpleNamespace(joint_angles=[SimpleNamespace(joint_identifier=i, value=v)
                                             for i, v in enumerate(angles)])

    # -- gripper
    def SendGripperCommand(self, cmd):
        self.calls.append(("SendGripperCommand", cmd))
        target = cmd.gripper.finger[0].value
        if self.object_at is not None and target > self.object_at:
            target = self.object_at
        self.gripper = target

    def GetMeasuredGripperMovement(self, req):
        self.calls.append(("GetMeasuredGripperMovement", req.mode))
        return SimpleNamespace(finger=[SimpleNamespace(value=self.gripper)])

    def names(self) -> list[str]:
        return [c[0] for c in self.calls if c[0] != "GetMeasuredGripperMovement"]


def wait_until(pred, timeout_s=5.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.01)
    return False
