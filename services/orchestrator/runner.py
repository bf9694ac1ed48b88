"""The orchestrator's zenoh shell: runs the pure state machine's commands as queries.

One loop owns the :class:`~.fsm.Machine`. Events come from a queue: results of commands (run
one at a time on a worker thread, each query with a timeout), liveliness changes of the
required services, and orchestrator commands (start, pause, resume, stop). After every step the
runner publishes the FSM state (latched, so late joiners get it), and executes the new commands.

While a trajectory executes the runner publishes heartbeats for it, so the arm stops by itself
if the orchestrator dies. A timed-out or failed query becomes a failed result event; the
machine decides whether to retry.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import zenoh
from pomona.common import robot_description as rd
from pomona.common.codec import MessageError
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    ApplePoseReply,
    ApplePoseRequest,
    Contact,
    ExecuteReply,
    ExecuteRequest,
    ExecuteStatus,
    FsmEvent,
    FsmState,
    GripperCommand,
    GripperReply,
    HarvestAttempt,
    Heartbeat,
    JointState,
    JointTrajectory,
    OrchestratorCommand,
    OrchestratorReply,
    PlanningSceneSummary,
    PlanReply,
    PlanRequest,
    SceneUpdateRequest,
    SceneUpdateSummary,
    SimGroundTruth,
    SimRequest,
    StopReply,
    StopRequest,
)
from pomona.common.transport import (
    LatchedPublisher,
    Latest,
    LivenessWatcher,
    ServicesMissing,
    TransportError,
    TypedPublisher,
    declare_token,
    query,
    serve,
)

from . import fsm
from .records import AttemptLog, build_attempt, judge

log = logging.getLogger("pomona.orchestrator")

REQUIRED_SERVICES: tuple[str, ...] = ("camera", "perception", "planner", "arm")
MIN_HEARTBEATS_PER_TIMEOUT = 3  # the arm's watchdog outlasts this many heartbeat periods
NO_HELD_APPLE_RADIUS_M = 0.001  # the planner reads a held radius of 0 as "the named apple's radius"


@dataclass(frozen=True)
class Timeouts:
    gripper_s: float = 10.0
    plan_s: float = 15.0
    scene_s: float = 60.0
    apple_pose_s: float = 5.0
    stop_s: float = 2.0
    truth_s: float = 5.0
    planner_scene_s: float = 10.0  # for the planner to rebuild its scene from a scene update
    execute_factor: float = 1.5  # x trajectory duration (an arm in real time) ...
    execute_margin_s: float = 15.0  # ... plus this
    # after a query fails in transport (nothing answered: most often a service going away), wait this
    # long before the machine hears of it, so that the service's liveliness token, which goes at the
    # same moment, reaches it first: it then waits for the service instead of spending its retries
    transport_settle_s: float = 0.5


@dataclass(frozen=True)
class RunnerConfig:
    fsm: fsm.FsmConfig = field(default_factory=fsm.FsmConfig)
    timeouts: Timeouts = field(default_factory=Timeouts)
    required: tuple[str, ...] = REQUIRED_SERVICES
    wait_services_s: float = 120.0
    records_path: str | None = None
    scene_id: str = ""
    judge: bool = False  # sim only: ask the twin's ground truth (judge data, never used to decide)
    home_rad: tuple[float, ...] | None = None  # None: the joints the arm is at when the run starts
    view_offsets_rad: tuple[tuple[float, ...], ...] = ((0.0,) * 6,)  # observation poses = home + offset
    speed_scale: float = 0.8
    planner: str = "RRTConnect"
    plan_timeout_s: float = 2.0  # the planner's own budget per request
    # a failed plan home is retried with this budget times 2 per earlier failure, at most 4x: the arm
    # can end a failed try deep in the canopy, where RRT-Connect needs longer than 2 s to get out
    home_retry_budget_max_factor: float = 4.0
    heartbeat_period_s: float = 0.1
    heartbeat_timeout_s: float = 2.0
    autostart: bool = True
    run_id: str = ""  # names this harvest run on every scene update (the planner's map is per run); "" = new one

    def __post_init__(self) -> None:
        # heartbeats may be dropped on a congested link (a stream); the arm stops after
        # heartbeat_timeout_s without one, so that must span several periods
        if not self.heartbeat_period_s > 0:
            raise ValueError(f"heartbeat_period_s: expected > 0 s, got {self.heartbeat_period_s!r}")
        if not self.heartbeat_timeout_s >= MIN_HEARTBEATS_PER_TIMEOUT * self.heartbeat_period_s - 1e-9:
            raise ValueError(f"heartbeat_timeout_s: expected at least {MIN_HEARTBEATS_PER_TIMEOUT} heartbeat periods "
                             f"({MIN_HEARTBEATS_PER_TIMEOUT * self.heartbeat_period_s:g} s), got "
                             f"{self.heartbeat_timeout_s!r}: one dropped heartbeat would stop the arm")


@dataclass
class RunStats:
    """Totals of a whole run, tries or not (home moves and recoveries included)."""

    robot_s: float = 0.0  # executions and gripper motions (simulated robot time in sim)
    planning_s: float = 0.0  # wall time of plan queries
    execute_wall_s: float = 0.0  # wall time of execute queries (in sim: the twin simulating and judging)
    scene_updates: list[tuple[float, int]] = field(default_factory=list)  # (update_ms, n_apples)
    wall_s: float = 0.0  # from start to the terminal state

    def as_dict(self) -> dict:
        return {"robot_s": self.robot_s, "planning_s": self.planning_s, "execute_wall_s": self.execute_wall_s,
                "wall_s": self.wall_s,
                "scene_updates": [{"update_ms": u, "n_apples": n} for u, n in self.scene_updates]}


def _now_ns() -> int:
    return time.time_ns()


class Runner:
    """Executes the state machine's commands against the services of one robot."""

    def __init__(self, session: zenoh.Session, ks: KeySpace, cfg: RunnerConfig | None = None, *,
                 on_transition: Callable[[FsmState], None] | None = None,
                 on_attempt: Callable[[HarvestAttempt], None] | None = None) -> None:
        self.session, self.ks = session, ks
        self.cfg = cfg or RunnerConfig()
        if len(self.cfg.view_offsets_rad) != self.cfg.fsm.n_views:
            raise ValueError(f"{len(self.cfg.view_offsets_rad)} view offsets for n_views = {self.cfg.fsm.n_views}")
        if any(len(v) != 6 for v in self.cfg.view_offsets_rad):
            raise ValueError("every view offset needs 6 joint values")
        self.machine = fsm.Machine(config=self.cfg.fsm)
        self.on_transition = on_transition
        self.on_attempt = on_attempt
        self.attempts: list[HarvestAttempt] = []
        self.events: queue.Queue[fsm.Event] = queue.Queue()
        self._work: queue.Queue[fsm.Command | None] = queue.Queue()
        self._plans: dict[str, list[JointTrajectory]] = {}
        self._joints: np.ndarray | None = None
        self._home: np.ndarray | None = None if self.cfg.home_rad is None else np.asarray(self.cfg.home_rad, float)
        self._contacts: list[Contact] = []
        self._truth_at_scene: SimGroundTruth | None = None
        self._held_radius_m = 0.0
        # the apple of the last try since the scene update: the planner leaves it (and the apples touching it)
        # out of the obstacles for the moves after the try, as it did for the try (it is held, placed or dropped)
        self._tried_apple_id: int | None = None
        self._hb_rid: str | None = None
        self._hb_lock = threading.Lock()
        self._closing = threading.Event()
        self._entities: list = []
        self._threads: list[threading.Thread] = []
        self._stoppers: list[threading.Thread] = []  # arm stop requests in flight (one thread each)
        self._log: AttemptLog | None = None
        self._last_key: tuple[str, str] = ("", "")
        self._t0 = time.monotonic()
        self.stats = RunStats()
        self.run_id = self.cfg.run_id or f"{ks.robot_id}-{uuid.uuid4().hex[:12]}"

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        s, ks = self.session, self.ks
        self._state_pub = LatchedPublisher(s, ks.orchestrator_state, FsmState)
        self._event_pub = TypedPublisher(s, ks.orchestrator_event, FsmEvent)
        self._attempt_pub = TypedPublisher(s, ks.orchestrator_attempt, HarvestAttempt)
        self._hb_pub = TypedPublisher(s, ks.arm_heartbeat, Heartbeat)
        self._joint_sub = Latest(s, ks.arm_joint_state, JointState)
        self._planner_scene = Latest(s, ks.planner_scene, PlanningSceneSummary)
        self._watcher = LivenessWatcher(s, ks, self._on_liveliness)
        self._entities = [self._state_pub, self._event_pub, self._attempt_pub, self._hb_pub, self._joint_sub,
                          self._planner_scene, self._watcher,
                          serve(s, ks.orchestrator_command, OrchestratorCommand, self._on_command)]
        if self.cfg.records_path:
            self._log = AttemptLog(self.cfg.records_path)
        for target, name in ((self._worker, "fsm-worker"), (self._heartbeats, "fsm-heartbeat")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        self._entities.append(declare_token(s, ks.health("orchestrator")))
        self._publish_state(force=True)

    def close(self) -> None:
        """Stop the worker and the heartbeats, let arm stop requests in flight get their reply (up to
        ``timeouts.stop_s``), and undeclare everything. The session stays open (the caller's)."""
        self._closing.set()
        self._work.put(None)
        for th in self._threads:
            th.join(2.0)
        for th in list(self._stoppers):
            th.join(self.cfg.timeouts.stop_s + 0.5)
        for ent in reversed(self._entities):
            ent.undeclare()
        self._entities = []
        if self._log is not None:
            self._log.close()

    def join_threads(self, timeout_s: float) -> list[str]:
        """Wait up to ``timeout_s`` in all for the runner's threads to end; the names of those still running.

        Call it after closing the session: that ends the queries still waiting for a reply at once, and a
        thread must not be inside zenoh when the interpreter shuts down (CPython then ends it in the middle
        of zenoh's native code, which aborts the process: "FATAL: exception not rethrown")."""
        deadline = time.monotonic() + timeout_s
        for th in [*self._threads, *self._stoppers]:
            th.join(max(0.0, deadline - time.monotonic()))
        return [th.name for th in [*self._threads, *self._stoppers] if th.is_alive()]

    # ---------------------------------------------------------------- event sources
    def _on_liveliness(self, service: str, up: bool) -> None:
        if service not in self.cfg.required:
            return
        watcher = getattr(self, "_watcher", None)
        if watcher is None:  # called back while the watcher is being built: run() waits for the services
            return
        t = time.monotonic()
        if not up:
            log.warning("service %s is gone", service)
            self.events.put(fsm.ServiceLost(service=service, t_s=t))
        elif all(watcher.is_alive(r) for r in self.cfg.required):
            self.events.put(fsm.ServicesReady(t_s=t))

    def _on_command(self, cmd: OrchestratorCommand) -> OrchestratorReply:
        t = time.monotonic()
        ev = {"start": fsm.Start, "pause": fsm.Pause, "resume": fsm.Resume}.get(cmd.command)
        self.events.put(ev(t_s=t) if ev is not None else fsm.Stop(reason="stop command", t_s=t))
        return OrchestratorReply(True, f"{cmd.command} queued", self.machine.phase.value)

    def missing_services(self) -> list[str]:
        return sorted(set(self.cfg.required) - set(self._watcher.alive()))

    # ---------------------------------------------------------------- the loop
    def run(self, stop: threading.Event | None = None) -> fsm.Machine:
        """Wait for the services, start (if ``autostart``) and run until a terminal state."""
        stop = stop or threading.Event()
        deadline = time.monotonic() + self.cfg.wait_services_s
        while True:
            try:
                self._watcher.wait_for(self.cfg.required, 1.0)
                break
            except ServicesMissing as exc:
                detail = f"waiting for services: {', '.join(exc.missing)}"
                log.info(detail)
                self._publish_state(force=True, detail=detail)
                if time.monotonic() > deadline or stop.is_set():
                    self.machine = replace(self.machine, phase=fsm.Phase.FAILED,
                                               detail=f"services missing after {self.cfg.wait_services_s:.0f} s: "
                                               f"{', '.join(exc.missing)}")
                    self._publish_state(force=True)
                    return self.machine
        self._t0 = time.monotonic()
        if self.cfg.autostart:
            self.events.put(fsm.Start(t_s=time.monotonic()))
        stop_sent = False
        while self.machine.phase not in fsm.TERMINAL:
            if stop.is_set() and not stop_sent:
                self.events.put(fsm.Stop(reason="orchestrator interrupted", t_s=time.monotonic()))
                stop_sent = True
            try:
                ev = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            self._event_pub.put(FsmEvent(_now_ns(), ev.name, getattr(ev, "message", "") or "", "orchestrator"))
            self.machine, cmds = fsm.step(self.machine, ev)
            for c in cmds:  # records first: they close the try that this transition ended
                if isinstance(c, fsm.RecordAttempt):
                    self._dispatch(c)
            self._publish_state(event=ev.name)
            for c in cmds:
                if not isinstance(c, fsm.RecordAttempt):
                    self._dispatch(c)
        self.stats.wall_s = time.monotonic() - self._t0
        return self.machine

    def _publish_state(self, *, force: bool = False, event: str = "", detail: str | None = None) -> None:
        m = self.machine
        key = (m.phase.value, m.sub)
        if key == self._last_key and not force:
            return
        prev = self._last_key[0]
        self._last_key = key
        msg = FsmState(stamp_ns=_now_ns(), state=m.phase.value, previous=prev, event=event,
                       apple_id=None if m.current is None else m.current.apple_id,
                       detail=detail if detail is not None else (m.sub if m.phase not in fsm.TERMINAL and m.sub else m.detail),
                       attempts=m.attempts, placed=m.placed)
        self._state_pub.put(msg)
        if self.on_transition is not None:
            self.on_transition(msg)

    def _dispatch(self, c: fsm.Command) -> None:
        if isinstance(c, fsm.RecordAttempt):
            self._record(c)
        elif isinstance(c, fsm.StopArm):
            th = threading.Thread(target=self._stop_arm, args=(c.reason,), name="fsm-stop-arm", daemon=True)
            self._stoppers = [t for t in self._stoppers if t.is_alive()] + [th]
            th.start()
        else:
            self._work.put(c)

    # ---------------------------------------------------------------- commands
    def _worker(self) -> None:
        while True:
            c = self._work.get()
            if c is None or self._closing.is_set():
                return
            try:
                ev = self._run(c)
            except (TransportError, MessageError) as exc:
                ev = self._failed(c, str(exc))
                if isinstance(exc, TransportError):
                    self._closing.wait(self.cfg.timeouts.transport_settle_s)
            self.events.put(ev)

    def _failed(self, c: fsm.Command, message: str) -> fsm.Event:
        t = time.monotonic()
        cid = c.cid  # type: ignore[attr-defined]
        if isinstance(c, fsm.OpenGripper | fsm.CloseGripper):
            return fsm.GripperDone(cid=cid, ok=False, message=message, t_s=t)
        if isinstance(c, fsm.PlanHome | fsm.PlanApple | fsm.PlanBox):
            return fsm.PlanDone(cid=cid, ok=False, error="unavailable", message=message, t_s=t)
        if isinstance(c, fsm.Execute):
            return fsm.ExecuteDone(cid=cid, ok=False, status="timeout", message=message, t_s=t)
        if isinstance(c, fsm.UpdateScene):
            return fsm.SceneUpdated(cid=cid, ok=False, message=message, t_s=t)
        return fsm.AppleReceived(cid=cid, ok=False, message=message, t_s=t)

    def _rid(self, c: fsm.Command, suffix: str = "") -> str:
        return f"{self.ks.robot_id}-{c.cid}{suffix}"  # type: ignore[attr-defined]

    def _current_joints(self) -> np.ndarray:
        if self._joints is not None:
            return self._joints
        js = self._joint_sub.get() or self._joint_sub.wait(10.0)
        return np.asarray(js.position_rad, float)

    def _run(self, c: fsm.Command) -> fsm.Event:
        to = self.cfg.timeouts
        if isinstance(c, fsm.OpenGripper | fsm.CloseGripper):
            opening = isinstance(c, fsm.OpenGripper)
            cmd = GripperCommand(self._rid(c), "open" if opening else "close",
                                 width_m=None if opening else c.width_m)  # type: ignore[union-attr]
            rep = query(self.session, self.ks.arm_gripper, cmd, GripperReply, to.gripper_s)
            detected = bool(rep.state and rep.state.object_detected)
            self.stats.robot_s += rep.duration_s
            return fsm.GripperDone(cid=c.cid, ok=rep.success, object_detected=detected, duration_s=rep.duration_s,
                                   message=rep.message, t_s=time.monotonic())
        if isinstance(c, fsm.PlanHome):
            start = self._current_joints()
            if self._home is None:  # the start pose is where the arm is when the first HOME runs
                self._home = start.copy()
            goal = self.view_joints(c.view)
            if float(np.max(np.abs(start - goal))) < 1e-3:
                self._plans["home"] = []
                return fsm.PlanDone(cid=c.cid, ok=True, message="already there", t_s=time.monotonic())
            # after a try the arm may end next to its apple's neighbours (soft for that try) with nothing
            # held: name the apple, with a held sphere of 1 mm (0 would mean "the apple's radius")
            after_try = {} if self._tried_apple_id is None else {
                "apple_id": self._tried_apple_id, "options": {"held_apple_radius_m": NO_HELD_APPLE_RADIUS_M}}
            budget_s = self.cfg.plan_timeout_s * min(2.0 ** c.retry, self.cfg.home_retry_budget_max_factor)
            return self._plan(c, "home", PlanRequest(self._rid(c), start, target_kind="joints", joints_rad=goal,
                                                     planner=self.cfg.planner, timeout_s=budget_s,
                                                     speed_scale=self.cfg.speed_scale, **after_try))
        if isinstance(c, fsm.PlanApple):
            self._held_radius_m = c.apple.radius_m
            self._tried_apple_id = c.apple.apple_id
            return self._plan(c, "apple", PlanRequest(self._rid(c), self._current_joints(), target_kind="apple",
                                                      apple_id=c.apple.apple_id, planner=self.cfg.planner,
                                                      timeout_s=self.cfg.plan_timeout_s,
                                                      speed_scale=self.cfg.speed_scale))
        if isinstance(c, fsm.PlanBox):
            # apple_id names the held apple: the planner leaves its sphere (still in the scene, where it
            # hung) out, else the held apple and the fingers "collide" with the apple they hold
            return self._plan(c, "box", PlanRequest(self._rid(c), self._current_joints(), target_kind="box",
                                                    apple_id=self._tried_apple_id,
                                                    planner=self.cfg.planner, timeout_s=self.cfg.plan_timeout_s,
                                                    speed_scale=self.cfg.speed_scale,
                                                    options={"held_apple_radius_m": self._held_radius_m}))
        if isinstance(c, fsm.Execute):
            return self._execute(c)
        if isinstance(c, fsm.UpdateScene):
            t0 = time.perf_counter()
            rep = query(self.session, self.ks.perception_update_scene,
                        SceneUpdateRequest(self._rid(c), run_id=self.run_id), SceneUpdateSummary, to.scene_s)
            wall_ms = (time.perf_counter() - t0) * 1e3
            timings = rep.timings_ms or {}
            update_ms = timings.get("total_excl_capture", timings.get("total", wall_ms))
            self._joints = None  # re-read after anything that may have moved
            self._tried_apple_id = None  # apple ids are per scene update
            if rep.success and "planner" in self.cfg.required and not self._planner_has(rep.stamp_ns):
                return fsm.SceneUpdated(cid=c.cid, ok=False, t_s=time.monotonic(),
                                        message=f"the planner published no scene of this update within "
                                        f"{to.planner_scene_s:.0f} s")
            if rep.success:
                self.stats.scene_updates.append((float(update_ms), int(rep.n_apples)))
            if self.cfg.judge and rep.success:
                self._truth_at_scene = self._truth()
            return fsm.SceneUpdated(cid=c.cid, ok=rep.success, n_apples=rep.n_apples, update_ms=float(update_ms),
                                    message=rep.message, t_s=time.monotonic())
        if isinstance(c, fsm.GetApplePose):
            rep = query(self.session, self.ks.perception_apple_pose, ApplePoseRequest(self._rid(c)), ApplePoseReply,
                        to.apple_pose_s)
            apple = None
            if rep.success and rep.apple is not None:
                d = rep.apple
                cx, cy, cz = (float(x) for x in d.centre_world_m)
                apple = fsm.Apple(d.apple_id, (cx, cy, cz), float(d.radius_m),
                                  float(d.distance_to_camera_m), float(d.confidence))
            return fsm.AppleReceived(cid=c.cid, ok=True, apple=apple, remaining=rep.remaining if apple else 0,
                                     message=rep.message, t_s=time.monotonic())
        raise TypeError(f"the runner cannot execute {c!r}")

    def _planner_has(self, stamp_ns: int) -> bool:
        """Wait until the planner's scene is built from the update stamped ``stamp_ns`` (it rebuilds
        asynchronously from perception's clouds, so a plan right after the update could use the old one)."""
        deadline = time.monotonic() + self.cfg.timeouts.planner_scene_s
        while True:
            n = self._planner_scene.count
            latest = self._planner_scene.get()
            if latest is not None and latest.stamp_ns >= stamp_ns:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                self._planner_scene.wait(left, newer_than=n)
            except TransportError:
                return False

    def view_joints(self, view: int) -> np.ndarray:
        """Joints of observation pose ``view``: the start pose plus its offset, within the joint limits."""
        assert self._home is not None
        q = self._home + np.asarray(self.cfg.view_offsets_rad[view], float)
        return np.clip(q, rd.lower_limits_rad() + 0.05, rd.upper_limits_rad() - 0.05)

    def _plan(self, c: fsm.Command, name: str, req: PlanRequest) -> fsm.Event:
        t0 = time.perf_counter()
        rep = query(self.session, self.ks.planner_plan, req, PlanReply, self.cfg.timeouts.plan_s)
        wall = time.perf_counter() - t0
        self.stats.planning_s += wall
        if rep.success:
            self._plans[name] = list(rep.segments or [])
        else:
            self._plans.pop(name, None)
        return fsm.PlanDone(cid=c.cid, ok=rep.success, error=rep.error.value if not rep.success else "",  # type: ignore[attr-defined]
                            message=rep.message, plan_time_s=wall, t_s=time.monotonic())

    def _execute(self, c: fsm.Execute) -> fsm.Event:
        segs = self._plans.get(c.plan, [])
        if c.part == "after_grasp":
            segs = [s for s in segs if s.label.startswith("retreat")]
        elif c.part == "before_grasp":
            segs = [s for s in segs if not s.label.startswith("retreat")]
        total, hard, soft = 0.0, 0, 0
        for i, seg in enumerate(segs):
            rid = self._rid(c, f".{i}")
            with self._hb_lock:
                self._hb_rid = rid
            try:
                timeout = seg.duration_s * self.cfg.timeouts.execute_factor + self.cfg.timeouts.execute_margin_s
                t0 = time.perf_counter()
                rep = query(self.session, self.ks.arm_execute,
                            ExecuteRequest(rid, seg, heartbeat_timeout_s=self.cfg.heartbeat_timeout_s),
                            ExecuteReply, timeout)
                self.stats.execute_wall_s += time.perf_counter() - t0
            finally:
                with self._hb_lock:
                    self._hb_rid = None
            total += rep.duration_s
            self.stats.robot_s += rep.duration_s
            contacts = [replace(k, segment=seg.label) for k in rep.contacts or []]
            self._contacts.extend(contacts)
            hard += sum(1 for k in contacts if k.hard)
            soft += sum(1 for k in contacts if not k.hard)
            if rep.final_state is not None:
                self._joints = np.asarray(rep.final_state.position_rad, float)
            if rep.status != ExecuteStatus.SUCCEEDED:
                self._joints = None
                return fsm.ExecuteDone(cid=c.cid, ok=False, status=rep.status.value, duration_s=total,
                                       hard_contacts=hard, soft_contacts=soft,
                                       message=f"{seg.label}: {rep.message}", t_s=time.monotonic())
        return fsm.ExecuteDone(cid=c.cid, ok=True, status="succeeded", duration_s=total, hard_contacts=hard,
                               soft_contacts=soft, t_s=time.monotonic())

    def _heartbeats(self) -> None:
        while not self._closing.wait(self.cfg.heartbeat_period_s):
            with self._hb_lock:
                rid = self._hb_rid
            if rid is not None:
                self._hb_pub.put(Heartbeat("orchestrator", _now_ns(), rid))

    def _stop_arm(self, reason: str) -> None:
        try:
            query(self.session, self.ks.arm_stop, StopRequest(reason), StopReply, self.cfg.timeouts.stop_s)
        except TransportError as exc:
            log.warning("arm stop failed: %s", exc)
        self._joints = None

    def _truth(self) -> SimGroundTruth | None:
        try:
            return query(self.session, self.ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth,
                         self.cfg.timeouts.truth_s)
        except TransportError as exc:
            log.warning("no ground truth from the twin: %s", exc)
            return None

    def _record(self, rec: fsm.RecordAttempt) -> None:
        now = self._truth() if self.cfg.judge else None
        scene_id = self.cfg.scene_id or (now.scene_id if now is not None else "")
        attempt = build_attempt(rec, scene_id=scene_id, contacts=self._contacts,
                                judgement=judge(rec, self._truth_at_scene, now) if self.cfg.judge else None)
        self._contacts = []
        self.attempts.append(attempt)
        self._attempt_pub.put(attempt)
        if self._log is not None:
            self._log.write(attempt)
        if self.on_attempt is not None:
            self.on_attempt(attempt)
