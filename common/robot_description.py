"""The Kinova Gen3 Lite (6-DOF) with its 2-finger gripper and a wrist RealSense D435i, as plain data.

Every number comes from ``../shared/reference/kinova-gen3-lite-facts.md`` (section in
brackets), except the camera mount, which that file gives only as an engineering
suggestion (section 4) and which is our choice. Units: m, rad, rad/s, rad/s^2.
Joint origins follow URDF conventions: xyz and fixed-axis rpy in the parent link frame,
rotation axis +z of the child frame.

The pinocchio model (``robot.py``) and the twin's MuJoCo model are both built from this
module, so the planner, perception and the simulator agree on one description.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointSpec:
    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    acceleration_rad_s2: float
    effort: float


@dataclass(frozen=True)
class FixedFrameSpec:
    name: str
    parent: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]


@dataclass(frozen=True)
class CapsuleSpec:
    """A capsule enclosing every vertex of a link's mesh (facts section 2), endpoints in the link frame."""

    link: str
    radius_m: float
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]


@dataclass(frozen=True)
class BoxSpec:
    link: str
    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


# [1a] origins and current limits; [1e] accelerations: ros2 MoveIt max_acceleration (R2M).
ARM_JOINTS: tuple[JointSpec, ...] = (
    JointSpec("joint_1", "base_link", "shoulder_link", (0.0, 0.0, 0.12825), (0.0, 0.0, 0.0), -2.68, 2.68, 1.6, 0.86, 10.0),
    JointSpec("joint_2", "shoulder_link", "arm_link", (0.0, -0.03, 0.115), (1.5708, 0.0, 0.0), -2.61, 2.61, 1.6, 0.43, 14.0),
    JointSpec("joint_3", "arm_link", "forearm_link", (0.0, 0.28, 0.0), (-3.1416, 0.0, 0.0), -2.61, 2.61, 1.6, 0.34, 10.0),
    JointSpec("joint_4", "forearm_link", "lower_wrist_link", (0.0, -0.14, 0.02), (1.5708, 0.0, 0.0), -2.60, 2.60, 1.6, 0.86, 7.0),
    JointSpec("joint_5", "lower_wrist_link", "upper_wrist_link", (0.0285, 0.0, 0.105), (0.0, 1.5708, 0.0), -2.53, 2.53, 1.6, 8.6, 7.0),
    JointSpec("joint_6", "upper_wrist_link", "end_effector_link", (-0.105, 0.0, 0.0285), (0.0, -1.5708, 0.0), -2.60, 2.60, 3.2, 8.6, 7.0),
)
ARM_JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in ARM_JOINTS)

