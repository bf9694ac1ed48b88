"""`pomona sim` as its own process: every @sim key answered with its schema; bad requests get clear errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    ARM_JOINT_NAMES,
    JointTrajectory,
    SimExecuteReply,
    SimExecuteRequest,
    SimGripperReply,
    SimGripperRequest,
    SimGroundTruth,
    SimRenderReply,
    SimRequest,
    SimState,
)
from pomona.common.transport import LivenessWatcher, RemoteError, open_session, query

SIMPLE = Path(__file__).parent / "data" / "sim_simple_row.json"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def twin():
    robot_id = f"tsim{os.getpid()}"
    env = dict(os.environ, MUJOCO_GL="osmesa")
    proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "sim", "--scene", str(SIMPLE), "--robot-id", robot_id],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    session = open_session()
    ks = KeySpace(robot_id)
    watcher = LivenessWatcher(session, ks)
    try:
        watcher.wait_for(["sim"], 60.0)
        yield session, ks, proc
    finally:
        watcher.undeclare()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
        session.close()


def test_state_render_ground_truth(twin):
    session, ks, _ = twin
    st = query(session, ks.sim_state, SimRequest(action="state"), SimState, 10)
    assert st.scene_id == "simple_row" and st.joints_rad.shape == (6,)
    assert st.gripper_width_m == pytest.approx(0.1116) and st.grasped_apple_id is None
    r = query(session, ks.sim_render, SimRequest(action="render", with_labels=True), SimRenderReply, 20)
    f = r.frame
    assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640) and f.depth.dtype == np.uint16
    assert f.intrinsics.fx == pytest.approx(615.0) and f.frame_id == "camera_color_optical_frame"
    assert f.camera_pose_world is not None and f.source == "sim"
    assert r.class_id.shape == (480, 640) and set(np.unique(r.instance_id)) == {-1, 0, 1}
    r2 = query(session, ks.sim_render, SimRequest(action="render"), SimRenderReply, 20)
    assert r2.frame.seq == f.seq + 1 and r2.class_id is None
    gt = query(session, ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth, 10)
    assert [(a.apple_id, a.reachable) for a in gt.apples] == [(0, True), (1, False)]


def test_execute_and_gripper(twin):
    session, ks, _ = twin
    q0 = query(session, ks.sim_state, SimRequest(action="state"), SimState, 10).joints_rad
    q1 = q0 + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.1])
    tr = JointTrajectory("t", list(ARM_JOINT_NAMES), np.array([0.0, 0.5, 1.0]), np.stack([q0, (q0 + q1) / 2, q1]),
                         np.zeros((3, 6)), np.zeros((3, 6)))
    rep = query(session, ks.sim_execute, SimExecuteRequest(trajectory=tr), SimExecuteReply, 30)
    assert rep.success and np.allclose(rep.final_joints_rad, q1) and rep.sim_duration_s == pytest.approx(1.0)
    again = query(session, ks.sim_execute, SimExecuteRequest(trajectory=tr), SimExecuteReply, 30)
    assert not again.success and "starts" in again.message  # q0 is no longer the current state
    g = query(session, ks.sim_gripper, SimGripperRequest(action="close", width_m=0.02), SimGripperReply, 10)
    assert g.success and g.width_m == pytest.approx(0.02) and g.grasped_apple_id is None
    st = query(session, ks.sim_state, SimRequest(action="state"), SimState, 10)
    assert np.allclose(st.joints_rad, q1) and st.gripper_width_m == pytest.approx(0.02) and st.sim_time_s >= 1.0
    g = query(session, ks.sim_gripper, SimGripperRequest(action="open"), SimGripperReply, 10)
    assert g.width_m == pytest.approx(0.1116)


def test_bad_requests_get_error_replies(twin):
    session, ks, proc = twin
    with pytest.raises(RemoteError, match="bad_request"):  # wrong schema on the key
        query(session, ks.sim_render, SimState(sim_time_s=0.0, joints_rad=np.zeros(6)), SimRenderReply, 10)
    with pytest.raises(RemoteError, match="action must be 'render'"):
        query(session, ks.sim_render, SimRequest(action="explode"), SimRenderReply, 10)
    with pytest.raises(RemoteError, match="open' or 'close"):
        query(session, ks.sim_gripper, SimGripperRequest(action="squeeze"), SimGripperReply, 10)
    with pytest.raises(RemoteError, match="scene_json"):
        query(session, ks.sim_reset, SimRequest(action="reset", scene_json="{}"), SimGroundTruth, 10)
    assert proc.poll() is None  # still serving
    assert query(session, ks.sim_state, SimRequest(action="state"), SimState, 10).scene_id == "simple_row"


def test_reset_then_stop(twin):
    session, ks, proc = twin
    gt = query(session, ks.sim_reset, SimRequest(action="reset", seed=3), SimGroundTruth, 60)
    assert gt.scene_id == "seed3" and gt.seed == 3 and len(gt.apples) > 10
    assert 0 < sum(a.reachable for a in gt.apples) < len(gt.apples)
    st = query(session, ks.sim_state, SimRequest(action="state"), SimState, 10)
    assert st.scene_id == "seed3" and st.sim_time_s == 0.0
    proc.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    assert proc.wait(15) == 0
    assert time.monotonic() - t0 < 10
