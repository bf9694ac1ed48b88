"""The pure harvest state machine: every state x event, failure paths, retries, skips, policies."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pomona.services.orchestrator import fsm
from pomona.services.orchestrator.fsm import (
    Apple,
    AppleReceived,
    CloseGripper,
    Execute,
    ExecuteDone,
    FsmConfig,
    GetApplePose,
    GripperDone,
    Machine,
    OpenGripper,
    Pause,
    Phase,
    PlanApple,
    PlanBox,
    PlanDone,
    PlanHome,
    RecordAttempt,
    Resume,
    SceneUpdated,
    ServiceLost,
    ServicesReady,
    Start,
    Stop,
    StopArm,
    UpdateScene,
    step,
)


def apple(i: int, x: float = 0.0, dist: float = 0.5, conf: float = 0.9) -> Apple:
    return Apple(apple_id=i, centre_world_m=(0.3 + x, 0.5, 0.6), radius_m=0.04,
                 distance_to_camera_m=dist, confidence=conf)


@dataclass
class World:
    """A scripted environment answering the machine's commands (the test's stand-in for the services).

    ``trees`` is a list of scenes: each scene update returns the apples still on the tree.
    ``plan_fail``/``grasp_fail``/``exec_fail`` map an apple_id to how many times that fails; a plan
    fails with ``plan_error`` (a transient error by default; ``plan_errors`` overrides it per apple).
    """

    apples: list[Apple]
    plan_fail: dict[int, int] = field(default_factory=dict)
    grasp_fail: dict[int, int] = field(default_factory=dict)
    exec_fail: dict[int, int] = field(default_factory=dict)
    scene_fail: int = 0
    plan_error: str = "timeout"
    plan_errors: dict[int, tuple[str, str]] = field(default_factory=dict)  # apple_id -> (error, message)
    visible: dict[int, set[int]] | None = None  # view -> apple ids seen from it (None: all, from every view)
    view: int = 0
    clock: float = 0.0
    picked: list[int] = field(default_factory=list)
    log: list[fsm.Command] = field(default_factory=list)
    _queue: list[Apple] = field(default_factory=list)
    _target: Apple | None = None
    _holding: Apple | None = None

    def tick(self, dt: float = 0.1) -> float:
        self.clock += dt
        return self.clock

    def answer(self, c: fsm.Command) -> fsm.Event | None:
        self.log.append(c)
        t = self.tick()
        if isinstance(c, OpenGripper):
            if self._holding is not None and isinstance(self._last_exec, Execute) and self._last_exec.plan == "box":
                self.picked.append(self._holding.apple_id)
                self.apples = [a for a in self.apples if a.apple_id != self._holding.apple_id]
            self._holding = None
            return GripperDone(cid=c.cid, ok=True, duration_s=0.5, t_s=t)
        if isinstance(c, CloseGripper):
            assert self._target is not None
            aid = self._target.apple_id
            if self.grasp_fail.get(aid, 0) > 0:
                self.grasp_fail[aid] -= 1
                return GripperDone(cid=c.cid, ok=True, object_detected=False, duration_s=0.6, t_s=t)
            self._holding = self._target
            return GripperDone(cid=c.cid, ok=True, object_detected=True, duration_s=0.6, t_s=t)
        if isinstance(c, PlanHome):
            self.view = c.view
            return PlanDone(cid=c.cid, ok=True, plan_time_s=0.01, t_s=t)
        if isinstance(c, PlanBox):
            return PlanDone(cid=c.cid, ok=True, plan_time_s=0.01, t_s=t)
        if isinstance(c, PlanApple):
            self._target = c.apple
            aid = c.apple.apple_id
            if self.plan_fail.get(aid, 0) > 0:
                self.plan_fail[aid] -= 1
                error, message = self.plan_errors.get(aid, (self.plan_error, ""))
                return PlanDone(cid=c.cid, ok=False, error=error, message=message, plan_time_s=0.02, t_s=t)
            return PlanDone(cid=c.cid, ok=True, plan_time_s=0.02, t_s=t)
        if isinstance(c, Execute):
            self._last_exec = c
            if c.plan == "apple" and c.part == "before_grasp" and self._target is not None:
                aid = self._target.apple_id
                if self.exec_fail.get(aid, 0) > 0:
                    self.exec_fail[aid] -= 1
                    return ExecuteDone(cid=c.cid, ok=False, status="aborted", duration_s=0.3, t_s=t,
                                       hard_contacts=1)
            return ExecuteDone(cid=c.cid, ok=True, duration_s=1.5, soft_contacts=2, t_s=t)
        if isinstance(c, UpdateScene):
            if self.scene_fail > 0:
                self.scene_fail -= 1
                return SceneUpdated(cid=c.cid, ok=False, message="timeout", t_s=t)
            seen = None if self.visible is None else self.visible.get(self.view, set())
            self._queue = [a for a in self.apples if seen is None or a.apple_id in seen]
            return SceneUpdated(cid=c.cid, ok=True, n_apples=len(self._queue), update_ms=80.0, t_s=t)
        if isinstance(c, GetApplePose):
            if not self._queue:
                return AppleReceived(cid=c.cid, ok=True, apple=None, remaining=0, t_s=t)
            a = self._queue.pop(0)
            return AppleReceived(cid=c.cid, ok=True, apple=a, remaining=len(self._queue), t_s=t)
        return None  # RecordAttempt, StopArm: no answer

    _last_exec: fsm.Command | None = None


def run(world: World, config: FsmConfig | None = None, max_steps: int = 2000) -> tuple[Machine, list[Phase]]:
    m = Machine(config=config or FsmConfig())
    phases = [m.phase]
    m, cmds = step(m, Start(t_s=world.tick()))
    phases.append(m.phase)
    pending = list(cmds)
    for _ in range(max_steps):
        if not pending:
            break
        c = pending.pop(0)
        ev = world.answer(c)
        if ev is None:
            continue
        m, new = step(m, ev)
        if m.phase != phases[-1]:
            phases.append(m.phase)
        pending.extend(new)
    else:
        raise AssertionError("the machine did not finish")
    return m, phases


def records(world: World) -> list[RecordAttempt]:
    return [c for c in world.log if isinstance(c, RecordAttempt)]


# --------------------------------------------------------------------------- happy paths and policies


def test_batch_picks_every_apple_of_one_scene_update_then_finishes():
    w = World([apple(1), apple(2, x=0.2)])
    m, phases = run(w)
    assert m.phase == Phase.DONE and m.placed == 2 and sorted(w.picked) == [1, 2]
    assert sum(isinstance(c, UpdateScene) for c in w.log) == 2  # one for both apples, one that finds none
    assert phases[:8] == [Phase.IDLE, Phase.SETUP, Phase.HOME, Phase.INIT, Phase.GET_APPLE_POSE,
                          Phase.PLAN_AND_EXECUTE, Phase.GRASP, Phase.PLACE]
    # batch: after the first PLACE the second apple is planned from the box, without going home
    assert phases[8] == Phase.PLAN_AND_EXECUTE
    recs = records(w)
    assert [r.outcome for r in recs] == ["placed", "placed"] and all(r.placed and r.grasp_success for r in recs)


def test_every_pick_reperceives_after_each_pick():
    w = World([apple(1), apple(2, x=0.2), apple(3, x=0.1)])
    m, _phases = run(w, FsmConfig(perceive="every_pick"))
    assert m.placed == 3
    assert sum(isinstance(c, UpdateScene) for c in w.log) == 4
    assert sum(isinstance(c, PlanHome) for c in w.log) == 4  # initial + after each pick


@pytest.mark.parametrize("order,expected", [
    ("listed", [1, 2, 3]),
    ("nearest", [3, 1, 2]),
    ("reachability", [2, 3, 1]),
])
def test_pick_order_policies(order, expected):
    # distances to camera 0.5, 0.9, 0.3; reachability: apple 2 nearest the sweet reach with full confidence
    a1 = Apple(1, (0.70, 0.5, 0.9), 0.04, distance_to_camera_m=0.5, confidence=0.5)
    a2 = Apple(2, (0.30, 0.30, 0.40), 0.04, distance_to_camera_m=0.9, confidence=1.0)
    a3 = Apple(3, (0.45, 0.25, 0.45), 0.04, distance_to_camera_m=0.3, confidence=0.6)
    w = World([a1, a2, a3])
    run(w, FsmConfig(order=order))
    assert [c.apple.apple_id for c in w.log if isinstance(c, PlanApple)] == expected


def test_reachability_score_prefers_mid_workspace_and_confidence():
    cfg = FsmConfig()
    near_sweet = Apple(1, (0.45, 0.0, 0.24325), 0.04)
    far = Apple(2, (1.2, 0.0, 0.24325), 0.04)
    assert fsm.reachability_score(near_sweet, cfg) == pytest.approx(1.0)
    assert fsm.reachability_score(far, cfg) == 0.0
    assert fsm.reachability_score(replace(near_sweet, confidence=0.5), cfg) == pytest.approx(0.5)


def test_grasp_width_from_radius():
    assert fsm.grasp_width_m(apple(1), FsmConfig(grasp_squeeze_m=0.01)) == pytest.approx(0.07)
    tiny = Apple(1, (0, 0, 0), 0.001)
    assert fsm.grasp_width_m(tiny, FsmConfig()) == 0.0


# --------------------------------------------------------------------------- failures, retries, skips


def test_plan_failure_retries_then_succeeds_in_batch_mode():
    w = World([apple(1)], plan_fail={1: 1})
    m, _ = run(w, FsmConfig(max_failures_per_apple=3))
    recs = records(w)
    assert [r.outcome for r in recs] == ["plan_failed", "placed"]
    assert recs[1].retries == 1 and m.placed == 1


def test_apple_skipped_after_n_failures_and_never_tried_again():
    w = World([apple(1), apple(2, x=0.2)], plan_fail={1: 99})
    m, _ = run(w, FsmConfig(max_failures_per_apple=3))
    recs = records(w)
    apple1 = [r for r in recs if r.apple.apple_id == 1]
    assert [r.outcome for r in apple1] == ["plan_failed", "plan_failed", "skipped"]
    assert "skipped after 3 failed tries" in apple1[-1].message and apple1[-1].retries == 2
    assert m.phase == Phase.DONE and m.placed == 1
    # re-detected in a later scene update, apple 1 is matched by position and not planned again
    assert sum(isinstance(c, PlanApple) and c.apple.apple_id == 1 for c in w.log) == 3


def test_skip_is_matched_by_position_when_ids_change_between_scene_updates():
    w = World([apple(1)], grasp_fail={1: 99, 7: 99})
    cfg = FsmConfig(max_failures_per_apple=2, perceive="every_pick")
    m = Machine(config=cfg)
    m, cmds = step(m, Start(t_s=0.0))
    pending = list(cmds)
    updates = 0
    while pending:
        c = pending.pop(0)
        if isinstance(c, UpdateScene):
            updates += 1
            # the perception numbers the same physical apple differently on every update
            w.apples = [replace(apple(1), apple_id=updates * 10 + 1)]
            w.grasp_fail[updates * 10 + 1] = 99
        ev = w.answer(c)
        if ev is not None:
            m, new = step(m, ev)
            pending.extend(new)
    assert m.phase == Phase.DONE
    assert [r.outcome for r in records(w)] == ["grasp_failed", "skipped"]


def test_grasp_failure_recovers_opens_retreats_goes_home_and_reperceives():
    w = World([apple(1)], grasp_fail={1: 1})
    m, phases = run(w)
    i = phases.index(Phase.RECOVER)
    assert phases[i - 1] == Phase.GRASP and phases[i + 1] == Phase.HOME and phases[i + 2] == Phase.INIT
    cmds_after_close = w.log[next(j for j, c in enumerate(w.log) if isinstance(c, CloseGripper)) + 1:]
    names = [type(c).__name__ for c in cmds_after_close[:5]]
    assert names == ["RecordAttempt", "OpenGripper", "Execute", "PlanHome", "Execute"]
    assert cmds_after_close[2].part == "after_grasp"
    assert [r.outcome for r in records(w)] == ["grasp_failed", "placed"] and m.placed == 1


def test_aborted_approach_records_contacts_and_recovers_without_retreat():
    w = World([apple(1)], exec_fail={1: 1})
    m, _phases = run(w)
    recs = records(w)
    assert recs[0].outcome == "aborted" and recs[0].hard_contacts == 1
    i = next(j for j, c in enumerate(w.log) if isinstance(c, RecordAttempt))
    assert isinstance(w.log[i + 1], OpenGripper) and isinstance(w.log[i + 2], PlanHome)
    assert m.placed == 1


def test_scene_update_failure_is_retried_then_fails_the_machine():
    m, _ = run(World([apple(1)], scene_fail=1), FsmConfig(max_step_retries=2))
    assert m.placed == 1
    m, _phases = run(World([apple(1)], scene_fail=5), FsmConfig(max_step_retries=2))
    assert m.phase == Phase.FAILED and "INIT/update failed 3 times" in m.detail


def test_a_failed_plan_home_is_retried_with_its_retry_count_then_fails_the_machine():
    m = Machine(config=FsmConfig(max_step_retries=2))
    m, c = step(m, Start(t_s=0.0))
    m, c = step(m, GripperDone(cid=m.pending, ok=True, t_s=0.1))
    retries = []
    for k in range(3):
        assert m.phase == Phase.HOME and isinstance(c[0], PlanHome)
        retries.append(c[0].retry)
        m, c = step(m, PlanDone(cid=m.pending, ok=False, error="timeout", message="no path", t_s=1.0 + k))
    assert retries == [0, 1, 2]  # the runner gives each retry a larger budget
    assert m.phase == Phase.FAILED and "HOME/plan failed 3 times" in m.detail
    # a success resets the count: the next plan home starts again at retry 0
    w = World([apple(1)])
    run(w)
    assert {c.retry for c in w.log if isinstance(c, PlanHome)} == {0}


def test_max_scene_updates_bounds_the_run():
    w = World([apple(1)], grasp_fail={1: 99})
    m, _ = run(w, FsmConfig(max_scene_updates=2, max_failures_per_apple=10))
    assert m.phase == Phase.DONE and "max_scene_updates" in m.detail
    assert sum(isinstance(c, UpdateScene) for c in w.log) == 2


def test_a_failed_scene_update_does_not_count_against_max_scene_updates():
    # the update that failed (perception unreachable for a moment) is retried, and the run still gets
    # its two scenes: it is not stopped for "max_scene_updates" after one real update
    w = World([apple(1)], grasp_fail={1: 99}, scene_fail=1)
    m, _ = run(w, FsmConfig(max_scene_updates=2, max_failures_per_apple=10))
    assert m.phase == Phase.DONE and "stopped after 2 scene updates" in m.detail
    assert m.scene_updates == 2
    assert sum(isinstance(c, UpdateScene) for c in w.log) == 3


def test_place_plan_is_retried_then_recovers():
    m = Machine(config=FsmConfig(max_step_retries=1))
    m = _drive_to(m, Phase.PLACE, "plan")
    m, c = step(m, PlanDone(cid=m.pending, ok=False, error="no_path", t_s=10.0))
    assert m.phase == Phase.PLACE and isinstance(c[0], PlanBox)
    m, c = step(m, PlanDone(cid=m.pending, ok=False, error="no_path", t_s=10.1))
    assert m.phase == Phase.RECOVER and isinstance(c[0], RecordAttempt) and c[0].outcome == "place_failed"


# --------------------------------------------------------------------------- timings with a fake clock


def test_stage_timings_and_motion_time_from_event_times():
    w = World([apple(1)])
    run(w)
    r = records(w)[0]
    wall = dict(r.wall_s)
    assert set(wall) == {"GET_APPLE_POSE", "PLAN_AND_EXECUTE", "GRASP", "PLACE"}
    # the World's clock moves 0.1 s per command
    assert wall["PLAN_AND_EXECUTE"] == pytest.approx(0.2)  # plan + execute
    assert wall["GRASP"] == pytest.approx(0.2)  # close + retreat
    assert wall["PLACE"] == pytest.approx(0.3)  # plan + execute + release
    robot = dict()
    for k, v in r.robot_s:
        robot[k] = robot.get(k, 0.0) + v
    assert robot == pytest.approx({"PLAN_AND_EXECUTE": 1.5, "GRASP": 0.6 + 1.5, "PLACE": 1.5 + 0.5})
    assert r.plan_time_s == pytest.approx(0.03)
    assert r.motion_time_s == pytest.approx(0.03 + 5.6)
    assert r.soft_contacts == 6 and r.hard_contacts == 0 and r.scene_update_ms == 80.0


# --------------------------------------------------------------------------- global events in every state


def _drive_to(m: Machine, phase: Phase, sub: str) -> Machine:
    """Run the happy path until the machine is at ``phase``/``sub``."""
    m, cmds = step(m, Start(t_s=0.0))
    m, _ = _answer_until(m, cmds, World([apple(1), apple(2, x=0.2)]), lambda x: (x.phase, x.sub) == (phase, sub))
    return m


ACTIVE = [(Phase.SETUP, "open"), (Phase.HOME, "plan"), (Phase.HOME, "execute"), (Phase.INIT, "update"),
          (Phase.GET_APPLE_POSE, "fetch"), (Phase.PLAN_AND_EXECUTE, "plan"), (Phase.PLAN_AND_EXECUTE, "execute"),
          (Phase.GRASP, "close"), (Phase.GRASP, "retreat"), (Phase.PLACE, "plan"), (Phase.PLACE, "execute"),
          (Phase.PLACE, "release")]
IN_TRY = {Phase.PLAN_AND_EXECUTE, Phase.GRASP, Phase.PLACE}


@pytest.mark.parametrize("phase,sub", ACTIVE)
def test_stop_in_every_state(phase, sub):
    m = _drive_to(Machine(), phase, sub)
    m2, cmds = step(m, Stop(reason="operator", t_s=99.0))
    assert m2.phase == Phase.STOPPED and isinstance(cmds[-1], StopArm)
    recs = [c for c in cmds if isinstance(c, RecordAttempt)]
    assert len(recs) == (1 if phase in IN_TRY else 0)
    assert all(r.outcome == "aborted" for r in recs)
    # terminal: nothing moves it any more
    assert step(m2, Start(t_s=100.0)) == (m2, [])


# perception lost in GRASP or PLACE is deferred until the try ends: see the tests below
@pytest.mark.parametrize("phase,sub,service", [(p, s, svc) for p, s in ACTIVE for svc in ("arm", "perception")
                                               if not (p in fsm.IN_HAND_PHASES and svc not in fsm.IN_HAND_NEEDS)])
def test_lost_service_in_every_state_waits_then_restarts_from_setup(phase, sub, service):
    m = _drive_to(Machine(), phase, sub)
    pending = m.pending
    m2, cmds = step(m, ServiceLost(service=service, t_s=5.0))
    assert m2.phase == Phase.WAIT_SERVICES and m2.queue == () and isinstance(cmds[-1], StopArm)
    # the reply that was in flight is stale now and is ignored
    stale = GripperDone(cid=pending, ok=True, t_s=5.1)
    assert step(m2, stale) == (m2, [])
    m3, cmds = step(m2, ServicesReady(t_s=6.0))
    assert m3.phase == Phase.SETUP and isinstance(cmds[0], OpenGripper)


def _answer_until(m: Machine, cmds: list[fsm.Command], w: World, done) -> tuple[Machine, list[fsm.Command]]:
    """Answer the machine's commands from ``w`` until ``done(m)``; returns the machine and every command."""
    seen: list[fsm.Command] = list(cmds)
    pending = list(cmds)
    while not done(m):
        assert pending, f"stuck in {m.phase}/{m.sub}"
        ev = w.answer(pending.pop(0))  # None for the commands with no answer (records, stops)
        if ev is not None:
            m, new = step(m, ev)
            seen.extend(new)
            pending.extend(new)
    return m, seen


