"""The camera pose in the world from the arm's joint state (for drivers that cannot know it themselves).

``camera_pose_world`` = T_world_camera_color_optical_frame = T_world_base @ FK(q), with the FK
of ``common/robot.py`` (pinocchio, built from ``common/robot_description.py``).

:class:`JointStatePose` subscribes to ``ks.arm_joint_state`` (keep-only-newest) and gives the
pose for the newest joint state, or ``None`` when there is no joint state or it is older than
``max_age_s``: a frame then carries ``camera_pose_world = None`` ("unknown"), never a guess.
"""

from __future__ import annotations

import numpy as np
import zenoh
from pomona.common import frames, robot_description
from pomona.common.keys import KeySpace
from pomona.common.messages import JointState, Pose
from pomona.common.robot import CAMERA_OPTICAL_FRAME, Gen3Lite
from pomona.common.transport import Latest


def camera_pose_world(robot: Gen3Lite, q_rad: np.ndarray, base_pose_world: np.ndarray | None = None) -> Pose:
    """T_world_camera for joint angles ``q_rad`` and the base pose T_world_base (default identity)."""
    return frames.matrix_to_pose(robot.frame_pose_world(q_rad, CAMERA_OPTICAL_FRAME,
                                                        np.eye(4) if base_pose_world is None else base_pose_world))


def joints_in_order(state: JointState) -> np.ndarray:
    """The arm joint angles of ``state`` in description order; raises if a joint is missing."""
    index = {n: i for i, n in enumerate(state.names)}
    missing = [n for n in robot_description.ARM_JOINT_NAMES if n not in index]
    if missing:
        raise ValueError(f"joint state lacks {missing}; has {state.names}")
    return np.array([state.position_rad[index[n]] for n in robot_description.ARM_JOINT_NAMES])


class JointStatePose:
    """Camera pose from the newest arm joint state on zenoh (``None`` when unknown or stale).

    Call it from one thread only (it owns one pinocchio model).
    """

    def __init__(self, session: zenoh.Session, keyspace: KeySpace, *, base_pose_world: np.ndarray | None = None,
                 max_age_s: float = 0.5) -> None:
        self.base_pose_world = None if base_pose_world is None else frames.as_transform(base_pose_world,
                                                                                        "base_pose_world")
        self.max_age_s = max_age_s
        self._robot = Gen3Lite()
        self._latest = Latest(session, keyspace.arm_joint_state, JointState)

    def __call__(self) -> Pose | None:
        state = self._latest.get()
        if state is None or self._latest.age_s() > self.max_age_s:
            return None
        return camera_pose_world(self._robot, joints_in_order(state), self.base_pose_world)

    def close(self) -> None:
        self._latest.undeclare()
