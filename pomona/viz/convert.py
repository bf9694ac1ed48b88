"""Pure conversions: one Pomona message -> the Rerun archetypes that show it.

No zenoh here and no recording stream: every function takes a decoded message (and,
for the robot, a :class:`~pomona.common.robot.Gen3Lite` and ``T_world_base``) and
returns :class:`LogItem` s (entity path, archetype, static flag). The bridge
(:mod:`pomona.viz.bridge`) logs them.

Entity tree (all 3D data in ``world``, z up, metres)::

    world                      AnnotationContext: the PixelClass colours (static)
    world/camera               Transform3D T_world_camera + Pinhole (OpenCV RDF axes)
    world/camera/rgb           Image: the camera frame (RgbdFrame.color)
    world/camera/labels        SegmentationImage: the label overlay (LabelImage, upscaled)
    world/cloud/<class>        Points3D: the labeled cloud of one class, coloured by class
    world/apples               Ellipsoids3D: the apple spheres, labelled "apple <id>"
    world/robot/links          Capsules3D: the arm's collision capsules at the joint state
    world/robot/fingers        Boxes3D: the gripper's boxes
    world/robot/tool           Points3D: tool_frame origin
    world/trajectory/<label>   LineStrips3D: the tool path of a planned segment
    fsm                        TextLog: every FSM transition
    fsm/state                  TextDocument: the current state
    attempts                   TextLog: one line per harvest attempt
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr

from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.messages import (
    AppleList,
    FsmState,
    HarvestAttempt,
    JointState,
    JointTrajectory,
    LabeledPointCloud,
    LabelImage,
    PixelClass,
    RgbdFrame,
)
from pomona.common.robot import TOOL_FRAME, BoxShape, CapsuleShape, Gen3Lite

WORLD = "world"
CAMERA = "world/camera"
CAMERA_RGB = "world/camera/rgb"
CAMERA_LABELS = "world/camera/labels"
CLOUD = "world/cloud"
APPLES = "world/apples"
ROBOT_LINKS = "world/robot/links"
ROBOT_FINGERS = "world/robot/fingers"
ROBOT_TOOL = "world/robot/tool"
TRAJECTORY = "world/trajectory"
FSM = "fsm"
FSM_STATE = "fsm/state"
ATTEMPTS = "attempts"

#: RGBA per PixelClass (background fully transparent in the overlay).
CLASS_COLOURS: dict[PixelClass, tuple[int, int, int, int]] = {
    PixelClass.LEAVES: (60, 170, 60, 255),
    PixelClass.APPLE: (220, 30, 40, 255),
    PixelClass.BRANCH: (140, 90, 40, 255),
    PixelClass.METAL_WIRE: (200, 200, 230, 255),
    PixelClass.BACKGROUND: (0, 0, 0, 0),
}
APPLE_COLOUR = (255, 60, 60, 255)
ROBOT_COLOUR = (255, 165, 0, 255)
TRAJECTORY_COLOUR = (60, 140, 255, 255)


class VizError(ValueError):
    """A message that cannot be shown (names what was expected)."""


@dataclass(frozen=True)
class LogItem:
    path: str
    archetype: Any
    static: bool = False


def entity_chunk(text: str) -> str:
    """A safe single entity-path chunk from free text (a trajectory label, a class name)."""
    chunk = re.sub(r"[^A-Za-z0-9_\-]", "_", text.strip()) or "unnamed"
    return chunk[:64]


def class_colours(class_id: np.ndarray) -> np.ndarray:
    """(N, 4) uint8 RGBA for an array of PixelClass values (unknown values: magenta)."""
    lut = np.tile(np.array([255, 0, 255, 255], np.uint8), (256, 1))
    for cls, rgba in CLASS_COLOURS.items():
        lut[int(cls)] = rgba
    lut[int(PixelClass.BACKGROUND)] = (90, 90, 90, 255)  # visible as points, unlike the overlay
    return lut[np.asarray(class_id, dtype=np.uint8)]


def annotation_context() -> LogItem:
    """Class names and colours for every SegmentationImage / class_ids under ``world`` (static)."""
    infos = [rr.AnnotationInfo(id=int(c), label=c.name.lower(), color=CLASS_COLOURS[c]) for c in PixelClass]
    return LogItem(WORLD, rr.AnnotationContext(infos), static=True)


def default_blueprint() -> Any:
    """The dashboard's layout: 3D world | camera with overlay over FSM state, transitions, attempts."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=WORLD, name="world"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=CAMERA, name="camera + labels"),
                rrb.TextDocumentView(origin=FSM_STATE, name="state"),
                rrb.TextLogView(origin=FSM, contents=[FSM], name="transitions"),
                rrb.TextLogView(origin=ATTEMPTS, name="attempts"),
                row_shares=[3, 1, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def world_axes() -> LogItem:
    return LogItem(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


# --------------------------------------------------------------------------- camera

def frame_items(frame: RgbdFrame) -> list[LogItem]:
    """Camera pose + pinhole + colour image of one RgbdFrame."""
    h, w = frame.color.shape[:2]
    items: list[LogItem] = []
    if frame.camera_pose_world is not None:
        p = frame.camera_pose_world
        items.append(LogItem(CAMERA, rr.Transform3D(translation=np.asarray(p.position_m, float),
                                                    quaternion=rr.Quaternion(xyzw=np.asarray(p.quaternion_xyzw,
                                                                                             float)))))
    if frame.intrinsics is not None:
        k = frame.intrinsics
        if (k.width, k.height) != (w, h):
            raise VizError(f"RgbdFrame seq {frame.seq}: intrinsics are {k.width}x{k.height}, "
                           f"expected the colour image's {w}x{h}")
        items.append(LogItem(CAMERA, rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy],
                                                width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF,
                                                image_plane_distance=0.15)))
    items.append(LogItem(CAMERA_RGB, rr.Image(frame.color, color_model="RGB")))
    return items


