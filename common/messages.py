"""Every message that crosses a process boundary, in one place.

Each schema is a dataclass registered with :func:`codec.register`; it is encoded and
decoded generically by ``codec`` (msgpack; numpy arrays as dtype + shape + raw bytes).
Units and frames are in the field names: ``_m`` metres, ``_rad`` radians, ``_s`` seconds,
``_ns`` nanoseconds since the Unix epoch, ``_world`` expressed in the ``world`` frame.
Quaternions are ``(x, y, z, w)`` on the wire (see docs/FRAMES.md).

A schema checks its own invariants in ``__post_init__`` (raising ``ValueError``), so an
inconsistent message can be neither built nor decoded.
"""

from __future__ import annotations

import enum

import numpy as np

from .codec import Message, MessageError, array_field, register

__all__ = ["MessageError"]

ARM_JOINT_NAMES: tuple[str, ...] = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")


class PixelClass(enum.IntEnum):
    """Semantic classes of the segmentation and the labeled point cloud."""

    LEAVES = 0  # leaves and everything else: a soft obstacle
    APPLE = 1
    BRANCH = 2  # branches, trunks and wooden poles: hard
    METAL_WIRE = 3  # trellis wires and iron poles: hard
    BACKGROUND = 4  # sky, grass, far trees: ignored by the planner


class PlanError(enum.Enum):
    NONE = "none"
    INVALID_REQUEST = "invalid_request"
    NO_IK = "no_ik"
    START_IN_COLLISION = "start_in_collision"
    GOAL_IN_COLLISION = "goal_in_collision"
    NO_PATH = "no_path"
    TIMEOUT = "timeout"
    VALIDATION_FAILED = "validation_failed"


class ExecuteStatus(enum.Enum):
    SUCCEEDED = "succeeded"
    ABORTED = "aborted"
    REFUSED = "refused"


def _check_len(name: str, arr: np.ndarray, n: int) -> None:
    if arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} rows, expected {n}")


# --------------------------------------------------------------------------- geometry

@register
class Pose(Message):
    """A rigid transform: ``position_m`` and unit quaternion ``quaternion_xyzw``."""

    SCHEMA = "Pose"
    position_m: np.ndarray = array_field("<f8", (3,))
    quaternion_xyzw: np.ndarray = array_field("<f8", (4,))

    def __post_init__(self) -> None:
        norm = float(np.linalg.norm(self.quaternion_xyzw))
        if abs(norm - 1.0) > 1e-6:
            raise ValueError(f"quaternion_xyzw must have unit norm, has norm {norm:.9f}")


@register
class CameraIntrinsics(Message):
    SCHEMA = "CameraIntrinsics"
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "brown_conrady"
    coeffs: list[float] | None = None

    def __post_init__(self) -> None:
        if not (0 < self.width <= 4096 and 0 < self.height <= 4096):
            raise ValueError(f"image size {self.width}x{self.height} outside 1..4096")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("focal lengths must be positive")


# --------------------------------------------------------------------------- camera

@register
class RgbdFrame(Message):
    """One colour image with depth aligned to it, and the camera pose when it was taken."""

    SCHEMA = "RgbdFrame"
    DROP_WHEN_CONGESTED = True  # a stream: only the newest matters
    TRAFFIC = "bulk"  # 0.1-1.5 MB each: it must not hold up heartbeats, stops or events on a slow link
    stamp_ns: int
    seq: int
    frame_id: str  # "camera_color_optical_frame"
    color: np.ndarray = array_field("|u1", (None, None, 3))  # RGB
    depth: np.ndarray = array_field("<u2", (None, None))  # depth_scale_m per unit, 0 = invalid
    depth_scale_m: float = 0.001
    intrinsics: CameraIntrinsics | None = None
    camera_pose_world: Pose | None = None  # T_world_camera at capture
    source: str = ""  # driver name: sim, realsense, replay

    def __post_init__(self) -> None:
        if self.intrinsics is None:
            raise ValueError("intrinsics are required")
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.color.shape[:2] != (h, w):
            raise ValueError(f"color is {self.color.shape[:2]}, intrinsics say {(h, w)}")
        if self.depth.shape != (h, w):
            raise ValueError(f"depth is {self.depth.shape}, intrinsics say {(h, w)}")
        if not self.depth_scale_m > 0:
            raise ValueError("depth_scale_m must be positive")


@register
class CaptureRequest(Message):
    """Ask the camera for a frame captured after ``not_before_ns``."""

    SCHEMA = "CaptureRequest"
    not_before_ns: int = 0
    compress: bool = False
    timeout_s: float = 2.0


# --------------------------------------------------------------------------- arm