@pytest.mark.parametrize("phase,sub", [(Phase.GRASP, "close"), (Phase.GRASP, "retreat"), (Phase.PLACE, "plan"),
                                       (Phase.PLACE, "execute"), (Phase.PLACE, "release")])
def test_perception_lost_with_the_apple_in_hand_lets_the_try_finish_then_waits(phase, sub):
    # from the gripper's close on, the try needs only the planner and the arm: it goes on to the box
    # and is recorded as it happened, and only then does the machine wait for perception
    m = _drive_to(Machine(), phase, sub)
    m2, cmds = step(m, ServiceLost(service="perception", t_s=5.0))
    assert (m2.phase, m2.sub, m2.pending) == (phase, sub, m.pending) and cmds == []
    w = World([apple(1), apple(2, x=0.2)])
    w._target = m.current  # the scripted world's apple under the gripper
    first = {"close": CloseGripper(m.pending, 0.07), "retreat": Execute(m.pending, "apple", "after_grasp"),
             "plan": PlanBox(m.pending), "execute": Execute(m.pending, "box"),
             "release": OpenGripper(m.pending)}[sub]
    m3, seen = _answer_until(m2, [first], w, lambda x: x.phase not in fsm.IN_HAND_PHASES)
    recs = [c for c in seen if isinstance(c, RecordAttempt)]
    assert [r.outcome for r in recs] == ["placed"]
    assert m3.phase == Phase.WAIT_SERVICES and "perception" in m3.detail and isinstance(seen[-1], StopArm)
    assert not any(isinstance(c, PlanHome | PlanApple) for c in seen)  # the next phase's command was not issued
    m4, cmds = step(m3, ServicesReady(t_s=9.0))
    assert m4.phase == Phase.SETUP and isinstance(cmds[0], OpenGripper)