def upscale_labels(class_id: np.ndarray, shape_hw: tuple[int, int] | None) -> np.ndarray:
    """Nearest-neighbour resize of a (subsampled) class image to the camera image's (h, w)."""
    class_id = np.asarray(class_id)
    if class_id.ndim != 2:
        raise VizError(f"LabelImage.class_id: expected a 2-D array, got shape {class_id.shape}")
    if shape_hw is None or tuple(class_id.shape) == tuple(shape_hw):
        return class_id
    h, w = shape_hw
    rows = np.minimum((np.arange(h) * class_id.shape[0]) // h, class_id.shape[0] - 1)
    cols = np.minimum((np.arange(w) * class_id.shape[1]) // w, class_id.shape[1] - 1)
    return class_id[rows[:, None], cols[None, :]]


def labels_items(labels: LabelImage, image_hw: tuple[int, int] | None) -> list[LogItem]:
    """The label overlay, at the resolution of the last camera image when known."""
    seg = upscale_labels(labels.class_id, image_hw)
    return [LogItem(CAMERA_LABELS, rr.SegmentationImage(seg.astype(np.uint8), opacity=0.45, draw_order=1.0))]


# --------------------------------------------------------------------------- perception

def cloud_items(cloud: LabeledPointCloud, name: str, T_world_camera: np.ndarray | None = None) -> list[LogItem]:
    """Points3D of one per-class cloud, coloured by class, in world.

    A cloud in ``camera_color_optical_frame`` is moved to world with ``T_world_camera``
    (the pose of the frame it came from); without it the cloud cannot be placed.
    """
    xyz = np.asarray(cloud.xyz_m, dtype=np.float32)
    if cloud.frame_id != "world":
        if cloud.frame_id != "camera_color_optical_frame" or T_world_camera is None:
            raise VizError(f"cloud {name!r}: expected frame_id 'world' (or the camera frame with its pose), "
                           f"got {cloud.frame_id!r}")
        xyz = frames.transform_points(T_world_camera, xyz).astype(np.float32)
    return [LogItem(f"{CLOUD}/{entity_chunk(name)}",
                    rr.Points3D(xyz, colors=class_colours(cloud.class_id), radii=0.003))]


def apples_items(apples: AppleList) -> list[LogItem]:
    """One sphere per detected apple, labelled with its id (an empty list clears them)."""
    n = len(apples.apples)
    centres = np.array([a.centre_world_m for a in apples.apples], float).reshape(n, 3)
    radii = np.array([a.radius_m for a in apples.apples], float)
    half = np.repeat(radii[:, None], 3, axis=1)
    labels = [f"apple {a.apple_id}" for a in apples.apples]
    return [LogItem(APPLES, rr.Ellipsoids3D(centers=centres, half_sizes=half, labels=labels,
                                            colors=[APPLE_COLOUR] * n, fill_mode="solid"))]


# --------------------------------------------------------------------------- robot

def base_transform(base_xyz_m: tuple[float, float, float], base_yaw_rad: float) -> np.ndarray:
    """T_world_base for a base at ``base_xyz_m`` turned by ``base_yaw_rad`` about world z."""
    return frames.make_transform(frames.rot_z(base_yaw_rad), np.asarray(base_xyz_m, float))


def arm_joints(names: list[str], position_rad: np.ndarray) -> np.ndarray:
    """The 6 arm joints in the model's order, picked by name from a JointState/JointTrajectory."""
    position_rad = np.asarray(position_rad, float)
    if list(names[: len(rd.ARM_JOINT_NAMES)]) == list(rd.ARM_JOINT_NAMES) or not names:
        if position_rad.shape[-1] < len(rd.ARM_JOINT_NAMES):
            raise VizError(f"joints: expected {len(rd.ARM_JOINT_NAMES)} arm joints, got {position_rad.shape[-1]}")
        return position_rad[..., : len(rd.ARM_JOINT_NAMES)]
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in rd.ARM_JOINT_NAMES if n not in index]
    if missing:
        raise VizError(f"joints: expected names {', '.join(rd.ARM_JOINT_NAMES)}; missing {', '.join(missing)}")
    return position_rad[..., [index[n] for n in rd.ARM_JOINT_NAMES]]


def robot_items(state: JointState, model: Gen3Lite, T_world_base: np.ndarray,
                gripper_width_m: float = rd.GRIPPER_OPEN_WIDTH_M) -> list[LogItem]:
    """The arm's collision capsules and finger boxes at ``state``, and the tool point."""
    q = arm_joints(list(state.names), state.position_rad)
    shapes = model.collision_shapes_world(q, gripper_width_m, T_world_base=T_world_base)
    caps = [s for s in shapes if isinstance(s, CapsuleShape)]
    boxes = [s for s in shapes if isinstance(s, BoxShape)]
    # Rerun's capsule starts at its translation and extends along its local +z by ``length``.
    starts = np.array([s.endpoints()[0] for s in caps]).reshape(-1, 3)
    quats = [rr.Quaternion(xyzw=frames.matrix_to_quat_xyzw(s.T_frame_shape[:3, :3])) for s in caps]
    items = [LogItem(ROBOT_LINKS, rr.Capsules3D(lengths=[2 * s.half_length_m for s in caps],
                                                radii=[s.radius_m for s in caps], translations=starts,
                                                quaternions=quats, colors=[ROBOT_COLOUR] * len(caps),
                                                labels=[s.link for s in caps]))]
    if boxes:
        items.append(LogItem(ROBOT_FINGERS, rr.Boxes3D(
            centers=[b.T_frame_shape[:3, 3] for b in boxes], half_sizes=[b.half_extents_m for b in boxes],
            quaternions=[rr.Quaternion(xyzw=frames.matrix_to_quat_xyzw(b.T_frame_shape[:3, :3])) for b in boxes],
            colors=[ROBOT_COLOUR] * len(boxes))))
    tool = model.frame_pose_world(q, TOOL_FRAME, T_world_base)[:3, 3]
    items.append(LogItem(ROBOT_TOOL, rr.Points3D([tool], radii=0.01, colors=[(255, 255, 255, 255)],
                                                 labels=["tool_frame"])))
    return items


def tool_path_world(traj: JointTrajectory, model: Gen3Lite, T_world_base: np.ndarray) -> np.ndarray:
    """(N, 3) tool_frame origins in world along a joint trajectory's waypoints."""
    q = arm_joints(list(traj.joint_names), traj.positions_rad)
    if q.ndim != 2 or len(q) == 0:
        raise VizError(f"trajectory {traj.label!r}: expected (N, 6) positions with N >= 1, got {q.shape}")
    return np.array([model.frame_pose_world(qi, TOOL_FRAME, T_world_base)[:3, 3] for qi in q])


def trajectory_items(traj: JointTrajectory, model: Gen3Lite, T_world_base: np.ndarray) -> list[LogItem]:
    path = tool_path_world(traj, model, T_world_base)
    duration = float(traj.times_s[-1]) if len(traj.times_s) else 0.0
    return [LogItem(f"{TRAJECTORY}/{entity_chunk(traj.label)}",
                    rr.LineStrips3D([path], radii=0.004, colors=[TRAJECTORY_COLOUR],
                                    labels=[f"{traj.label} {duration:.2f} s"]))]


# --------------------------------------------------------------------------- orchestrator

def fsm_text(state: FsmState) -> str:
    parts = [f"{state.previous or '-'} -> {state.state}"]
    if state.event:
        parts.append(f"on {state.event}")
    if state.apple_id is not None:
        parts.append(f"apple {state.apple_id}")
    parts.append(f"attempts {state.attempts} placed {state.placed}")
    if state.detail:
        parts.append(f"({state.detail})")
    return " ".join(parts)


def fsm_items(state: FsmState) -> list[LogItem]:
    failing = "FAIL" in state.state.upper() or "ERROR" in state.state.upper()
    return [LogItem(FSM, rr.TextLog(fsm_text(state), level="WARN" if failing else "INFO")),
            LogItem(FSM_STATE, rr.TextDocument(f"# {state.state}\n\n{fsm_text(state)}", media_type="text/markdown"))]


def attempt_text(att: HarvestAttempt) -> str:
    text = (f"attempt {att.attempt_id} apple {att.apple_id} {att.outcome}: motion {att.motion_time_s:.2f} s, "
            f"plan {att.plan_time_s * 1e3:.0f} ms, retries {att.retries}")
    if att.position_error_m is not None:
        text += f", position error {att.position_error_m * 1e3:.1f} mm"
    if att.hard_contacts:
        text += f", {att.hard_contacts} hard contacts"
    if att.message:
        text += f" ({att.message})"
    return text


def attempt_items(att: HarvestAttempt) -> list[LogItem]:
    return [LogItem(ATTEMPTS, rr.TextLog(attempt_text(att), level="INFO" if att.placed else "WARN"))]