@register
class JointState(Message):
    SCHEMA = "JointState"
    DROP_WHEN_CONGESTED = True  # a stream: only the newest matters
    stamp_ns: int
    names: list[str]
    position_rad: np.ndarray = array_field("<f8", (None,))
    velocity_rad_s: np.ndarray = array_field("<f8", (None,))
    effort: np.ndarray = array_field("<f8", (None,))

    def __post_init__(self) -> None:
        n = len(self.names)
        for name in ("position_rad", "velocity_rad_s", "effort"):
            _check_len(name, getattr(self, name), n)


@register
class GripperState(Message):
    SCHEMA = "GripperState"
    DROP_WHEN_CONGESTED = True  # a stream: only the newest matters
    stamp_ns: int
    position: float  # Kortex convention: 0 = open, 1 = closed
    width_m: float  # distance between the fingertips
    is_moving: bool = False
    object_detected: bool = False


@register
class JointTrajectory(Message):
    """A timed joint-space trajectory, sampled densely enough to interpolate linearly."""

    SCHEMA = "JointTrajectory"
    label: str  # to_pregrasp, approach, retreat, to_box, ...
    joint_names: list[str]
    times_s: np.ndarray = array_field("<f8", (None,))
    positions_rad: np.ndarray = array_field("<f8", (None, None))
    velocities_rad_s: np.ndarray = array_field("<f8", (None, None))
    accelerations_rad_s2: np.ndarray = array_field("<f8", (None, None))

    def __post_init__(self) -> None:
        n = self.times_s.shape[0]
        if n < 2:
            raise ValueError("a trajectory needs at least 2 points")
        if self.times_s[0] != 0.0:
            raise ValueError("times_s must start at 0")
        if np.any(np.diff(self.times_s) <= 0):
            raise ValueError("times_s must be strictly increasing")
        for name in ("positions_rad", "velocities_rad_s", "accelerations_rad_s2"):
            arr = getattr(self, name)
            if arr.shape != (n, len(self.joint_names)):
                raise ValueError(f"{name} is {arr.shape}, expected {(n, len(self.joint_names))}")

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])


@register
class Contact(Message):
    """A contact seen by the twin's judge during an executed motion."""

    SCHEMA = "Contact"
    time_s: float  # since the start of the motion
    link: str  # robot link
    object_name: str
    object_class: str  # branch, trunk, pole, wire, apple, leaf, ground, box, platform, self
    hard: bool
    depth_m: float = 0.0
    segment: str = ""  # label of the trajectory segment executed (set by the orchestrator, which sent it)


@register
class ExecuteRequest(Message):
    SCHEMA = "ExecuteRequest"
    request_id: str
    trajectory: JointTrajectory
    heartbeat_timeout_s: float = 0.0  # 0 = no heartbeat required


@register
class ExecuteReply(Message):
    SCHEMA = "ExecuteReply"
    request_id: str
    status: ExecuteStatus
    message: str = ""
    duration_s: float = 0.0
    final_state: JointState | None = None
    contacts: list[Contact] | None = None  # from the twin, in sim


@register
class Heartbeat(Message):
    """Sent by the caller of a trajectory while it still wants the motion to go on."""

    SCHEMA = "Heartbeat"
    DROP_WHEN_CONGESTED = True  # a stream: only the newest matters
    TRAFFIC = "control"  # the arm stops when they stop arriving: they never queue behind frames
    sender: str
    stamp_ns: int
    request_id: str = ""


@register
class GripperCommand(Message):
    SCHEMA = "GripperCommand"
    request_id: str
    action: str  # "open" or "close"
    width_m: float | None = None  # close to this width
    effort: float | None = None  # 0..1

    def __post_init__(self) -> None:
        if self.action not in ("open", "close"):
            raise ValueError(f"action must be 'open' or 'close', got {self.action!r}")


@register
class GripperReply(Message):
    SCHEMA = "GripperReply"
    request_id: str
    success: bool
    message: str = ""
    state: GripperState | None = None
    duration_s: float = 0.0  # robot time the fingers moved


@register
class StopRequest(Message):
    SCHEMA = "StopRequest"
    TRAFFIC = "control"
    reason: str = ""


@register
class StopReply(Message):
    SCHEMA = "StopReply"
    TRAFFIC = "control"
    stopped: bool
    message: str = ""


# --------------------------------------------------------------------------- perception

@register
class LabeledPointCloud(Message):
    SCHEMA = "LabeledPointCloud"
    stamp_ns: int
    seq: int
    frame_id: str  # "world" or "camera_color_optical_frame"
    xyz_m: np.ndarray = array_field("<f4", (None, 3))
    class_id: np.ndarray = array_field("|u1", (None,))  # PixelClass values
    instance_id: np.ndarray = array_field("<i4", (None,))  # apple instance, -1 for none
    run_id: str = ""  # the harvest run of the scene update (SceneUpdateRequest.run_id): the planner's memory key

    def __post_init__(self) -> None:
        n = self.xyz_m.shape[0]
        _check_len("class_id", self.class_id, n)
        _check_len("instance_id", self.instance_id, n)
        if n and int(self.class_id.max()) > max(PixelClass):
            raise ValueError(f"class_id values must be PixelClass (0..{max(PixelClass)})")