def test_perception_lost_as_the_grasp_misses_waits_after_the_failed_try_is_recorded():
    m = _drive_to(Machine(), Phase.GRASP, "close")
    m, _ = step(m, ServiceLost(service="perception", t_s=5.0))
    m, cmds = step(m, GripperDone(cid=m.pending, ok=True, object_detected=False, t_s=5.2))
    assert [c.outcome for c in cmds if isinstance(c, RecordAttempt)] == ["grasp_failed"]
    assert m.phase == Phase.WAIT_SERVICES and isinstance(cmds[-1], StopArm)
    assert not any(isinstance(c, OpenGripper | Execute) for c in cmds)  # RECOVER's commands were not issued


def test_perception_back_before_the_place_ends_carries_on():
    m = _drive_to(Machine(), Phase.PLACE, "execute")
    m, _ = step(m, ServiceLost(service="perception", t_s=5.0))
    m, cmds = step(m, ServicesReady(t_s=5.5))
    assert m.deferred_loss == "" and cmds == []
    m, cmds = step(m, ExecuteDone(cid=m.pending, ok=True, t_s=6.0))
    m, cmds = step(m, GripperDone(cid=m.pending, ok=True, t_s=6.1))
    assert [c.outcome for c in cmds if isinstance(c, RecordAttempt)] == ["placed"]
    assert m.phase == Phase.PLAN_AND_EXECUTE and isinstance(cmds[-1], PlanApple)  # batch: the next apple


