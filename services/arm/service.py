"""``pomona arm --driver sim|kortex``: the arm service.

Publishes JointState and GripperState at ``--rate-hz`` (50-100) on ``ks.arm_joint_state`` /
``ks.arm_gripper_state``. Queryables:

- ``ks.arm_execute`` (ExecuteRequest -> ExecuteReply): replies when the motion is done, aborted
  (stop query, lost heartbeat, the arm or twin aborted) or refused (safety: limits, start state,
  another motion executing), with the reason. Runs on worker threads, never on zenoh's.
- ``ks.arm_gripper`` (GripperCommand -> GripperReply): open, or close to a width.
- ``ks.arm_stop`` (StopRequest -> StopReply): stops the motion in progress.

When an ExecuteRequest asks for a heartbeat (``heartbeat_timeout_s > 0``) its caller must
publish Heartbeat on ``ks.arm_heartbeat`` (with its request_id, or an empty one) more often
than that, or the motion is stopped.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time

import zenoh
from pomona.common import robot_description as rd
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    ExecuteReply,
    ExecuteRequest,
    ExecuteStatus,
    GripperCommand,
    GripperReply,
    GripperState,
    Heartbeat,
    JointState,
    StopReply,
    StopRequest,
)
from pomona.common.service import StopOnSignals, exit_watchdog
from pomona.common.transport import TypedPublisher, declare_token, open_session, serve, subscribe

from .drivers.base import ArmDriver, DriverError, GripperReading
from .safety import ExecutionSlot, HeartbeatWatchdog, SafetyConfig, SafetyViolation, check_trajectory

log = logging.getLogger("pomona.arm")


def _now_ns() -> int:
    return time.time_ns()


def joint_state_msg(driver: ArmDriver) -> JointState:
    r = driver.read_joints()
    return JointState(stamp_ns=_now_ns(), names=list(rd.ARM_JOINT_NAMES), position_rad=r.position_rad,
                      velocity_rad_s=r.velocity_rad_s, effort=r.effort)


def gripper_state_msg(g: GripperReading) -> GripperState:
    return GripperState(stamp_ns=_now_ns(), position=g.position, width_m=g.width_m, is_moving=g.is_moving,
                        object_detected=g.object_detected)


class ArmService:
    """The arm's zenoh shell around a driver and the pure safety checks."""

    def __init__(self, session: zenoh.Session, ks: KeySpace, driver: ArmDriver, *,
                 safety: SafetyConfig | None = None, rate_hz: float = 50.0) -> None:
        if not 1.0 <= rate_hz <= 500.0:
            raise ValueError(f"rate_hz must be in [1, 500], got {rate_hz}")
        self.session, self.ks, self.driver = session, ks, driver
        self.safety = safety or SafetyConfig()
        self.rate_hz = rate_hz
        self.slot = ExecutionSlot()
        self._stop_reason: str | None = None
        self._lock = threading.Lock()
        self._watchdog: HeartbeatWatchdog | None = None
        self._watch_id = ""
        self._closing = threading.Event()
        self._entities: list = []
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- handlers
    def handle_execute(self, req: ExecuteRequest) -> ExecuteReply:
        rid = req.request_id
        if not self.slot.acquire(rid):
            return ExecuteReply(rid, ExecuteStatus.REFUSED,
                                f"busy: trajectory {self.slot.owner!r} is executing; never two at once")
        try:
            try:
                self.driver.refresh()
            except DriverError as exc:
                return ExecuteReply(rid, ExecuteStatus.REFUSED, f"driver: cannot read the arm state: {exc}")
            current = self.driver.read_joints().position_rad
            try:
                check_trajectory(req.trajectory, current, config=self.safety)
            except SafetyViolation as exc:
                return ExecuteReply(rid, ExecuteStatus.REFUSED, str(exc), final_state=joint_state_msg(self.driver))
            with self._lock:
                self._stop_reason = None
                self._watchdog = HeartbeatWatchdog(req.heartbeat_timeout_s) if req.heartbeat_timeout_s > 0 else None
                self._watch_id = rid
            try:
                res = self.driver.execute(req.trajectory, self._should_stop)
            except DriverError as exc:
                return ExecuteReply(rid, ExecuteStatus.ABORTED, f"driver: {exc}", final_state=joint_state_msg(self.driver))
            return ExecuteReply(rid, res.status, res.message, duration_s=res.duration_s,
                                final_state=joint_state_msg(self.driver), contacts=list(res.contacts))
        finally:
            with self._lock:
                self._watchdog = None
            self.slot.release(rid)

    def _should_stop(self) -> str | None:
        with self._lock:
            if self._stop_reason is not None:
                return self._stop_reason
            wd = self._watchdog
        if self._closing.is_set():
            return "arm service shutting down"
        if wd is not None and wd.expired():
            return f"no heartbeat for {wd.silence_s():.2f} s (timeout {wd.timeout_s:.2f} s)"
        return None

    def handle_heartbeat(self, hb: Heartbeat) -> None:
        with self._lock:
            wd, rid = self._watchdog, self._watch_id
        if wd is not None and hb.request_id in ("", rid):
            wd.beat()

    def handle_stop(self, req: StopRequest) -> StopReply:
        owner = self.slot.owner
        with self._lock:
            self._stop_reason = req.reason or "stop requested"
        try:
            self.driver.stop()
        except DriverError as exc:
            return StopReply(False, f"driver stop failed: {exc}")
        if owner is None:
            return StopReply(True, "nothing was executing")
        return StopReply(True, f"stopping {owner!r}")

    def handle_gripper(self, cmd: GripperCommand) -> GripperReply:
        if cmd.width_m is not None and not 0.0 <= cmd.width_m <= rd.GRIPPER_OPEN_WIDTH_M:
            return GripperReply(cmd.request_id, False,
                                f"width_m must be in [0, {rd.GRIPPER_OPEN_WIDTH_M}], got {cmd.width_m}")
        if cmd.effort is not None and not 0.0 <= cmd.effort <= 1.0:
            return GripperReply(cmd.request_id, False, f"effort must be in [0, 1], got {cmd.effort}")
        try:
            res = self.driver.gripper(cmd.action, cmd.width_m, cmd.effort)
        except DriverError as exc:
            return GripperReply(cmd.request_id, False, f"driver: {exc}")
        return GripperReply(cmd.request_id, res.success, res.message, gripper_state_msg(res.reading),
                            duration_s=res.duration_s)

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        ks, s = self.ks, self.session
        self._joint_pub = TypedPublisher(s, ks.arm_joint_state, JointState)
        self._gripper_pub = TypedPublisher(s, ks.arm_gripper_state, GripperState)
        self._entities = [
            self._joint_pub, self._gripper_pub,
            serve(s, ks.arm_execute, ExecuteRequest, self.handle_execute, threaded=True, max_workers=2, max_pending=4),
            serve(s, ks.arm_gripper, GripperCommand, self.handle_gripper, threaded=True, max_workers=1),
            serve(s, ks.arm_stop, StopRequest, self.handle_stop),
            subscribe(s, ks.arm_heartbeat, Heartbeat, self.handle_heartbeat),
        ]
        self._thread = threading.Thread(target=self._publish_loop, name="arm-state", daemon=True)
        self._thread.start()
        self._entities.append(declare_token(s, ks.health("arm")))

    def _publish_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._closing.is_set():
            try:
                self._joint_pub.put(joint_state_msg(self.driver))
                self._gripper_pub.put(gripper_state_msg(self.driver.read_gripper()))
            except DriverError as exc:
                log.warning("state read failed: %s", exc)
            next_t += period
            self._closing.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for ent in reversed(self._entities):
            ent.undeclare()
        self._entities = []


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona arm", description=__doc__.splitlines()[0])
    p.add_argument("--driver", choices=("sim", "kortex"), default="sim")
    p.add_argument("--robot-id", default=os.environ.get("POMONA_ROBOT_ID", "default"))
    p.add_argument("--rate-hz", type=float, default=50.0, help="joint/gripper state rate (50-100)")
    p.add_argument("--time-factor", type=float, default=0.0, help="sim: 0 = as fast as possible, 1 = real time")
    p.add_argument("--chunk-s", type=float, default=0.25, help="sim: robot time per twin query (stop latency)")
    p.add_argument("--start-tolerance-rad", type=float, default=SafetyConfig.start_tolerance_rad)
    p.add_argument("--ip", default="192.168.1.10", help="kortex: the arm's address")
    p.add_argument("--user", default="admin")
    p.add_argument("--password", default="admin")
    p.add_argument("--log-level", default="INFO")
    return p