# [1b] fixed frames after the last joint, and our camera mount ([4], an engineering choice):
# the D435i sits on the +x face of gripper_base_link, 0.055 m off the axis, clear of the
# finger sweep (|x| <= 0.012 m), looking along +z (the approach direction).
# camera_color_optical_frame: z forward (= gripper +z), x right (= gripper +y), y down (= gripper -x).
FIXED_FRAMES: tuple[FixedFrameSpec, ...] = (
    FixedFrameSpec("dummy_link", "end_effector_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    FixedFrameSpec("gripper_base_link", "dummy_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    FixedFrameSpec("tool_frame", "dummy_link", (0.0, 0.0, 0.130), (0.0, 0.0, 1.57079632679)),
    FixedFrameSpec("camera_link", "gripper_base_link", (0.055, 0.0, 0.035), (0.0, 0.0, 0.0)),
    FixedFrameSpec("camera_color_optical_frame", "camera_link", (0.0, 0.0, 0.0125), (0.0, 0.0, math.pi / 2)),
)

# [2] capsules enclosing each mesh (link frame).
CAPSULES: tuple[CapsuleSpec, ...] = (
    CapsuleSpec("base_link", 0.0421, (-0.0012, 0.0022, 0.0020), (-0.0012, 0.0022, 0.1274)),
    CapsuleSpec("shoulder_link", 0.0439, (0.0, -0.0105, 0.1188), (-0.0005, -0.0038, 0.0075)),
    CapsuleSpec("arm_link", 0.0433, (0.0, 0.0, 0.0184), (0.0, 0.28, 0.0184)),
    CapsuleSpec("forearm_link", 0.0428, (0.0, 0.0007, 0.0170), (-0.0004, -0.1149, 0.0177)),
    CapsuleSpec("lower_wrist_link", 0.0372, (0.0104, 0.0, 0.1075), (0.0036, -0.0001, 0.0085)),
    CapsuleSpec("upper_wrist_link", 0.0370, (0.0044, 0.0, 0.0173), (-0.1136, 0.0004, 0.0278)),
)

# [2] "a box fits better" for the gripper body; bbox (-0.033,-0.0447,0.0003)..(0.033,0.0447,0.0776).
# The fingers are modelled as one envelope box per side in gripper_base_link, sized to the
# whole-gripper envelope [2]: open y +-0.0925, z up to 0.141; the box is placed by the twin
# and the planner from the current opening. The camera body is the D435 box [4].
GRIPPER_BODY_BOX = BoxSpec("gripper_base_link", (0.0, 0.0, 0.03895), (0.033, 0.0447, 0.03865))
CAMERA_BOX = BoxSpec("camera_link", (0.0, 0.0, 0.0), (0.0125, 0.045, 0.012525))
FINGER_HALF_THICKNESS_M = 0.012  # fingers stay within |x| <= 0.012 m of the gripper axis [4]
FINGER_Z_RANGE_M = (0.0776, 0.141)  # from the top of the gripper body to the open fingertips [2]

# [1d] opening width between the distal pads.
GRIPPER_OPEN_WIDTH_M = 0.1116
GRIPPER_CLOSED_WIDTH_M = 0.0
GRIPPER_HALF_WIDTH_R_TO_WIDTH = ((0.0, 0.1116), (0.5, 0.0665), (1.0, 0.0))  # Kortex r -> width (nonlinear)
# [1d] full table computed from the meshes (variant A, R2U mimic), one row per Kortex r:
# (r, q_rad, distal gap m, finger/gripper envelope half-width in y m, max fingertip z m), in gripper_base_link.
GRIPPER_OPENING_TABLE: tuple[tuple[float, float, float, float, float], ...] = (
    (0.0, 0.000, 0.1116, 0.0925, 0.1411),
    (0.2, 0.162, 0.0946, 0.0775, 0.1528),
    (0.4, 0.324, 0.0760, 0.0599, 0.1607),
    (0.5, 0.405, 0.0665, 0.0511, 0.1630),
    (0.6, 0.486, 0.0570, 0.0503, 0.1643),
    (0.8, 0.648, 0.0318, 0.0492, 0.1633),
    (0.9, 0.729, 0.0125, 0.0486, 0.1616),
    (1.0, 0.810, 0.0000, 0.0478, 0.1589),
)
FINGER_ROOT_Y_M = 0.0305  # |y| of the finger bottom joints in gripper_base_link [1d]
GRIPPER_SPEED_RAD_S = 0.6
GRIPPER_CLOSED_Q = 0.81  # q = 0.81 * r for right_finger_bottom_joint

# [1a] SRDF-style pairs that never need checking (adjacent links and the gripper on the wrist).
DISABLED_COLLISION_PAIRS: tuple[tuple[str, str], ...] = (
    ("base_link", "shoulder_link"),
    ("shoulder_link", "arm_link"),
    ("arm_link", "forearm_link"),
    ("forearm_link", "lower_wrist_link"),
    ("forearm_link", "upper_wrist_link"),
    ("lower_wrist_link", "upper_wrist_link"),
    ("upper_wrist_link", "gripper_base_link"),
    ("lower_wrist_link", "gripper_base_link"),
)

# Named poses [6, named_poses_ros1].
NAMED_POSES: dict[str, tuple[float, ...]] = {
    "home": (0.0, -0.28, 1.309, 0.0, -1.047, 0.0),
    "retract": (-0.0522, 0.3664, 2.53, -1.536, -0.6981, -1.5184),
    "vertical": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
}

REACH_M = 0.7624  # joint_2 origin to tool_frame, stretched [1c]


def lower_limits_rad() -> np.ndarray:
    return np.array([j.lower_rad for j in ARM_JOINTS])


def upper_limits_rad() -> np.ndarray:
    return np.array([j.upper_rad for j in ARM_JOINTS])


def velocity_limits_rad_s() -> np.ndarray:
    return np.array([j.velocity_rad_s for j in ARM_JOINTS])


def acceleration_limits_rad_s2() -> np.ndarray:
    return np.array([j.acceleration_rad_s2 for j in ARM_JOINTS])


def gripper_width_from_position(r: float) -> float:
    """Kortex gripper position r in [0, 1] (0 = open) to fingertip distance, piecewise linear in
    :data:`GRIPPER_OPENING_TABLE`."""
    if not 0.0 <= r <= 1.0:
        raise ValueError(f"gripper position must be in [0, 1], got {r}")
    xs = [row[0] for row in GRIPPER_OPENING_TABLE]
    ys = [row[2] for row in GRIPPER_OPENING_TABLE]
    return float(np.interp(r, xs, ys))


def gripper_position_from_width(width_m: float) -> float:
    """Inverse of :func:`gripper_width_from_position`, clamped to the reachable widths."""
    xs = [row[0] for row in GRIPPER_OPENING_TABLE]
    ys = [row[2] for row in GRIPPER_OPENING_TABLE]
    w = min(max(width_m, GRIPPER_CLOSED_WIDTH_M), GRIPPER_OPEN_WIDTH_M)
    return float(np.interp(w, ys[::-1], xs[::-1]))