def test_perception_lost_while_a_place_fails_waits_after_the_failed_try_is_recorded():
    m = _drive_to(Machine(config=FsmConfig(max_step_retries=0)), Phase.PLACE, "plan")
    m, _ = step(m, ServiceLost(service="perception", t_s=5.0))
    m, cmds = step(m, PlanDone(cid=m.pending, ok=False, error="no_path", t_s=5.2))
    assert [c.outcome for c in cmds if isinstance(c, RecordAttempt)] == ["place_failed"]
    assert m.phase == Phase.WAIT_SERVICES and isinstance(cmds[-1], StopArm)
    assert not any(isinstance(c, OpenGripper) for c in cmds)  # RECOVER's first command was not issued


@pytest.mark.parametrize("phase,sub", [(Phase.GRASP, "retreat"), (Phase.PLACE, "execute")])
def test_the_arm_lost_with_the_apple_in_hand_stops_at_once(phase, sub):
    m = _drive_to(Machine(), phase, sub)
    m2, cmds = step(m, ServiceLost(service="arm", t_s=5.0))
    assert m2.phase == Phase.WAIT_SERVICES and isinstance(cmds[-1], StopArm)
    assert [c.outcome for c in cmds if isinstance(c, RecordAttempt)] == ["aborted"]


@pytest.mark.parametrize("phase,sub", ACTIVE)
def test_every_result_type_with_a_stale_cid_is_ignored_in_every_state(phase, sub):
    m = _drive_to(Machine(), phase, sub)
    for ev in _all_results(cid=m.pending + 100):
        assert step(m, ev) == (m, [])


