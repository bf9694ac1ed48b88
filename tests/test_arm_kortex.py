"""The kortex driver against a recording fake of Kinova's BaseClient: conversions and sequencing.

The kortex driver has NOT run on a real Gen3 Lite; these tests check what we send and when.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from kortex_fake import FakeBase, pb
from pomona.common import robot_description as rd
from pomona.common.messages import ExecuteStatus
from pomona.services.arm.drivers import kortex
from pomona.services.arm.drivers.base import DriverError
from traj_helpers import cosine_trajectory

HOME = np.array(rd.NAMED_POSES["home"])


def test_rad_to_kortex_degrees_matches_kinovas_lite_example_pose():
    # Kinova's waypoint example for the Gen3 lite uses (0, 344, 75, 360, 300, 0) degrees
    q = np.radians([0.0, -16.0, 75.0, 0.0, -60.0, 0.0])
    assert kortex.rad_to_kortex_deg(q) == pytest.approx([0.0, 344.0, 75.0, 0.0, 300.0, 0.0])
    assert kortex.kortex_deg_to_rad(np.array([0.0, 344.0, 75.0, 360.0, 300.0, 0.0])) == pytest.approx(q, abs=1e-12)


@given(st.lists(st.floats(-math.pi + 1e-6, math.pi), min_size=6, max_size=6))
def test_degree_conversion_round_trips(q):
    q = np.array(q)
    d = kortex.rad_to_kortex_deg(q)
    assert ((d >= 0) & (d < 360)).all()
    assert kortex.kortex_deg_to_rad(d) == pytest.approx(q, abs=1e-9)


def test_waypoints_skip_the_start_and_carry_interval_durations():
    traj = cosine_trajectory(HOME, HOME + 0.2, n=11)
    wps = kortex.trajectory_to_waypoints(traj, min_interval_s=0.0)
    assert len(wps) == 10
    dt = np.diff(traj.times_s)
    assert [w.duration_s for w in wps] == pytest.approx(dt)
    assert sum(w.duration_s for w in wps) == pytest.approx(traj.duration_s)
    assert wps[-1].angles_deg == pytest.approx(kortex.rad_to_kortex_deg(HOME + 0.2))


def test_waypoints_are_thinned_but_keep_the_end_and_the_total_time():
    traj = cosine_trajectory(HOME, HOME + 0.5, n=1000)
    wps = kortex.trajectory_to_waypoints(traj, max_waypoints=50)
    assert len(wps) <= 50
    assert sum(w.duration_s for w in wps) == pytest.approx(traj.duration_s)
    assert wps[-1].angles_deg == pytest.approx(kortex.rad_to_kortex_deg(HOME + 0.5))
    assert min(w.duration_s for w in wps) >= 0.02 - 1e-12


def test_waypoint_list_message_fields():
    wl = kortex.build_waypoint_list(pb, [kortex.Waypoint((1.0, 2, 3, 4, 5, 6), 0.5)])
    assert wl.duration == 0.0 and wl.use_optimal_blending is False
    w = wl.waypoints[0]
    assert list(w.angular_waypoint.angles) == [1.0, 2, 3, 4, 5, 6] and w.angular_waypoint.duration == 0.5


def test_execute_sequence_validate_subscribe_execute_wait_unsubscribe():
    base = FakeBase(angles_deg=kortex.rad_to_kortex_deg(HOME))
    drv = kortex.KortexDriver(base, pb)
    traj = cosine_trajectory(HOME, HOME + 0.3, n=30)
    res = drv.execute(traj, lambda: None)
    assert res.status == ExecuteStatus.SUCCEEDED
    assert base.names() == ["ValidateWaypointList", "OnNotificationActionTopic", "ExecuteWaypointTrajectory",
                            "Unsubscribe"]
    sent = base.calls[0][1]
    assert sent is base.calls[2][1]  # the validated list is the executed list
    assert res.final_rad == pytest.approx(HOME + 0.3, abs=1e-9)
    assert drv.read_joints().position_rad == pytest.approx(HOME + 0.3, abs=1e-9)


def test_validation_errors_refuse_without_executing():
    base = FakeBase(angles_deg=kortex.rad_to_kortex_deg(HOME))
    base.validation_errors = ["JOINT_POSITION_LIMIT on actuator 3"]
    res = kortex.KortexDriver(base, pb).execute(cosine_trajectory(HOME, HOME + 0.1), lambda: None)
    assert res.status == ExecuteStatus.REFUSED and "JOINT_POSITION_LIMIT" in res.message
    assert "ExecuteWaypointTrajectory" not in base.names()


def test_action_abort_is_reported():
    base = FakeBase(angles_deg=kortex.rad_to_kortex_deg(HOME))
    base.abort_next = True
    res = kortex.KortexDriver(base, pb).execute(cosine_trajectory(HOME, HOME + 0.1), lambda: None)
    assert res.status == ExecuteStatus.ABORTED and "ACTION_ABORT" in res.message
    assert base.names()[-1] == "Unsubscribe"


def test_a_stop_during_the_motion_calls_base_stop():
    base = FakeBase(angles_deg=kortex.rad_to_kortex_deg(HOME), time_scale=10.0)  # a long motion
    drv = kortex.KortexDriver(base, pb)
    flag = threading.Event()
    threading.Timer(0.1, flag.set).start()
    res = drv.execute(cosine_trajectory(HOME, HOME + 0.3), lambda: "operator" if flag.is_set() else None)
    assert res.status == ExecuteStatus.ABORTED and res.message == "stopped: operator"
    assert base.names() == ["ValidateWaypointList", "OnNotificationActionTopic", "ExecuteWaypointTrajectory",
                            "Stop", "Unsubscribe"]
    assert res.final_rad == pytest.approx(HOME, abs=1e-9)  # stopped before it got anywhere


def test_gripper_open_close_positions_and_feedback():
    base = FakeBase()
    drv = kortex.KortexDriver(base, pb, sleep=lambda s: None)
    r = drv.gripper("close")
    cmd = base.calls[0][1]
    assert cmd.mode == pb.GRIPPER_POSITION and cmd.gripper.finger[0].finger_identifier == 1
    assert cmd.gripper.finger[0].value == 1.0
    assert r.success and r.reading.position == 1.0 and r.reading.width_m == 0.0 and not r.reading.object_detected
    assert ("GetMeasuredGripperMovement", pb.GRIPPER_POSITION) in base.calls
    r = drv.gripper("open")
    sends = [c[1] for c in base.calls if c[0] == "SendGripperCommand"]
    assert len(sends) == 2 and sends[1].gripper.finger[0].value == 0.0
    assert r.success and r.reading.width_m == pytest.approx(rd.GRIPPER_OPEN_WIDTH_M)


def test_close_to_a_width_and_detect_an_object_that_stops_the_fingers():
    base = FakeBase(object_at=0.3)  # an apple blocks the fingers at position 0.3
    drv = kortex.KortexDriver(base, pb, sleep=lambda s: None)
    r = drv.gripper("close", width_m=0.02)
    target = base.calls[0][1].gripper.finger[0].value
    assert target == pytest.approx(rd.gripper_position_from_width(0.02))
    assert r.success and r.reading.object_detected and "object between the fingers" in r.message
    assert drv.read_gripper().object_detected


def test_gripper_command_refuses_out_of_range():
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        kortex.gripper_command(pb, 1.5)
    with pytest.raises(ValueError, match="open' or 'close"):
        kortex.KortexDriver(FakeBase(), pb).gripper("squeeze")


def test_missing_sdk_is_a_clear_error():
    pytest.importorskip("pytest")  # always available; documents that kortex_api is absent here
    try:
        import kortex_api  # noqa: F401
    except ImportError:
        with pytest.raises(DriverError, match="kortex_api wheel"):
            kortex.connect("192.0.2.1")
    else:  # pragma: no cover - only with Kinova's wheel installed
        pytest.skip("kortex_api is installed")
