"""The arm service with the sim driver, against the real twin: both as their own processes."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from pomona.common import robot_description as rd
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    ExecuteReply,
    ExecuteRequest,
    ExecuteStatus,
    GripperCommand,
    GripperReply,
    JointState,
    SimRequest,
    SimState,
    StopReply,
    StopRequest,
)
from pomona.common.transport import Latest, LivenessWatcher, open_session, query
from pomona.services.arm.drivers.sim import gripper_motion_s, split_trajectory
from traj_helpers import cosine_trajectory


def test_split_trajectory_keeps_every_sample_and_the_timing():
    q0 = np.array(rd.NAMED_POSES["home"])
    traj = cosine_trajectory(q0, q0 + 0.3, n=101)
    pieces = split_trajectory(traj, 0.25)
    assert len(pieces) > 3
    assert sum(p.duration_s for p in pieces) == pytest.approx(traj.duration_s)
    assert all(p.times_s[0] == 0.0 for p in pieces)
    assert all(p.duration_s >= 0.25 - 1e-12 for p in pieces[:-1])
    for a, b in itertools.pairwise(pieces):
        assert np.array_equal(a.positions_rad[-1], b.positions_rad[0])  # shared boundary sample
    joined = np.concatenate([pieces[0].positions_rad] + [p.positions_rad[1:] for p in pieces[1:]])
    assert np.array_equal(joined, traj.positions_rad)
    assert len(split_trajectory(traj, 100.0)) == 1
    with pytest.raises(ValueError, match="chunk_s"):
        split_trajectory(traj, 0.0)


def test_gripper_motion_time_model():
    assert gripper_motion_s(0.0, 1.0) == pytest.approx(rd.GRIPPER_CLOSED_Q / rd.GRIPPER_SPEED_RAD_S)
    assert gripper_motion_s(0.5, 0.5) == 0.0


@pytest.fixture(scope="module")
def twin_and_arm(tmp_path_factory):
    rid = f"t{os.getpid()}armsim"
    env = dict(os.environ, POMONA_ROBOT_ID=rid, MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"))
    logs = tmp_path_factory.mktemp("armsim")
    procs = []
    for name, args in (("sim", ["sim", "--seed", "3", "--no-reachability"]),
                       ("arm", ["arm", "--driver", "sim", "--time-factor", "1", "--chunk-s", "0.1"])):
        fh = (logs / f"{name}.log").open("w")
        procs.append(subprocess.Popen([sys.executable, "-m", "pomona.cli", *args, "--robot-id", rid], env=env,
                                      stdout=fh, stderr=subprocess.STDOUT))
    s = open_session()
    ks = KeySpace(rid)
    w = LivenessWatcher(s, ks)
    try:
        w.wait_for(["sim", "arm"], 120.0)
        yield s, ks
    finally:
        w.undeclare()
        for p in procs:
            p.terminate()
        codes = [p.wait(20) for p in procs]
        s.close()
        assert codes == [0, 0], f"unclean exit {codes}; logs in {logs}"


@pytest.mark.slow
def test_sim_arm_executes_in_the_twin_and_reports_state(twin_and_arm):
    s, ks = twin_and_arm
    twin = query(s, ks.sim_state, SimRequest(action="state"), SimState, 10.0)
    joints = Latest(s, ks.arm_joint_state, JointState)
    try:
        q0 = joints.wait(5.0).position_rad
        assert q0 == pytest.approx(twin.joints_rad[:6], abs=1e-9)  # the arm starts where the twin's arm is
        target = q0 + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.1])
        rep = query(s, ks.arm_execute, ExecuteRequest("a1", cosine_trajectory(q0, target, n=30)), ExecuteReply, 30.0)
        assert rep.status == ExecuteStatus.SUCCEEDED, rep.message
        assert rep.duration_s == pytest.approx(cosine_trajectory(q0, target, n=30).duration_s)
        after = query(s, ks.sim_state, SimRequest(action="state"), SimState, 10.0)
        assert after.joints_rad[:6] == pytest.approx(target, abs=1e-9)
        assert rep.final_state.position_rad == pytest.approx(target, abs=1e-9)
        # refused: starts where the arm is not
        rep = query(s, ks.arm_execute, ExecuteRequest("a2", cosine_trajectory(q0, target)), ExecuteReply, 30.0)
        assert rep.status == ExecuteStatus.REFUSED and "start_mismatch" in rep.message
    finally:
        joints.undeclare()


@pytest.mark.slow
def test_sim_arm_stop_takes_effect_within_a_chunk(twin_and_arm):
    s, ks = twin_and_arm
    q0 = query(s, ks.sim_state, SimRequest(action="state"), SimState, 10.0).joints_rad[:6]
    d = -0.8 if q0[5] > 0 else 0.8  # towards the middle of joint_6's range
    target = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, d])
    traj = cosine_trajectory(q0, target)  # ~1 s in real time
    out: dict[str, ExecuteReply] = {}
    th = threading.Thread(target=lambda: out.setdefault("r", query(s, ks.arm_execute, ExecuteRequest("long", traj),
                                                                   ExecuteReply, 30.0)))
    th.start()
    time.sleep(0.4)
    stop = query(s, ks.arm_stop, StopRequest("test"), StopReply, 5.0)
    th.join(10.0)
    assert stop.stopped
    assert out["r"].status == ExecuteStatus.ABORTED and out["r"].message == "stopped: test"
    q = query(s, ks.sim_state, SimRequest(action="state"), SimState, 10.0).joints_rad[:6]
    assert 0.0 < (q[5] - q0[5]) / d < 1.0 - 1e-3  # it stopped part-way
    assert out["r"].duration_s < traj.duration_s


@pytest.mark.slow
def test_sim_gripper_close_and_open(twin_and_arm):
    s, ks = twin_and_arm
    rep = query(s, ks.arm_gripper, GripperCommand("g1", "close", width_m=0.05), GripperReply, 10.0)
    assert rep.success and rep.state.width_m == pytest.approx(0.05, abs=1e-6) and not rep.state.object_detected
    assert rep.duration_s == pytest.approx(gripper_motion_s(0.0, rd.gripper_position_from_width(0.05)))
    rep = query(s, ks.arm_gripper, GripperCommand("g2", "open"), GripperReply, 10.0)
    assert rep.success and rep.state.width_m == pytest.approx(rd.GRIPPER_OPEN_WIDTH_M)


@pytest.mark.slow
def test_sim_arm_follows_a_reset_of_the_twin(twin_and_arm):
    from pomona.common.messages import SimGroundTruth

    s, ks = twin_and_arm
    q0 = query(s, ks.sim_state, SimRequest(action="state"), SimState, 10.0).joints_rad[:6]
    target = q0 + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    rep = query(s, ks.arm_execute, ExecuteRequest("m", cosine_trajectory(q0, target, n=20)), ExecuteReply, 30.0)
    assert rep.status == ExecuteStatus.SUCCEEDED
    query(s, ks.sim_reset, SimRequest(action="reset", seed=5), SimGroundTruth, 60.0)
    q_reset = query(s, ks.sim_state, SimRequest(action="state"), SimState, 10.0).joints_rad[:6]
    joints = Latest(s, ks.arm_joint_state, JointState)
    try:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            js = joints.get()
            if js is not None and np.allclose(js.position_rad, q_reset, atol=1e-9):
                break
            time.sleep(0.05)
        assert np.allclose(joints.get().position_rad, q_reset, atol=1e-9)
        # and it executes from there at once
        rep = query(s, ks.arm_execute, ExecuteRequest("n", cosine_trajectory(q_reset, q_reset + 0.02, n=10)),
                    ExecuteReply, 30.0)
        assert rep.status == ExecuteStatus.SUCCEEDED, rep.message
    finally:
        joints.undeclare()
