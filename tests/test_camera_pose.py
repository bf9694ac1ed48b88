"""Camera pose in the world from the arm's joint state, for the realsense driver."""

from __future__ import annotations

import itertools
import os
import time

import numpy as np
import pytest
from pomona.common import frames
from pomona.common.keys import KeySpace
from pomona.common.messages import JointState
from pomona.common.robot import Gen3Lite
from pomona.common.robot_description import ARM_JOINT_NAMES
from pomona.common.transport import TypedPublisher, open_session
from pomona.services.camera import fixtures
from pomona.services.camera.drivers.realsense import RealsenseDriver
from pomona.services.camera.pose import JointStatePose, camera_pose_world, joints_in_order

_ids = itertools.count()


def test_camera_pose_is_fk_of_the_optical_frame_placed_by_the_base():
    robot = Gen3Lite()
    q = robot.named_pose("home")
    base = frames.make_transform(frames.rot_z(0.3), (0.1, -0.2, 0.5))
    pose = camera_pose_world(robot, q, base)
    T = frames.pose_to_matrix(pose)
    np.testing.assert_allclose(T, base @ robot.fk(q, "camera_color_optical_frame"), atol=1e-12)
    # optical frame convention: z forward is the gripper approach (+z of tool_frame)
    tool = base @ robot.fk(q, "tool_frame")
    assert float(T[:3, 2] @ tool[:3, 2]) > 0.999


def test_joints_in_order_reorders_and_rejects_missing():
    names = list(reversed(ARM_JOINT_NAMES))
    q = np.arange(6, dtype=float)
    state = JointState(stamp_ns=1, names=names, position_rad=q, velocity_rad_s=np.zeros(6), effort=np.zeros(6))
    np.testing.assert_array_equal(joints_in_order(state), q[::-1])
    short = JointState(stamp_ns=1, names=names[:5], position_rad=q[:5], velocity_rad_s=np.zeros(5),
                       effort=np.zeros(5))
    with pytest.raises(ValueError, match="lacks"):
        joints_in_order(short)


@pytest.mark.slow
def test_realsense_frames_carry_the_pose_of_the_latest_joint_state(tmp_path):
    pytest.importorskip("pyrealsense2")
    rec = fixtures.write_sdk_recording(tmp_path / "r.db3", count=3)
    ks = KeySpace(f"tpose{os.getpid()}n{next(_ids)}")
    session = open_session()
    pose_source = JointStatePose(session, ks, max_age_s=1.0)
    pub = TypedPublisher(session, ks.arm_joint_state, JointState)
    robot = Gen3Lite()
    q = robot.named_pose("home")
    try:
        drv = RealsenseDriver(device_file=str(rec.path), pose_source=pose_source)
        with drv:
            first = drv.read(2.0)
            assert first.camera_pose_world is None, "no joint state yet: the pose is unknown (None)"
            deadline = time.monotonic() + 5.0
            while pose_source() is None and time.monotonic() < deadline:
                pub.put(JointState(stamp_ns=time.time_ns(), names=list(ARM_JOINT_NAMES), position_rad=q,
                                   velocity_rad_s=np.zeros(6), effort=np.zeros(6)))
                time.sleep(0.05)
            second = drv.read(2.0)
        assert second.camera_pose_world == camera_pose_world(robot, q)
        time.sleep(1.1)
        assert pose_source() is None, "a stale joint state gives no pose"
    finally:
        pub.undeclare()
        pose_source.close()
        session.close()