@pytest.mark.parametrize("phase,sub", ACTIVE)
def test_an_unexpected_result_type_with_the_awaited_cid_is_an_error(phase, sub):
    m = _drive_to(Machine(), phase, sub)
    expected = {
        "open": GripperDone, "release": GripperDone, "close": GripperDone, "plan": PlanDone,
        "execute": ExecuteDone, "retreat": ExecuteDone, "update": SceneUpdated, "fetch": AppleReceived,
    }[sub]
    for ev in _all_results(cid=m.pending):
        if isinstance(ev, expected):
            continue
        with pytest.raises(ValueError, match="is not expected in"):
            step(m, ev)


def _all_results(cid: int) -> list[fsm.Result]:
    return [GripperDone(cid=cid, ok=True), PlanDone(cid=cid, ok=True), ExecuteDone(cid=cid, ok=True),
            SceneUpdated(cid=cid, ok=True), AppleReceived(cid=cid, ok=True)]


def test_start_is_ignored_unless_idle_and_services_ready_unless_waiting():
    m = _drive_to(Machine(), Phase.INIT, "update")
    assert step(m, Start(t_s=1.0)) == (m, [])
    assert step(m, ServicesReady(t_s=1.0)) == (m, [])
    idle = Machine()
    m2, cmds = step(idle, ServiceLost(service="arm"))
    assert m2.phase == Phase.IDLE and cmds == []


