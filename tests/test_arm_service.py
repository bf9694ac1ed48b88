"""The arm service's zenoh shell over real sessions on loopback, with the kortex driver on a
recording fake of Kinova's BaseClient (no robot here): execute, refusals, one motion at a time,
stop, heartbeat watchdog, gripper, state publishing, bad requests."""

from __future__ import annotations

import itertools
import os
import threading
import time

import numpy as np
import pytest
from kortex_fake import FakeBase, pb, wait_until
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
from pomona.common.transport import Latest, RemoteError, TypedPublisher, open_session, query
from pomona.services.arm.drivers import kortex
from pomona.services.arm.service import ArmService
from traj_helpers import cosine_trajectory

HOME = np.array(rd.NAMED_POSES["home"])
_n = itertools.count()


@pytest.fixture(scope="module")
def sessions():
    a, b = open_session(), open_session()
    yield a, b
    a.close()
    b.close()


@pytest.fixture
def arm(sessions):
    server, client = sessions
    ks = KeySpace(f"t{os.getpid()}arm{next(_n)}")
    base = FakeBase(angles_deg=kortex.rad_to_kortex_deg(HOME), time_scale=0.0)
    svc = ArmService(server, ks, kortex.KortexDriver(base, pb, sleep=lambda s: None), rate_hz=50)
    svc.start()
    time.sleep(0.3)
    yield svc, base, client, ks
    svc.close()


def _exec(client, ks, traj, rid="r1", hb=0.0, timeout=10.0) -> ExecuteReply:
    return query(client, ks.arm_execute, ExecuteRequest(rid, traj, heartbeat_timeout_s=hb), ExecuteReply, timeout)


def test_execute_succeeds_and_state_is_published(arm):
    _svc, _base, client, ks = arm
    joints = Latest(client, ks.arm_joint_state, JointState)
    grip = Latest(client, ks.arm_gripper_state, GripperState)
    try:
        first = joints.wait(3.0)
        assert first.names == list(rd.ARM_JOINT_NAMES) and first.position_rad == pytest.approx(HOME, abs=1e-9)
        target = HOME + np.array([0.2, 0.1, -0.1, 0.3, 0.2, 0.5])
        rep = _exec(client, ks, cosine_trajectory(HOME, target))
        assert rep.status == ExecuteStatus.SUCCEEDED and rep.request_id == "r1"
        assert rep.final_state.position_rad == pytest.approx(target, abs=1e-9)
        n = joints.count
        assert wait_until(lambda: joints.count >= n + 5)
        assert joints.get().position_rad == pytest.approx(target, abs=1e-9)
        assert grip.wait(2.0).width_m == pytest.approx(rd.GRIPPER_OPEN_WIDTH_M)
    finally:
        joints.undeclare()
        grip.undeclare()


def test_unsafe_trajectories_are_refused_with_the_reason_and_the_arm_does_not_move(arm):
    _svc, base, client, ks = arm
    far = cosine_trajectory(HOME + 0.2, HOME + 0.3)
    rep = _exec(client, ks, far)
    assert rep.status == ExecuteStatus.REFUSED and rep.message.startswith("start_mismatch")
    q1 = HOME.copy()
    q1[0] = 3.0
    rep = _exec(client, ks, cosine_trajectory(HOME, q1))
    assert rep.status == ExecuteStatus.REFUSED and "position_limit: joint_1" in rep.message
    fast = cosine_trajectory(HOME, HOME + 0.5, duration_s=0.2)
    rep = _exec(client, ks, fast)
    assert rep.status == ExecuteStatus.REFUSED and "limit" in rep.message
    assert "ExecuteWaypointTrajectory" not in base.names()


def test_a_bad_request_gets_an_error_reply_and_the_service_keeps_serving(arm):
    _svc, _base, client, ks = arm
    with pytest.raises(RemoteError, match="bad_request"):
        query(client, ks.arm_execute, StopRequest("not an execute request"), ExecuteReply, 3.0)
    rep = _exec(client, ks, cosine_trajectory(HOME, HOME + 0.1))
    assert rep.status == ExecuteStatus.SUCCEEDED


