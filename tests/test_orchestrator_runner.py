"""The orchestrator's zenoh shell over real sessions: missing replies become failed events, bounded
retries end in FAILED, commands drive the machine, states are latched, heartbeats flow."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from kortex_fake import FakeBase, pb
from pomona.common import robot_description as rd
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    FsmState,
    Heartbeat,
    OrchestratorCommand,
    OrchestratorReply,
    PlanError,
    PlanReply,
    PlanRequest,
)
from pomona.common.transport import fetch_latest, open_session, query, serve, subscribe
from pomona.services.arm.drivers import kortex
from pomona.services.arm.service import ArmService
from pomona.services.orchestrator import fsm
from pomona.services.orchestrator.runner import Runner, RunnerConfig, Timeouts

_n = itertools.count()
FAST = Timeouts(gripper_s=2.0, plan_s=1.0, scene_s=1.0, apple_pose_s=1.0, stop_s=1.0, truth_s=1.0)


@pytest.fixture(scope="module")
def sessions():
    a, b = open_session(), open_session()
    yield a, b
    a.close()
    b.close()


def _runner(session, ks, **kw) -> Runner:
    cfg = RunnerConfig(fsm=fsm.FsmConfig(max_step_retries=1), timeouts=FAST, wait_services_s=10.0, **kw)
    r = Runner(session, ks, cfg)
    r.start()
    return r


def _arm_at_home(session, ks) -> tuple[ArmService, FakeBase]:
    """The real arm service over the recording Kortex fake, standing at the home pose."""
    base = FakeBase(angles_deg=kortex.rad_to_kortex_deg(np.array(rd.NAMED_POSES["home"])))
    arm = ArmService(session, ks, kortex.KortexDriver(base, pb, sleep=lambda s: None))
    arm.start()
    return arm, base


def test_with_only_the_arm_up_setup_and_home_run_then_a_silent_perception_fails_the_machine(sessions):
    server, client = sessions
    ks = KeySpace(f"t{os.getpid()}run{next(_n)}")
    arm, base = _arm_at_home(server, ks)
    states: list[str] = []
    sub = subscribe(client, ks.orchestrator_state, FsmState, lambda m: states.append(m.state))
    runner = _runner(client, ks, required=("arm",))
    try:
        m = runner.run()
    finally:
        runner.close()
        sub.undeclare()
        arm.close()
    assert m.phase == fsm.Phase.FAILED and "INIT/update failed 2 times" in m.detail
    assert "no reply within" in m.detail or "timeout" in m.detail
    assert ("SendGripperCommand" in base.names())  # SETUP opened the gripper through the real arm service
    assert [s for s in dict.fromkeys(states)] == ["IDLE", "SETUP", "HOME", "INIT", "FAILED"]


def test_a_failed_plan_home_is_retried_with_a_doubled_planning_budget(sessions):
    server, client = sessions
    ks = KeySpace(f"t{os.getpid()}run{next(_n)}")
    arm, _base = _arm_at_home(server, ks)
    budgets: list[float] = []

    def refuse(req: PlanRequest) -> PlanReply:  # a planner that never finds a way home
        budgets.append(req.timeout_s)
        return PlanReply(req.request_id, success=False, error=PlanError.TIMEOUT, message="no path")

    planner = serve(server, ks.planner_plan, PlanRequest, refuse)
    # view 0 away from where the arm stands, so the first HOME has to plan
    runner = _runner(client, ks, required=("arm",), plan_timeout_s=0.5,
                     view_offsets_rad=((0.1, 0.0, 0.0, 0.0, 0.0, 0.0),))
    try:
        m = runner.run()
    finally:
        runner.close()
        planner.undeclare()
        arm.close()
    assert m.phase == fsm.Phase.FAILED and "HOME/plan failed 2 times" in m.detail and "no path" in m.detail
    assert budgets == [0.5, 1.0]


def test_commands_start_pause_stop_and_latched_state(sessions):
    server, client = sessions
    ks = KeySpace(f"t{os.getpid()}run{next(_n)}")
    runner = _runner(server, ks, required=(), autostart=False)
    done: list[fsm.Machine] = []
    th = threading.Thread(target=lambda: done.append(runner.run()))
    th.start()
    try:
        time.sleep(0.5)
        latest = fetch_latest(client, ks.orchestrator_state, FsmState, 3.0)
        assert latest is not None and latest.state == "IDLE"
        rep = query(client, ks.orchestrator_command, OrchestratorCommand("stop"), OrchestratorReply, 3.0)
        assert rep.accepted and rep.state == "IDLE"
        th.join(10.0)
        assert done and done[0].phase == fsm.Phase.STOPPED
        latest = fetch_latest(client, ks.orchestrator_state, FsmState, 3.0)
        assert latest is not None and latest.state == "STOPPED"
    finally:
        runner.close()


def test_heartbeats_are_published_while_a_motion_is_in_flight(sessions):
    server, client = sessions
    ks = KeySpace(f"t{os.getpid()}run{next(_n)}")
    runner = _runner(server, ks, required=())
    beats: list[Heartbeat] = []
    sub = subscribe(client, ks.arm_heartbeat, Heartbeat, beats.append)
    try:
        with runner._hb_lock:
            runner._hb_rid = "r-1.0"
        time.sleep(0.6)
        with runner._hb_lock:
            runner._hb_rid = None
        n = len(beats)
        time.sleep(0.4)
        assert n >= 3 and all(b.request_id == "r-1.0" for b in beats)
        assert len(beats) <= n + 1  # none once the motion is over
    finally:
        sub.undeclare()
        runner.close()


def test_a_heartbeat_timeout_must_span_several_periods():
    RunnerConfig(heartbeat_period_s=0.1, heartbeat_timeout_s=0.3)
    with pytest.raises(ValueError, match=r"at least 3 heartbeat periods \(0.3 s\), got 0.2"):
        RunnerConfig(heartbeat_period_s=0.1, heartbeat_timeout_s=0.2)
    with pytest.raises(ValueError, match="heartbeat_period_s: expected > 0 s"):
        RunnerConfig(heartbeat_period_s=0.0)


def test_orchestrator_process_exits_cleanly_on_sigterm_while_waiting(tmp_path):
    rid = f"t{os.getpid()}sig"
    proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "orchestrator", "--robot-id", rid],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(3.0)
    proc.terminate()
    out, _ = proc.communicate(timeout=30)
    assert "waiting for services" in out and proc.returncode in (0, 1), out


def test_orchestrator_process_exits_cleanly_on_sigterm_with_a_query_in_flight(sessions):
    """SIGTERM while the worker thread waits on a query that nobody answers (the arm holds the gripper
    request): the process must still exit with its own status, not die in the interpreter's shutdown while
    that thread is inside zenoh (seen once in test_compose: SIGABRT, "FATAL: exception not rethrown")."""
    a, _ = sessions
    for k in range(2):
        rid = f"t{os.getpid()}inflight{k}"
        ks = KeySpace(rid)
        held: list = []
        got = threading.Event()

        def hold(q, held=held, got=got):  # keep the query, never reply: the querier waits for its timeout
            held.append(q)
            got.set()

        stops: list = []
        ents = [a.declare_queryable(ks.arm_gripper, hold), a.declare_queryable(ks.arm_stop, stops.append)]
        ents += [a.liveliness().declare_token(ks.health(s)) for s in ("camera", "perception", "planner", "arm")]
        proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "orchestrator", "--robot-id", rid],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert got.wait(30.0), "the orchestrator sent no gripper request"
            time.sleep(0.5)
            proc.terminate()
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for e in ents:
                e.undeclare()
            n_stops = len(stops)
            held.clear()
            stops.clear()
        assert proc.returncode in (0, 1) and "FATAL" not in out, (proc.returncode, out[-3000:])
        assert n_stops == 1, f"expected one arm stop request on SIGTERM, got {n_stops}"
        assert "arm stop failed" in out  # it waited for the stop request's reply (none came) before closing