@pytest.mark.parametrize("terminal", sorted(fsm.TERMINAL, key=lambda p: p.value))
def test_terminal_states_absorb_every_event(terminal):
    m = replace(Machine(), phase=terminal)
    events = [Start(), Stop(), Pause(), Resume(), ServicesReady(), ServiceLost(service="x"), *_all_results(0)]
    for ev in events:
        assert step(m, ev) == (m, [])


def test_pause_takes_effect_between_apples_and_resume_continues():
    w = World([apple(1), apple(2, x=0.2)])
    m = _drive_to(Machine(), Phase.GRASP, "close")
    m, _ = step(m, Pause(t_s=1.0))
    assert m.phase == Phase.GRASP and m.pause_requested
    pending = [CloseGripper(m.pending, 0.07)]
    w._target = apple(1)
    while pending and m.phase != Phase.PAUSED:
        ev = w.answer(pending.pop(0))
        if ev is not None:
            m, new = step(m, ev)
            pending.extend(new)
    assert m.phase == Phase.PAUSED and m.placed == 1 and m.pending == 0
    m, cmds = step(m, Resume(t_s=50.0))
    assert m.phase == Phase.PLAN_AND_EXECUTE and isinstance(cmds[0], PlanApple)
    assert cmds[0].apple.apple_id == 2


def test_pause_and_resume_in_idle_and_resume_without_pause():
    assert step(Machine(), Pause()) == (Machine(), [])
    m = _drive_to(Machine(), Phase.HOME, "plan")
    m2, _ = step(replace(m, pause_requested=True), Resume())
    assert not m2.pause_requested and m2.phase == Phase.HOME


# --------------------------------------------------------------------------- config validation


@pytest.mark.parametrize("kwargs,match", [
    ({"perceive": "sometimes"}, "perceive policy"),
    ({"order": "random"}, "order policy"),
    ({"max_failures_per_apple": 0}, "max_failures_per_apple"),
    ({"max_step_retries": -1}, "max_step_retries"),
    ({"match_tolerance_m": 0.0}, "match_tolerance_m"),
    # a survey of every view would use up every scene update, and nothing would ever be picked
    ({"n_views": 6, "survey": True, "max_scene_updates": 6}, "6 scene updates for 6 views"),
])
def test_bad_config_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FsmConfig(**kwargs)


def test_enter_refuses_phases_without_a_first_step():
    with pytest.raises(ValueError, match="no first step"):
        fsm.enter(Machine(), Phase.GRASP)


# --------------------------------------------------------------------------- property: random worlds always end


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 4), fails=st.lists(st.tuples(st.sampled_from(["plan", "grasp", "exec"]),
                                                    st.integers(0, 3), st.integers(1, 5)), max_size=6),
       perceive=st.sampled_from(fsm.PERCEIVE_POLICIES), order=st.sampled_from(fsm.ORDER_POLICIES),
       n_fail=st.integers(1, 3), n_views=st.integers(1, 3))
def test_random_worlds_terminate_with_consistent_records(n, fails, perceive, order, n_fail, n_views):
    apples = [apple(i, x=0.1 * i, dist=0.3 + 0.07 * ((i * 5) % 4)) for i in range(n)]
    w = World(apples)
    for kind, aid, k in fails:
        getattr(w, f"{kind}_fail")[aid] = k
    m, _ = run(w, FsmConfig(perceive=perceive, order=order, max_failures_per_apple=n_fail, max_scene_updates=80,
                            n_views=n_views))
    assert m.phase == Phase.DONE
    recs = records(w)
    assert len(recs) == m.attempts and [r.attempt_id for r in recs] == list(range(1, m.attempts + 1))
    assert m.placed == sum(r.placed for r in recs) == len(w.picked) == len(set(w.picked))
    for a in apples:
        mine = [r for r in recs if r.apple.apple_id == a.apple_id]
        assert len(mine) <= n_fail
        placed = [r for r in mine if r.placed]
        assert len(placed) <= 1
        # an apple is either placed, or skipped after exactly n_fail failed tries
        assert placed or (len(mine) == n_fail and mine[-1].outcome == "skipped")
        assert [r.retries for r in mine] == list(range(len(mine)))