@register
class AppleDetection(Message):
    SCHEMA = "AppleDetection"
    apple_id: int
    centre_world_m: np.ndarray = array_field("<f8", (3,))
    orientation_world_xyzw: np.ndarray = array_field("<f8", (4,))  # grasp frame, z = approach
    radius_m: float = 0.0
    distance_to_camera_m: float = 0.0
    confidence: float = 0.0
    n_points: int = 0
    method: str = "robust"  # robust | thesis_baseline | oracle
    # petiole collision cylinder: vertical (world +z), from the sphere's top point upward
    petiole_length_m: float = 0.0
    petiole_radius_m: float = 0.0


@register
class AppleList(Message):
    SCHEMA = "AppleList"
    stamp_ns: int
    seq: int
    apples: list[AppleDetection]


@register
class LabelImage(Message):
    """Compact per-pixel labels for dashboards."""

    SCHEMA = "LabelImage"
    stamp_ns: int
    seq: int
    class_id: np.ndarray = array_field("|u1", (None, None))
    instance_id: np.ndarray = array_field("<u2", (None, None))  # 0 = none


@register
class SceneUpdateRequest(Message):
    SCHEMA = "SceneUpdateRequest"
    request_id: str = ""
    run_id: str = ""  # one per harvest run; perception tags its clouds with it (a new one resets the planner's map)


@register
class SceneUpdateSummary(Message):
    SCHEMA = "SceneUpdateSummary"
    stamp_ns: int
    seq: int
    success: bool
    message: str = ""
    frame_seq: int = -1
    n_apples: int = 0
    points_per_class: dict[str, int] | None = None
    timings_ms: dict[str, float] | None = None
    mode: str = "model"  # model | oracle


@register
class ApplePoseRequest(Message):
    SCHEMA = "ApplePoseRequest"
    request_id: str = ""


@register
class ApplePoseReply(Message):
    SCHEMA = "ApplePoseReply"
    success: bool
    message: str
    remaining: int
    apple: AppleDetection | None = None


# --------------------------------------------------------------------------- planner

@register
class PlanRequest(Message):
    """Plan from ``start_rad`` to a target: an apple (by id), a tool pose, joints, or the box."""

    SCHEMA = "PlanRequest"
    request_id: str
    start_rad: np.ndarray = array_field("<f8", (6,))
    target_kind: str = "apple"  # apple | pose | joints | box
    apple_id: int | None = None
    pose_world: Pose | None = None  # tool_frame target
    joints_rad: np.ndarray | None = array_field("<f8", (6,), default=None)
    planner: str = "RRTConnect"
    timeout_s: float = 1.0
    speed_scale: float = 0.8
    options: dict[str, float] | None = None

    def __post_init__(self) -> None:
        kinds = ("apple", "pose", "joints", "box")
        if self.target_kind not in kinds:
            raise ValueError(f"target_kind must be one of {kinds}, got {self.target_kind!r}")
        if self.target_kind == "apple" and self.apple_id is None:
            raise ValueError("target_kind 'apple' needs apple_id")
        if self.target_kind == "pose" and self.pose_world is None:
            raise ValueError("target_kind 'pose' needs pose_world")
        if self.target_kind == "joints" and self.joints_rad is None:
            raise ValueError("target_kind 'joints' needs joints_rad")
        if not 0.0 < self.speed_scale <= 1.0:
            raise ValueError("speed_scale must be in (0, 1]")
        if not self.timeout_s > 0:
            raise ValueError("timeout_s must be positive")


@register
class PlanReply(Message):
    SCHEMA = "PlanReply"
    request_id: str
    success: bool
    error: PlanError = PlanError.NONE
    message: str = ""
    segments: list[JointTrajectory] | None = None  # e.g. to_pregrasp, approach, retreat
    planning_time_ms: float = 0.0
    timings_ms: dict[str, float] | None = None


@register
class PlanningSceneSummary(Message):
    SCHEMA = "PlanningSceneSummary"
    stamp_ns: int
    cloud_seq: int
    resolution_m: float
    n_hard_voxels: int
    n_soft_voxels: int
    n_apples: int
    build_ms: float
    n_updates: int = 0  # scene updates fused into this scene (1 with --scene-memory clear)
    run_id: str = ""  # the harvest run those updates belong to


# --------------------------------------------------------------------------- orchestrator