def test_never_two_motions_at_once_and_stop_aborts_the_running_one(arm):
    _svc, base, client, ks = arm
    base.time_scale = 1.0  # real time: the 2.5 s motion is still running when the others arrive
    long = cosine_trajectory(HOME, HOME + np.array([0, 0, 0, 1.0, 0, 0]))  # 2.5 s
    replies: dict[str, ExecuteReply] = {}
    t = threading.Thread(target=lambda: replies.setdefault("long", _exec(client, ks, long, rid="long")))
    t.start()
    assert wait_until(lambda: "ExecuteWaypointTrajectory" in base.names())
    second = _exec(client, ks, cosine_trajectory(HOME, HOME + 0.1), rid="second")
    assert second.status == ExecuteStatus.REFUSED and "busy: trajectory 'long' is executing" in second.message
    stop = query(client, ks.arm_stop, StopRequest("operator"), StopReply, 3.0)
    assert stop.stopped and "long" in stop.message
    t.join(5.0)
    assert replies["long"].status == ExecuteStatus.ABORTED and replies["long"].message == "stopped: operator"
    assert "Stop" in base.names()
    # the slot is free again and the stop flag was reset for the next motion
    base.time_scale = 0.0
    assert _exec(client, ks, cosine_trajectory(HOME, HOME + 0.1), rid="after").status == ExecuteStatus.SUCCEEDED


def test_stop_when_idle(arm):
    _svc, _base, client, ks = arm
    rep = query(client, ks.arm_stop, StopRequest(""), StopReply, 3.0)
    assert rep.stopped and rep.message == "nothing was executing"


def test_heartbeat_watchdog_stops_a_motion_whose_caller_went_silent(arm):
    _svc, base, client, ks = arm
    base.time_scale = 1.0
    traj = cosine_trajectory(HOME, HOME + np.array([0, 0, 0, 1.0, 0, 0]))  # 2.5 s
    rep = _exec(client, ks, traj, rid="hb1", hb=0.3)
    assert rep.status == ExecuteStatus.ABORTED and "no heartbeat for" in rep.message


def test_heartbeats_keep_a_motion_going(arm):
    _svc, base, client, ks = arm
    base.time_scale = 1.0
    traj = cosine_trajectory(HOME, HOME + np.array([0, 0, 0, 0.3, 0, 0]))  # 1.4 s
    pub = TypedPublisher(client, ks.arm_heartbeat, Heartbeat)
    alive = threading.Event()

    def beat():
        while not alive.is_set():
            pub.put(Heartbeat("test", time.time_ns(), "hb2"))
            time.sleep(0.05)

    th = threading.Thread(target=beat)
    th.start()
    try:
        rep = _exec(client, ks, traj, rid="hb2", hb=0.5)
    finally:
        alive.set()
        th.join()
        pub.undeclare()
    assert rep.status == ExecuteStatus.SUCCEEDED, rep.message


def test_gripper_queries(arm):
    _svc, _base, client, ks = arm
    rep = query(client, ks.arm_gripper, GripperCommand("g1", "close", width_m=0.07), GripperReply, 5.0)
    assert rep.success and rep.state.position == pytest.approx(rd.gripper_position_from_width(0.07))
    rep = query(client, ks.arm_gripper, GripperCommand("g2", "open"), GripperReply, 5.0)
    assert rep.success and rep.state.width_m == pytest.approx(rd.GRIPPER_OPEN_WIDTH_M)
    rep = query(client, ks.arm_gripper, GripperCommand("g3", "close", width_m=0.5), GripperReply, 5.0)
    assert not rep.success and "width_m must be in" in rep.message
    with pytest.raises(RemoteError, match="bad_request"):
        query(client, ks.arm_gripper, StopRequest(), GripperReply, 3.0)