def test_cids_are_unique_and_increasing():
    w = World([apple(1), apple(2, x=0.2)])
    run(w)
    cids = [c.cid for c in w.log if hasattr(c, "cid")]
    assert cids == sorted(cids) and len(set(cids)) == len(cids)
    assert list(itertools.islice(cids, 1)) == [1]


# --------------------------------------------------------------------------- observation views


def test_views_are_visited_in_turn_until_a_fresh_look_from_the_last_finds_nothing():
    w = World([apple(1), apple(2, x=0.2), apple(3, x=0.4)], visible={0: {1}, 1: set(), 2: {2, 3}})
    m, _ = run(w, FsmConfig(n_views=3))
    assert m.phase == Phase.DONE and m.placed == 3 and "from all 3 views" in m.detail
    homes = [c.view for c in w.log if isinstance(c, PlanHome)]
    # view 0: pick 1, look again (nothing), view 1 (nothing), view 2: pick 2 and 3, look again (nothing)
    assert homes == [0, 0, 1, 2, 2]
    assert sum(isinstance(c, UpdateScene) for c in w.log) == 5


def test_a_single_view_finishes_after_its_first_empty_look():
    w = World([apple(1)], visible={0: set(), 1: {1}})
    m, _ = run(w, FsmConfig(n_views=1))
    assert m.phase == Phase.DONE and m.placed == 0


def test_skipped_apples_stay_skipped_from_other_views():
    w = World([apple(1)], plan_fail={1: 99}, visible={0: {1}, 1: {1}})
    m, _ = run(w, FsmConfig(n_views=2, max_failures_per_apple=2))
    assert [r.outcome for r in records(w)] == ["plan_failed", "skipped"]
    assert m.phase == Phase.DONE and [c.view for c in w.log if isinstance(c, PlanHome)] == [0, 0, 1]


# --------------------------------------------------------------------------- permanent planner refusals


@pytest.mark.parametrize("error,message,permanent", [
    ("no_ik", "apple 18 is out of reach", True),
    ("no_ik", "apple 3: no IK for any pre-grasp within 30 deg of the approach axis", True),
    ("goal_in_collision", "apple 3: every pre-grasp/approach/retreat (4) collides", True),
    ("start_in_collision", "start collides: [('forearm_link', 'hard_voxels')]", True),
    ("start_in_collision", "start collides: [('joint', 'limit')]", True),
    ("start_in_collision", "start collides: [('left_finger_box', 'apples')]", False),
    ("start_in_collision", "start collides: [('attached_apple', 'apples')]", False),
    ("timeout", "apple 14: out of time choosing an approach", False),
    ("no_path", "", False),
    ("validation_failed", "to_pregrasp: independent check hit ...", False),
    ("invalid_request", "apple_id 5 is not in the planning scene", False),
    ("unavailable", "query timed out", False),  # the runner's error for a failed or timed-out query
])
def test_which_planner_refusals_are_permanent(error, message, permanent):
    assert fsm.plan_refusal_is_permanent(error, message) is permanent


@pytest.mark.parametrize("error,message", [("no_ik", "apple 1 is out of reach"),
                                           ("goal_in_collision", "apple 1: every pre-grasp collides"),
                                           ("start_in_collision", "start collides: [('forearm_link', 'hard_voxels')]")])
def test_a_permanent_refusal_skips_the_apple_at_once_in_one_record(error, message):
    w = World([apple(1), apple(2, x=0.2)], plan_fail={1: 99}, plan_errors={1: (error, message)},
              visible={0: {1, 2}, 1: {1, 2}})
    m, _ = run(w, FsmConfig(max_failures_per_apple=3, n_views=2))
    mine = [r for r in records(w) if r.apple.apple_id == 1]
    assert [r.outcome for r in mine] == ["skipped"]
    assert mine[0].message == f"plan_failed: {error}: {message}; skipped at once (permanent planner refusal)"
    assert mine[0].retries == 0 and not mine[0].placed
    # never planned again, from this scene update or the next view's
    assert sum(isinstance(c, PlanApple) and c.apple.apple_id == 1 for c in w.log) == 1
    assert m.phase == Phase.DONE and m.placed == 1 and m.attempts == 2


@pytest.mark.parametrize("error", ["timeout", "no_path", "validation_failed", "unavailable"])
def test_a_transient_plan_failure_keeps_the_bounded_retry(error):
    w = World([apple(1)], plan_fail={1: 99}, plan_error=error)
    run(w, FsmConfig(max_failures_per_apple=3))
    assert [r.outcome for r in records(w)] == ["plan_failed", "plan_failed", "skipped"]
    assert "skipped after 3 failed tries" in records(w)[-1].message


