"""The harvest state machine as a pure transition function: ``step(machine, event) -> (machine, commands)``.

Nothing here touches zenoh, clocks or files. Every event carries the time it was observed
(``t_s``, any monotonic clock), so stage timings are computed from events and tests drive the
machine with a fake clock. The zenoh shell (``runner.py``) turns each :class:`Command` into a
query and feeds the result back as an :class:`Event`.

States: the thesis's seven (SETUP, HOME, INIT, GET_APPLE_POSE, PLAN_AND_EXECUTE, GRASP, PLACE),
the failure states RECOVER (open the gripper, get out, go home), WAIT_SERVICES (a required
service vanished: nothing moves until it is back, then everything is re-perceived; a service that
GRASP and PLACE do not need, lost once the gripper closes on the apple, is waited for once that try
ends, so the apple is placed rather than dropped) and FAILED
(a step failed more than ``max_step_retries`` times), and IDLE, PAUSED, DONE and STOPPED.

Every command that expects an answer carries a command id ``cid``; a result event is accepted
only when its ``cid`` is the one the machine waits for, so a late reply (after a timeout, a
lost service or a stop) can never drive the machine.

Attempts: one try of one apple runs from its selection in GET_APPLE_POSE until it is placed or
fails. Each try ends in one :class:`RecordAttempt` command. A failed apple stays eligible until
it has failed ``max_failures_per_apple`` times; that last try is recorded with outcome
``skipped`` and the apple is never tried again. A permanent planner refusal (see
:func:`plan_refusal_is_permanent`: no IK / out of reach, goal in collision, a start collision with
no apple in it) skips the apple at once, in one record, when ``skip_permanent_refusals`` is set;
transient failures (timeout, no path, validation, an unreachable planner) keep the bounded retry. Apple ids are not stable across scene updates
(a model numbers instances per frame), so failures and skips are remembered by position.

Views: with ``n_views > 1`` the machine moves on to the next observation pose (HOME with
``PlanHome.view``) when a fresh scene update from the current one leaves nothing to pick, and is
DONE when that happens at the last view. With ``survey`` the machine first looks from every view
(a scene update at each, nothing picked) and then goes back to view 0 and harvests as above: a
planner that fuses the updates of a run (``--scene-memory accumulate``) then plans even the first
picks in the map of all views.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Any

# --------------------------------------------------------------------------- states


class Phase(enum.Enum):
    IDLE = "IDLE"
    SETUP = "SETUP"
    HOME = "HOME"
    INIT = "INIT"
    GET_APPLE_POSE = "GET_APPLE_POSE"
    PLAN_AND_EXECUTE = "PLAN_AND_EXECUTE"
    GRASP = "GRASP"
    PLACE = "PLACE"
    RECOVER = "RECOVER"
    WAIT_SERVICES = "WAIT_SERVICES"
    PAUSED = "PAUSED"
    DONE = "DONE"
    FAILED = "FAILED"
    STOPPED = "STOPPED"


TERMINAL: frozenset[Phase] = frozenset({Phase.DONE, Phase.FAILED, Phase.STOPPED})
# From the gripper's close on, the apple is (being) held: GRASP (close, the planned retreat) and PLACE
# (a plan to the fixed box, the arm, the gripper) need only the planner and the arm. Losing any other
# service (perception) there does not stop the try, which would drop the apple: it is waited for once
# the try ends.
IN_HAND_PHASES: frozenset[Phase] = frozenset({Phase.GRASP, Phase.PLACE})
IN_HAND_NEEDS: frozenset[str] = frozenset({"planner", "arm"})
THESIS_STATES: tuple[Phase, ...] = (Phase.SETUP, Phase.HOME, Phase.INIT, Phase.GET_APPLE_POSE,
                                    Phase.PLAN_AND_EXECUTE, Phase.GRASP, Phase.PLACE)
PERCEIVE_POLICIES = ("batch", "every_pick")
ORDER_POLICIES = ("nearest", "listed", "reachability")


@dataclass(frozen=True)
class FsmConfig:
    """Policies and bounds. ``perceive``: ``batch`` picks every queued apple per scene update (the
    thesis), ``every_pick`` re-perceives after each try. ``order``: ``nearest`` (to the camera at
    capture), ``listed`` (perception's order) or ``reachability`` (see :func:`reachability_score`)."""

    perceive: str = "batch"
    order: str = "nearest"
    max_failures_per_apple: int = 2
    skip_permanent_refusals: bool = True  # a permanent planner refusal skips the apple at its first try
    max_step_retries: int = 2  # a non-apple step (scene update, gripper, home) is retried this often
    max_scene_updates: int = 60
    n_views: int = 1  # observation poses: view 0 is the start pose; the runner knows their joints
    survey: bool = False  # look from every view before the first pick (for a planner that fuses views)
    match_tolerance_m: float = 0.03  # a detection within this of a remembered apple is that apple
    grasp_squeeze_m: float = 0.02  # close to (estimated diameter - squeeze): the twin grasps when below the true one
    base_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # base_link origin in world
    sweet_reach_m: float = 0.45  # reachability score peaks at this distance from the shoulder

    def __post_init__(self) -> None:
        if self.perceive not in PERCEIVE_POLICIES:
            raise ValueError(f"perceive policy must be one of {PERCEIVE_POLICIES}, got {self.perceive!r}")
        if self.order not in ORDER_POLICIES:
            raise ValueError(f"order policy must be one of {ORDER_POLICIES}, got {self.order!r}")
        for name in ("max_failures_per_apple", "max_scene_updates", "n_views"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_step_retries < 0:
            raise ValueError(f"max_step_retries must be >= 0, got {self.max_step_retries}")
        if self.survey and self.n_views > 1 and self.max_scene_updates <= self.n_views:
            raise ValueError(f"max_scene_updates must be greater than n_views with survey on (the survey alone takes "
                             f"one scene update per view, so nothing would be picked): got {self.max_scene_updates} "
                             f"scene updates for {self.n_views} views")
        if not self.match_tolerance_m > 0:
            raise ValueError("match_tolerance_m must be positive")


@dataclass(frozen=True)
class Apple:
    """One detection, as the machine needs it (a copy of AppleDetection's scalars)."""

    apple_id: int
    centre_world_m: tuple[float, float, float]
    radius_m: float
    distance_to_camera_m: float = 0.0
    confidence: float = 1.0


@dataclass(frozen=True)
class Draft:
    """The try in progress: what the attempt record will say."""

    attempt_id: int
    apple: Apple
    t_start_s: float
    retries: int  # earlier failed tries of this apple
    stage: str = "GET_APPLE_POSE"
    t_stage_s: float = 0.0
    wall_s: tuple[tuple[str, float], ...] = ()
    robot_s: tuple[tuple[str, float], ...] = ()
    plan_time_s: float = 0.0
    grasp_success: bool = False
    hard_contacts: int = 0
    soft_contacts: int = 0


@dataclass(frozen=True)
class Machine:
    phase: Phase = Phase.IDLE
    sub: str = ""  # the step within the phase
    config: FsmConfig = field(default_factory=FsmConfig)
    pending: int = 0  # cid of the command whose result is awaited (0: none)
    next_cid: int = 1
    queue: tuple[Apple, ...] = ()
    current: Apple | None = None
    draft: Draft | None = None
    failures: tuple[tuple[tuple[float, float, float], int], ...] = ()  # (centre, count)
    skipped: tuple[tuple[float, float, float], ...] = ()
    attempts: int = 0
    placed: int = 0
    scene_updates: int = 0
    step_retries: int = 0
    resume: Phase = Phase.HOME  # where PAUSED / WAIT_SERVICES go back to
    pause_requested: bool = False
    detail: str = ""
    scene_update_ms: float = 0.0
    fresh_scene: bool = False  # no try was selected since the last scene update
    t_fetch_s: float = 0.0  # when GET_APPLE_POSE started fetching
    recover_retreat: bool = False
    deferred_loss: str = ""  # a service lost in GRASP/PLACE that they do not need: waited for once the try ends
    view: int = 0  # the observation pose HOME goes to
    surveyed: bool = False  # the survey of every view is done (or not asked for)


# --------------------------------------------------------------------------- events


@dataclass(frozen=True, kw_only=True)
class Event:
    t_s: float = 0.0

    @property
    def name(self) -> str:
        return type(self).__name__


@dataclass(frozen=True, kw_only=True)
class Result(Event):
    """The answer to a command; ``cid`` names the command."""

    cid: int
    ok: bool
    message: str = ""


@dataclass(frozen=True, kw_only=True)
class Start(Event):
    pass


@dataclass(frozen=True, kw_only=True)
class Pause(Event):
    pass


@dataclass(frozen=True, kw_only=True)
class Resume(Event):
    pass


@dataclass(frozen=True, kw_only=True)
class Stop(Event):
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class ServiceLost(Event):
    service: str


@dataclass(frozen=True, kw_only=True)
class ServicesReady(Event):
    pass


@dataclass(frozen=True, kw_only=True)
class GripperDone(Result):
    object_detected: bool = False
    duration_s: float = 0.0  # robot time


@dataclass(frozen=True, kw_only=True)
class PlanDone(Result):
    error: str = ""
    plan_time_s: float = 0.0  # planner compute time


@dataclass(frozen=True, kw_only=True)
class ExecuteDone(Result):
    status: str = "succeeded"  # succeeded | aborted | refused | timeout
    duration_s: float = 0.0  # robot time
    hard_contacts: int = 0
    soft_contacts: int = 0


@dataclass(frozen=True, kw_only=True)
class SceneUpdated(Result):
    n_apples: int = 0
    update_ms: float = 0.0


@dataclass(frozen=True, kw_only=True)
class AppleReceived(Result):
    apple: Apple | None = None
    remaining: int = 0


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Command:
    @property
    def name(self) -> str:
        return type(self).__name__


@dataclass(frozen=True)
class OpenGripper(Command):
    cid: int


@dataclass(frozen=True)
class CloseGripper(Command):
    cid: int
    width_m: float


@dataclass(frozen=True)
class PlanHome(Command):
    """Plan to observation pose ``view`` (0: the start pose). ``retry``: how many times this plan has
    failed just before (the runner gives each retry a larger planning budget)."""

    cid: int
    view: int = 0
    retry: int = 0


@dataclass(frozen=True)
class PlanApple(Command):
    cid: int
    apple: Apple


@dataclass(frozen=True)
class PlanBox(Command):
    cid: int


@dataclass(frozen=True)
class Execute(Command):
    """Execute segments of the last plan named ``plan`` (home | apple | box); ``part`` is
    ``all``, ``before_grasp`` (everything but the retreat) or ``after_grasp`` (the retreat)."""

    cid: int
    plan: str
    part: str = "all"


@dataclass(frozen=True)
class UpdateScene(Command):
    cid: int


@dataclass(frozen=True)
class GetApplePose(Command):
    cid: int


@dataclass(frozen=True)
class StopArm(Command):
    reason: str


@dataclass(frozen=True)
class RecordAttempt(Command):
    attempt_id: int
    apple: Apple
    outcome: str  # placed | plan_failed | aborted | grasp_failed | place_failed | skipped
    retries: int
    wall_s: tuple[tuple[str, float], ...]
    robot_s: tuple[tuple[str, float], ...]
    plan_time_s: float
    grasp_success: bool
    placed: bool
    hard_contacts: int
    soft_contacts: int
    scene_update_ms: float
    message: str = ""

    @property
    def robot_time_s(self) -> float:
        return sum(v for _, v in self.robot_s)

    @property
    def wall_time_s(self) -> float:
        return sum(v for _, v in self.wall_s)

    @property
    def motion_time_s(self) -> float:
        """The thesis's motion time: planning, execution to the apple, the grasp, planning and
        execution to the box. Planning is compute time, the rest robot time."""
        return self.plan_time_s + self.robot_time_s


# --------------------------------------------------------------------------- pure helpers


def _dist(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    return math.dist(a, b)


def reachability_score(apple: Apple, config: FsmConfig) -> float:
    """Higher is easier: confidence times closeness of the apple's distance from the shoulder
    (base + 0.24 m up) to ``sweet_reach_m`` (mid-workspace, where the Gen3 Lite has the most
    orientations available); zero beyond the arm's reach (0.762 m)."""
    bx, by, bz = config.base_position_m
    shoulder = (bx, by, bz + 0.24325)
    d = _dist(apple.centre_world_m, shoulder)
    if d > 0.762:
        return 0.0
    closeness = max(0.0, 1.0 - abs(d - config.sweet_reach_m) / 0.762)
    return apple.confidence * closeness


def order_apples(apples: tuple[Apple, ...], config: FsmConfig) -> tuple[Apple, ...]:
    """The queue in picking order under ``config.order`` (stable for ties)."""
    if config.order == "listed":
        return apples
    if config.order == "nearest":
        return tuple(sorted(apples, key=lambda a: a.distance_to_camera_m))
    return tuple(sorted(apples, key=lambda a: -reachability_score(a, config)))


def failure_count(m: Machine, apple: Apple) -> int:
    for centre, n in m.failures:
        if _dist(centre, apple.centre_world_m) <= m.config.match_tolerance_m:
            return n
    return 0


def is_skipped(m: Machine, apple: Apple) -> bool:
    return any(_dist(c, apple.centre_world_m) <= m.config.match_tolerance_m for c in m.skipped)


PERMANENT_PLAN_ERRORS: frozenset[str] = frozenset({"no_ik", "goal_in_collision"})


def plan_refusal_is_permanent(error: str, message: str = "") -> bool:
    """True when the planner's refusal of an apple would repeat on every try from this scene: no IK
    (out of reach, no pre-grasp), the goal in collision, or a start in collision that names no apple
    (the arm against a branch, the platform or its joint limits; a start touching an apple sphere
    changes as apples are picked and re-estimated). Timeouts, ``no_path``, ``validation_failed``,
    ``invalid_request`` (e.g. a scene that has just changed) and an unreachable or busy planner
    (``unavailable``) are transient."""
    if error in PERMANENT_PLAN_ERRORS:
        return True
    return error == "start_in_collision" and "apple" not in message


def grasp_width_m(apple: Apple, config: FsmConfig) -> float:
    return max(0.0, 2.0 * apple.radius_m - config.grasp_squeeze_m)


# --------------------------------------------------------------------------- transitions

Step = tuple[Machine, list[Command]]


def _issue(m: Machine, phase: Phase, sub: str, make) -> Step:
    """Go to ``phase``/``sub`` and issue the one command built by ``make(cid)``."""
    cid = m.next_cid
    return replace(m, phase=phase, sub=sub, pending=cid, next_cid=cid + 1), [make(cid)]


def _halt(m: Machine, phase: Phase, detail: str) -> Machine:
    return replace(m, phase=phase, sub="", pending=0, detail=detail)


def _stage(m: Machine, stage: str, t_s: float) -> Machine:
    """Close the draft's current stage (wall time) and open ``stage``."""
    d = m.draft
    if d is None or d.stage == stage:
        return m
    wall = (*d.wall_s, (d.stage, max(0.0, t_s - d.t_stage_s)))
    return replace(m, draft=replace(d, stage=stage, t_stage_s=t_s, wall_s=wall))


def _add(m: Machine, **changes: Any) -> Machine:
    d = m.draft
    return m if d is None else replace(m, draft=replace(d, **changes))


def _add_robot(m: Machine, seconds: float) -> Machine:
    d = m.draft
    if d is None:
        return m
    return replace(m, draft=replace(d, robot_s=(*d.robot_s, (d.stage, seconds))))


def enter(m: Machine, phase: Phase, t_s: float = 0.0) -> Step:
    """Enter ``phase`` at its first step, issuing that step's command."""
    if phase != m.phase:
        m = replace(m, step_retries=0)
    if phase == Phase.SETUP:
        return _issue(m, Phase.SETUP, "open", OpenGripper)
    if phase == Phase.HOME:
        view, retry = m.view, m.step_retries
        return _issue(m, Phase.HOME, "plan", lambda c: PlanHome(c, view, retry))
    if phase == Phase.INIT:
        if m.scene_updates >= m.config.max_scene_updates:
            return _halt(m, Phase.DONE, f"stopped after {m.scene_updates} scene updates (max_scene_updates)"), []
        m = replace(m, queue=())
        return _issue(m, Phase.INIT, "update", UpdateScene)
    if phase == Phase.GET_APPLE_POSE:
        m = replace(m, t_fetch_s=t_s, fresh_scene=True)
        return _issue(m, Phase.GET_APPLE_POSE, "fetch", GetApplePose)
    raise ValueError(f"enter() has no first step for {phase}")


def _retry(m: Machine, t_s: float, why: str) -> Step:
    """Re-enter the current phase (a bounded retry of a non-apple step), or FAILED."""
    if m.step_retries >= m.config.max_step_retries:
        return _halt(m, Phase.FAILED, f"{m.phase.value}/{m.sub} failed {m.step_retries + 1} times: {why}"), []
    m = replace(m, step_retries=m.step_retries + 1, detail=f"retry {m.step_retries + 1}: {why}")
    return enter(m, m.phase, t_s)


def _select(m: Machine, t_s: float) -> Step:
    """Pick the next apple from the local queue, or re-perceive, or finish."""
    if m.pause_requested:
        return replace(_halt(m, Phase.PAUSED, "paused between apples"), resume=Phase.GET_APPLE_POSE,
                       pause_requested=False), []
    eligible = tuple(a for a in m.queue if not is_skipped(m, a))
    if not eligible:
        if m.fresh_scene:  # a fresh look from this view found nothing to pick: the next view, or done
            if m.view + 1 < m.config.n_views:
                return enter(replace(m, queue=(), view=m.view + 1, detail=f"view {m.view + 1}"), Phase.HOME, t_s)
            views = f" from all {m.config.n_views} views" if m.config.n_views > 1 else ""
            return replace(_halt(m, Phase.DONE, f"no apple left to pick after a fresh scene update{views}"),
                           queue=(), current=None), []
        return enter(replace(m, queue=()), Phase.HOME, t_s)
    ordered = order_apples(eligible, m.config)
    apple, rest = ordered[0], ordered[1:]
    t0 = m.t_fetch_s if m.fresh_scene else t_s
    draft = Draft(attempt_id=m.attempts + 1, apple=apple, t_start_s=t0, retries=failure_count(m, apple),
                  stage="GET_APPLE_POSE", t_stage_s=t0)
    m = replace(m, queue=rest, current=apple, draft=draft, attempts=m.attempts + 1, fresh_scene=False,
                step_retries=0)
    m = _stage(m, "PLAN_AND_EXECUTE", t_s)
    return _issue(m, Phase.PLAN_AND_EXECUTE, "plan", lambda c: PlanApple(c, apple))


def _record(m: Machine, outcome: str, t_s: float, message: str = "") -> tuple[Machine, RecordAttempt | None]:
    d = m.draft
    if d is None:
        return m, None
    m = _stage(m, "END", t_s)
    d = m.draft
    assert d is not None  # _stage keeps the draft
    rec = RecordAttempt(attempt_id=d.attempt_id, apple=d.apple, outcome=outcome, retries=d.retries,
                        wall_s=d.wall_s, robot_s=d.robot_s, plan_time_s=d.plan_time_s,
                        grasp_success=d.grasp_success, placed=outcome == "placed",
                        hard_contacts=d.hard_contacts, soft_contacts=d.soft_contacts,
                        scene_update_ms=m.scene_update_ms, message=message)
    return replace(m, draft=None, current=None), rec


def _fail_try(m: Machine, outcome: str, t_s: float, message: str, *, recover: bool, retreat: bool = False,
              permanent: bool = False) -> Step:
    """End the try as failed; skip the apple after ``max_failures_per_apple`` failures, or at once
    when the failure is ``permanent``."""
    apple = m.current
    assert apple is not None  # only called during a try
    n = failure_count(m, apple) + 1
    others = tuple((c, k) for c, k in m.failures if _dist(c, apple.centre_world_m) > m.config.match_tolerance_m)
    m = replace(m, failures=(*others, (apple.centre_world_m, n)))
    if permanent:
        m = replace(m, skipped=(*m.skipped, apple.centre_world_m))
        message = f"{outcome}: {message}; skipped at once (permanent planner refusal)"
        outcome = "skipped"
    elif n >= m.config.max_failures_per_apple:
        m = replace(m, skipped=(*m.skipped, apple.centre_world_m))
        message = f"{outcome}: {message}; skipped after {n} failed tries"
        outcome = "skipped"
    m, rec = _record(m, outcome, t_s, message)
    cmds: list[Command] = [rec] if rec else []
    if m.deferred_loss:  # a service lost during the try: wait for it before anything else starts
        return _wait_for_service(m, m.deferred_loss, t_s, tuple(cmds))
    if recover:
        m = replace(m, recover_retreat=retreat, queue=())
        m2, c2 = _issue(replace(m, step_retries=0), Phase.RECOVER, "open", OpenGripper)
        return m2, cmds + c2
    # nothing moved: in batch mode the apple goes to the back of the queue (unless skipped)
    if m.config.perceive == "batch":
        if not is_skipped(m, apple):
            m = replace(m, queue=(*m.queue, apple))
        m2, c2 = _select(m, t_s)
    else:
        m2, c2 = enter(m, Phase.HOME, t_s)
    return m2, cmds + c2


def _global(m: Machine, e: Event) -> Step | None:
    """Events that act the same in every state; None when ``e`` is phase-specific."""
    if isinstance(e, Stop):
        m2, rec = _record(m, "aborted", e.t_s, f"stopped: {e.reason}")
        cmds: list[Command] = [StopArm(e.reason or "stop requested")]
        return _halt(m2, Phase.STOPPED, e.reason or "stop requested"), ([rec, *cmds] if rec else cmds)
    if isinstance(e, ServiceLost):
        if m.phase == Phase.IDLE:
            return replace(m, detail=f"waiting for {e.service}"), []
        if m.phase in IN_HAND_PHASES and e.service not in IN_HAND_NEEDS:
            return replace(m, deferred_loss=e.service), []
        return _wait_for_service(m, e.service, e.t_s)
    if isinstance(e, ServicesReady):
        if m.phase == Phase.WAIT_SERVICES:
            return enter(replace(m, detail="services back"), m.resume, e.t_s)
        return replace(m, deferred_loss=""), []  # a deferred loss that came back before the try ended
    if isinstance(e, Pause):
        if m.phase == Phase.IDLE:
            return m, []
        return replace(m, pause_requested=True), []
    if isinstance(e, Resume):
        if m.phase != Phase.PAUSED:
            return replace(m, pause_requested=False), []
        if m.resume == Phase.GET_APPLE_POSE:
            return _select(replace(m, phase=Phase.GET_APPLE_POSE, sub="select"), e.t_s)
        return enter(m, m.resume, e.t_s)
    if isinstance(e, Start):
        if m.phase == Phase.IDLE:
            return enter(m, Phase.SETUP, e.t_s)
        return m, []
    if isinstance(e, Result) and e.cid != m.pending:
        return m, []  # a stale or unexpected reply: never drives the machine
    return None


def _wait_for_service(m: Machine, service: str, t_s: float, cmds: tuple[Command, ...] = ()) -> Step:
    """WAIT_SERVICES for ``service``: the try in progress (if any) ends as aborted, the arm stops."""
    m2, rec = _record(m, "aborted", t_s, f"service {service} lost")
    # only the SETUP -> HOME -> INIT path is trusted after an outage: no stale decision moves the arm
    m2 = replace(_halt(m2, Phase.WAIT_SERVICES, f"service {service} lost"), resume=Phase.SETUP, queue=(),
                 deferred_loss="")
    return m2, [*cmds, *([rec] if rec else []), StopArm(f"service {service} lost")]


def step(m: Machine, e: Event) -> Step:
    """The transition function. Returns the next machine and the commands to run, in order."""
    if m.phase in TERMINAL:
        return m, []
    handled = _global(m, e)
    if handled is not None:
        return handled
    assert isinstance(e, Result)  # every non-global event is a Result with the awaited cid
    m = replace(m, pending=0)
    t = e.t_s
    key = (m.phase, m.sub)

    if key == (Phase.SETUP, "open") and isinstance(e, GripperDone):
        return enter(m, Phase.HOME, t) if e.ok else _retry(m, t, e.message)
    if key == (Phase.HOME, "plan") and isinstance(e, PlanDone):
        if not e.ok:
            return _retry(m, t, e.message or e.error)
        return _issue(m, Phase.HOME, "execute", lambda c: Execute(c, "home"))
    if key == (Phase.HOME, "execute") and isinstance(e, ExecuteDone):
        return enter(m, Phase.INIT, t) if e.ok else _retry(m, t, f"{e.status}: {e.message}")
    if key == (Phase.INIT, "update") and isinstance(e, SceneUpdated):
        if not e.ok:
            return _retry(m, t, e.message)
        # only an update that gave a scene counts against max_scene_updates: a failed one (perception
        # unreachable for a moment) is bounded by max_step_retries instead
        m = replace(m, scene_update_ms=e.update_ms, scene_updates=m.scene_updates + 1)
        if m.config.survey and not m.surveyed and m.config.n_views > 1:
            if m.view + 1 < m.config.n_views:  # survey: on to the next view, nothing picked yet
                return enter(replace(m, view=m.view + 1, detail=f"survey: view {m.view + 1}"), Phase.HOME, t)
            return enter(replace(m, surveyed=True, view=0, detail="survey done: back to view 0"), Phase.HOME, t)
        return enter(m, Phase.GET_APPLE_POSE, t)
    if key == (Phase.GET_APPLE_POSE, "fetch") and isinstance(e, AppleReceived):
        if not e.ok:
            return _retry(m, t, e.message)
        if e.apple is not None and not is_skipped(m, e.apple):
            m = replace(m, queue=(*m.queue, e.apple))
        if e.apple is not None and e.remaining > 0:
            cid = m.next_cid
            return replace(m, pending=cid, next_cid=cid + 1), [GetApplePose(cid)]
        return _select(m, t)
    if key == (Phase.PLAN_AND_EXECUTE, "plan") and isinstance(e, PlanDone):
        m = _add(m, plan_time_s=(m.draft.plan_time_s if m.draft else 0.0) + e.plan_time_s)
        if not e.ok:
            permanent = m.config.skip_permanent_refusals and plan_refusal_is_permanent(e.error, e.message)
            return _fail_try(m, "plan_failed", t, ": ".join(x for x in (e.error, e.message) if x), recover=False,
                             permanent=permanent)
        return _issue(m, Phase.PLAN_AND_EXECUTE, "execute", lambda c: Execute(c, "apple", "before_grasp"))
    if isinstance(e, ExecuteDone) and m.draft is not None:
        d = m.draft
        m = _add_robot(m, e.duration_s)
        m = _add(m, hard_contacts=d.hard_contacts + e.hard_contacts, soft_contacts=d.soft_contacts + e.soft_contacts)
    if key == (Phase.PLAN_AND_EXECUTE, "execute") and isinstance(e, ExecuteDone):
        if not e.ok:
            return _fail_try(m, "aborted", t, f"approach {e.status}: {e.message}", recover=True)
        current = m.current
        assert current is not None  # a try is in progress in PLAN_AND_EXECUTE
        m = _stage(m, "GRASP", t)
        width = grasp_width_m(current, m.config)
        return _issue(m, Phase.GRASP, "close", lambda c: CloseGripper(c, width))
    if key == (Phase.GRASP, "close") and isinstance(e, GripperDone):
        m = _add_robot(m, e.duration_s)
        if not (e.ok and e.object_detected):
            why = e.message or ("nothing between the fingers" if e.ok else "gripper failed")
            return _fail_try(m, "grasp_failed", t, why, recover=True, retreat=True)
        m = _add(m, grasp_success=True)
        return _issue(m, Phase.GRASP, "retreat", lambda c: Execute(c, "apple", "after_grasp"))
    if key == (Phase.GRASP, "retreat") and isinstance(e, ExecuteDone):
        if not e.ok:
            return _fail_try(m, "place_failed", t, f"retreat {e.status}: {e.message}", recover=True)
        m = _stage(m, "PLACE", t)
        return _issue(m, Phase.PLACE, "plan", PlanBox)
    if key == (Phase.PLACE, "plan") and isinstance(e, PlanDone):
        m = _add(m, plan_time_s=(m.draft.plan_time_s if m.draft else 0.0) + e.plan_time_s)
        if not e.ok:
            if m.step_retries < m.config.max_step_retries:
                m = replace(m, step_retries=m.step_retries + 1)
                return _issue(m, Phase.PLACE, "plan", PlanBox)
            why = ": ".join(x for x in (e.error, e.message) if x)
            return _fail_try(m, "place_failed", t, f"no plan to the box: {why}", recover=True)
        return _issue(m, Phase.PLACE, "execute", lambda c: Execute(c, "box"))
    if key == (Phase.PLACE, "execute") and isinstance(e, ExecuteDone):
        if not e.ok:
            return _fail_try(m, "place_failed", t, f"to box {e.status}: {e.message}", recover=True)
        return _issue(m, Phase.PLACE, "release", OpenGripper)
    if key == (Phase.PLACE, "release") and isinstance(e, GripperDone):
        m = _add_robot(m, e.duration_s)
        if not e.ok:
            return _fail_try(m, "place_failed", t, f"gripper did not open: {e.message}", recover=True)
        m, rec = _record(m, "placed", t)
        m = replace(m, placed=m.placed + 1, step_retries=0)
        cmds: list[Command] = [rec] if rec else []
        if m.deferred_loss:  # a service lost during the try: wait for it before anything else starts
            return _wait_for_service(m, m.deferred_loss, t, tuple(cmds))
        if m.config.perceive == "batch":
            m = replace(m, phase=Phase.GET_APPLE_POSE, sub="select")
            m2, c2 = _select(m, t)
        else:
            m2, c2 = enter(m, Phase.HOME, t)
        return m2, cmds + c2
    if key == (Phase.RECOVER, "open") and isinstance(e, GripperDone):
        if m.recover_retreat:
            return _issue(m, Phase.RECOVER, "retreat", lambda c: Execute(c, "apple", "after_grasp"))
        return enter(m, Phase.HOME, t)
    if key == (Phase.RECOVER, "retreat") and isinstance(e, ExecuteDone):
        return enter(m, Phase.HOME, t)
    raise ValueError(f"{e.name} (cid {e.cid}) is not expected in {m.phase.value}/{m.sub}")