def make_driver(args: argparse.Namespace, session: zenoh.Session, ks: KeySpace) -> ArmDriver:
    if args.driver == "sim":
        from .drivers.sim import SimDriver

        return SimDriver(session, ks, time_factor=args.time_factor, chunk_s=args.chunk_s)
    from .drivers.kortex import connect

    return connect(args.ip, args.user, args.password)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s arm %(levelname)s %(message)s")
    ks = KeySpace(args.robot_id)
    done = threading.Event()
    signals = StopOnSignals(done, "arm").install()  # not Event.set() in the handler (see there)
    session = open_session()
    service: ArmService | None = None
    driver: ArmDriver | None = None
    try:
        deadline = time.monotonic() + 30.0
        while driver is None:
            try:
                driver = make_driver(args, session, ks)
            except DriverError as exc:
                if args.driver != "sim" or time.monotonic() > deadline or done.is_set():
                    log.error("%s", exc)
                    return 2
                log.info("waiting for the twin: %s", exc)
                done.wait(1.0)
        service = ArmService(session, ks, driver, safety=SafetyConfig(start_tolerance_rad=args.start_tolerance_rad),
                             rate_hz=args.rate_hz)
        service.start()
        log.info("arm (%s driver) serving %s", driver.name, ks.arm_execute)
        done.wait()
    finally:
        with exit_watchdog("arm", 10.0):
            if service is not None:
                service.close()
            if driver is not None:
                driver.close()
            session.close()
        signals.restore()
    return 0