def test_a_start_collision_with_an_apple_sphere_is_retried():
    w = World([apple(1)], plan_fail={1: 1}, plan_errors={1: ("start_in_collision", "start collides: "
                                                                  "[('left_finger_box', 'apples')]")})
    m, _ = run(w, FsmConfig(max_failures_per_apple=2))
    assert [r.outcome for r in records(w)] == ["plan_failed", "placed"] and m.placed == 1


def test_permanent_refusals_can_be_retried_like_any_failure_by_config():
    w = World([apple(1)], plan_fail={1: 99}, plan_error="no_ik")
    run(w, FsmConfig(max_failures_per_apple=2, skip_permanent_refusals=False))
    assert [r.outcome for r in records(w)] == ["plan_failed", "skipped"]
    assert "skipped after 2 failed tries" in records(w)[-1].message


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 4), refused=st.sets(st.integers(0, 3), max_size=3),
       flaky=st.dictionaries(st.integers(0, 3), st.integers(1, 4), max_size=3),
       perceive=st.sampled_from(fsm.PERCEIVE_POLICIES), n_fail=st.integers(1, 3), n_views=st.integers(1, 3))
def test_random_worlds_with_refusals_skip_them_once_and_retry_the_rest(n, refused, flaky, perceive, n_fail, n_views):
    apples = [apple(i, x=0.1 * i, dist=0.3 + 0.07 * i) for i in range(n)]
    w = World(apples, plan_fail={**flaky, **{i: 99 for i in refused}},
              plan_errors={i: ("no_ik", f"apple {i} is out of reach") for i in refused})
    m, _ = run(w, FsmConfig(perceive=perceive, max_failures_per_apple=n_fail, max_scene_updates=80, n_views=n_views))
    assert m.phase == Phase.DONE
    recs = records(w)
    for a in apples:
        mine = [r for r in recs if r.apple.apple_id == a.apple_id]
        if a.apple_id in refused:
            assert [r.outcome for r in mine] == ["skipped"] and "at once" in mine[0].message
        else:
            assert mine[-1].outcome in ("placed", "skipped") and len(mine) <= n_fail
            assert mine[-1].placed or (len(mine) == n_fail and "after" in mine[-1].message)


def test_survey_looks_from_every_view_before_the_first_pick_then_harvests_from_view_0():
    w = World([apple(1), apple(2, x=0.2), apple(3, x=0.4)], visible={0: {1}, 1: set(), 2: {2, 3}})
    m, _ = run(w, FsmConfig(n_views=3, survey=True))
    assert m.phase == Phase.DONE and m.placed == 3 and m.surveyed
    first_plan = next(i for i, c in enumerate(w.log) if isinstance(c, PlanApple))
    before = w.log[:first_plan]
    assert [c.view for c in before if isinstance(c, PlanHome)] == [0, 1, 2, 0]  # survey, then back to 0
    updates = [i for i, c in enumerate(before) if isinstance(c, UpdateScene)]
    first_fetch = next(i for i, c in enumerate(before) if isinstance(c, GetApplePose))
    assert len(updates) == 4 and updates[-1] < first_fetch  # nothing is fetched before the survey is done
    # then the normal visits: view 0 (pick 1, look again), view 1, view 2 (pick 2 and 3, look again)
    assert [c.view for c in w.log[first_plan:] if isinstance(c, PlanHome)] == [0, 1, 2, 2]


def test_survey_is_a_no_op_with_one_view():
    w = World([apple(1)])
    m, _ = run(w, FsmConfig(n_views=1, survey=True))
    w2 = World([apple(1)])
    m2, _ = run(w2, FsmConfig(n_views=1))
    assert [c.name for c in w.log] == [c.name for c in w2.log] and m.placed == m2.placed == 1


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 4), fails=st.lists(st.tuples(st.sampled_from(["plan", "grasp", "exec"]),
                                                    st.integers(0, 3), st.integers(1, 5)), max_size=6),
       perceive=st.sampled_from(fsm.PERCEIVE_POLICIES), n_views=st.integers(1, 4), scene_fail=st.integers(0, 2))
def test_random_worlds_with_a_survey_terminate_and_place_every_apple_they_can(n, fails, perceive, n_views,
                                                                              scene_fail):
    apples = [apple(i, x=0.1 * i) for i in range(n)]
    w = World(apples, scene_fail=scene_fail)
    for kind, aid, k in fails:
        getattr(w, f"{kind}_fail")[aid] = k
    m, _ = run(w, FsmConfig(perceive=perceive, max_failures_per_apple=2, max_scene_updates=80, n_views=n_views,
                            survey=True))
    assert m.phase == Phase.DONE
    recs = records(w)
    assert len(recs) == m.attempts and m.placed == len(w.picked) == len(set(w.picked))
    for a in apples:
        mine = [r for r in recs if r.apple.apple_id == a.apple_id]
        assert any(r.placed for r in mine) or (mine and mine[-1].outcome == "skipped")


def test_bad_view_count():
    with pytest.raises(ValueError, match="n_views"):
        FsmConfig(n_views=0)