@register
class FsmState(Message):
    """The orchestrator's current state, published on every transition."""

    SCHEMA = "FsmState"
    stamp_ns: int
    state: str
    previous: str = ""
    event: str = ""  # the event that caused the transition
    apple_id: int | None = None
    detail: str = ""
    attempts: int = 0
    placed: int = 0


@register
class FsmEvent(Message):
    SCHEMA = "FsmEvent"
    stamp_ns: int
    name: str
    detail: str = ""
    source: str = ""


@register
class OrchestratorCommand(Message):
    SCHEMA = "OrchestratorCommand"
    command: str  # start | pause | resume | stop

    def __post_init__(self) -> None:
        if self.command not in ("start", "pause", "resume", "stop"):
            raise ValueError(f"command must be start, pause, resume or stop, got {self.command!r}")


@register
class OrchestratorReply(Message):
    SCHEMA = "OrchestratorReply"
    accepted: bool
    message: str = ""
    state: str = ""


@register
class HarvestAttempt(Message):
    """One record per attempted apple (written to JSONL and published)."""

    SCHEMA = "HarvestAttempt"
    attempt_id: int
    apple_id: int
    scene_id: str
    outcome: str  # placed | plan_failed | grasp_failed | dropped | skipped | aborted | collided
    stamp_ns: int = 0
    retries: int = 0
    stage_times_s: dict[str, float] | None = None
    plan_time_s: float = 0.0
    motion_time_s: float = 0.0
    grasp_success: bool = False
    placed: bool = False
    contacts: list[Contact] | None = None
    estimated_centre_world_m: np.ndarray | None = array_field("<f8", (3,), default=None)
    true_centre_world_m: np.ndarray | None = array_field("<f8", (3,), default=None)
    position_error_m: float | None = None
    message: str = ""
    # added by the orchestrator helper (defaults keep older payloads valid)
    robot_time_s: float = 0.0  # robot motion time of the try: executions + gripper (simulated in sim)
    wall_time_s: float = 0.0  # compute wall time of the try, from its selection to its end
    hard_contacts: int = 0
    soft_contacts: int = 0
    scene_update_ms: float = 0.0  # the scene update the apple came from
    truth_source: str = ""  # "sim_ground_truth": true_centre/in_box are the twin's judge data; "" = none
    in_box: bool | None = None  # judge: the twin saw this apple in the box after the try
    true_apple_id: int | None = None  # judge: the twin's id of the apple that was tried


@register
class ErrorReply(Message):
    """The reply to a query that could not be served; ``message`` says what was expected."""

    SCHEMA = "ErrorReply"
    code: str  # bad_request | unavailable | internal | timeout | busy
    message: str
    request_schema: str = ""


# --------------------------------------------------------------------------- the twin (@sim keys)

@register
class SimApple(Message):
    SCHEMA = "SimApple"
    apple_id: int
    centre_world_m: np.ndarray = array_field("<f8", (3,))
    radius_m: float = 0.0
    reachable: bool = False
    picked: bool = False
    in_box: bool = False
    colour: str = ""


@register
class SimGroundTruth(Message):
    SCHEMA = "SimGroundTruth"
    scene_id: str
    seed: int
    apples: list[SimApple]
    sim_time_s: float = 0.0


@register
class SimRequest(Message):
    """A query to the twin: render, ground_truth, state, reset."""

    SCHEMA = "SimRequest"
    action: str
    with_labels: bool = False
    seed: int | None = None
    scene_json: str | None = None


@register
class SimRenderReply(Message):
    SCHEMA = "SimRenderReply"
    frame: RgbdFrame
    sim_time_s: float
    class_id: np.ndarray | None = array_field("|u1", (None, None), default=None)
    instance_id: np.ndarray | None = array_field("<i4", (None, None), default=None)  # apple_id, -1 none


@register
class SimExecuteRequest(Message):
    SCHEMA = "SimExecuteRequest"
    trajectory: JointTrajectory
    time_factor: float = 0.0  # 0 = as fast as possible, 1 = real time


@register
class SimExecuteReply(Message):
    SCHEMA = "SimExecuteReply"
    success: bool
    message: str
    contacts: list[Contact]
    final_joints_rad: np.ndarray = array_field("<f8", (None,))
    sim_duration_s: float = 0.0


@register
class SimGripperRequest(Message):
    SCHEMA = "SimGripperRequest"
    action: str  # open | close
    width_m: float | None = None


@register
class SimGripperReply(Message):
    SCHEMA = "SimGripperReply"
    success: bool
    message: str
    width_m: float
    grasped_apple_id: int | None = None


@register
class SimState(Message):
    SCHEMA = "SimState"
    sim_time_s: float
    joints_rad: np.ndarray = array_field("<f8", (None,))
    gripper_width_m: float = 0.0
    grasped_apple_id: int | None = None
    scene_id: str = ""
