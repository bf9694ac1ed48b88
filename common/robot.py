"""The Gen3 Lite as a pinocchio model built in code from :mod:`robot_description`, with FK,
Jacobians, limits, and the simple collision geometry (capsules and boxes) as data and as a
``pinocchio.GeometryModel`` of coal shapes.

Frames (``docs/FRAMES.md``): pinocchio's "world" here is ``base_link``; every ``T_base_*``
returned is the pose of a frame in ``base_link``. Poses in the orchard ``world`` need the
base's pose ``T_world_base`` (the twin's scene decides it).

A :class:`Gen3Lite` holds one ``pinocchio.Data`` that every call overwrites: use one instance
per thread (``Gen3Lite()`` takes about 2 ms).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import coal
import numpy as np
import pinocchio as pin

from . import frames
from . import robot_description as rd

__all__ = [
    "ARM_LINKS",
    "CAMERA_OPTICAL_FRAME",
    "FRAME_NAMES",
    "GRIPPER_LINK",
    "TOOL_FRAME",
    "BoxShape",
    "CapsuleShape",
    "Gen3Lite",
    "RobotError",
    "Shape",
    "build_geometry_model",
    "build_model",
    "collision_shapes_local",
    "finger_boxes_local",
    "self_collision_pairs",
]

TOOL_FRAME = "tool_frame"
CAMERA_OPTICAL_FRAME = "camera_color_optical_frame"
GRIPPER_LINK = "gripper_base_link"
ARM_LINKS: tuple[str, ...] = ("base_link", *(j.child for j in rd.ARM_JOINTS))
FRAME_NAMES: tuple[str, ...] = (*ARM_LINKS, *(f.name for f in rd.FIXED_FRAMES))


class RobotError(ValueError):
    """A bad joint vector, frame name or gripper width; the message names what was expected."""


def _se3(xyz: Sequence[float], rpy: Sequence[float]) -> pin.SE3:
    return pin.SE3(frames.rpy_to_matrix(rpy), np.asarray(xyz, dtype=float))


def build_model() -> pin.Model:
    """The 6-joint kinematic model: revolute-z joints with the description's origins and limits,
    a BODY frame per link (at its joint) and an OP_FRAME per fixed frame."""
    model = pin.Model()
    model.name = "gen3_lite"
    parent_frame = model.addFrame(pin.Frame("base_link", 0, 0, pin.SE3.Identity(), pin.FrameType.BODY))
    parent_joint = 0
    for j in rd.ARM_JOINTS:
        jid = model.addJoint(parent_joint, pin.JointModelRZ(), _se3(j.xyz, j.rpy), j.name,
                             np.array([j.effort]), np.array([j.velocity_rad_s]),
                             np.array([j.lower_rad]), np.array([j.upper_rad]))
        jf = model.addJointFrame(jid, parent_frame)
        parent_frame = model.addBodyFrame(j.child, jid, pin.SE3.Identity(), jf)
        parent_joint = jid
    for f in rd.FIXED_FRAMES:
        pid = model.getFrameId(f.parent)
        parent = model.frames[pid]
        model.addFrame(pin.Frame(f.name, parent.parentJoint, pid, parent.placement * _se3(f.xyz, f.rpy),
                                 pin.FrameType.OP_FRAME))
    return model


# --------------------------------------------------------------------------- collision geometry as data


@dataclass(frozen=True)
class CapsuleShape:
    """A capsule: axis = local z, centred on the origin of ``T_frame_shape``; cylinder length
    ``2 * half_length_m`` plus hemispheres of ``radius_m``. ``frame`` names the frame the pose is
    in (a link, or ``"world"``/``"base_link"`` once placed); ``link`` is the link it belongs to."""

    name: str
    link: str
    frame: str
    T_frame_shape: np.ndarray
    radius_m: float
    half_length_m: float
    kind: Literal["capsule"] = "capsule"

    def endpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """The segment's end points in ``frame``."""
        axis = self.T_frame_shape[:3, 2] * self.half_length_m
        c = self.T_frame_shape[:3, 3]
        return c - axis, c + axis

    def padded(self, padding_m: float) -> CapsuleShape:
        return dataclasses.replace(self, radius_m=self.radius_m + padding_m)

    def placed(self, T_to_frame: np.ndarray, to_frame: str) -> CapsuleShape:
        return dataclasses.replace(self, frame=to_frame, T_frame_shape=T_to_frame @ self.T_frame_shape)


@dataclass(frozen=True)
class BoxShape:
    """An oriented box centred on the origin of ``T_frame_shape``, half side lengths ``half_extents_m``
    along its local x, y, z."""

    name: str
    link: str
    frame: str
    T_frame_shape: np.ndarray
    half_extents_m: np.ndarray
    kind: Literal["box"] = "box"

    def padded(self, padding_m: float) -> BoxShape:
        return dataclasses.replace(self, half_extents_m=self.half_extents_m + padding_m)

    def placed(self, T_to_frame: np.ndarray, to_frame: str) -> BoxShape:
        return dataclasses.replace(self, frame=to_frame, T_frame_shape=T_to_frame @ self.T_frame_shape)


Shape = CapsuleShape | BoxShape


def _capsule_from_spec(spec: rd.CapsuleSpec) -> CapsuleShape:
    p0 = np.asarray(spec.p0, dtype=float)
    p1 = np.asarray(spec.p1, dtype=float)
    d = p1 - p0
    T = frames.make_transform(frames.frame_from_z_axis(d), 0.5 * (p0 + p1))
    return CapsuleShape(f"{spec.link}_capsule", spec.link, spec.link, T, spec.radius_m,
                        0.5 * float(np.linalg.norm(d)))


def _box_from_spec(name: str, spec: rd.BoxSpec) -> BoxShape:
    T = frames.make_transform(frames.rpy_to_matrix(spec.rpy), spec.centre)
    return BoxShape(name, spec.link, spec.link, T, np.asarray(spec.half_extents, dtype=float))


def _check_width(width_m: float) -> float:
    w = float(width_m)
    if not (rd.GRIPPER_CLOSED_WIDTH_M - 1e-9 <= w <= rd.GRIPPER_OPEN_WIDTH_M + 1e-9):
        raise RobotError(f"gripper_width_m: expected {rd.GRIPPER_CLOSED_WIDTH_M}..{rd.GRIPPER_OPEN_WIDTH_M} m, "
                         f"got {width_m!r}")
    return min(max(w, rd.GRIPPER_CLOSED_WIDTH_M), rd.GRIPPER_OPEN_WIDTH_M)


def finger_boxes_local(gripper_width_m: float) -> tuple[BoxShape, BoxShape]:
    """The two finger envelope boxes (left at +y, right at -y) in ``gripper_base_link`` for an
    opening ``gripper_width_m`` between the distal pads.

    Each box spans x in +-FINGER_HALF_THICKNESS_M, z from the top of the gripper body to the
    fingertips' highest point, and y from the inner face to the envelope's outer extent (both
    interpolated in :data:`robot_description.GRIPPER_OPENING_TABLE`). The inner face sits at
    ``min(width / 2, FINGER_ROOT_Y_M - FINGER_HALF_THICKNESS_M)``: an open finger leans outwards
    from its root, so a box with its inner face at the pads would miss the finger's root. This is
    conservative (larger than the fingers) between the pads of an open gripper.
    """
    w = _check_width(gripper_width_m)
    table = rd.GRIPPER_OPENING_TABLE
    gaps = np.array([row[2] for row in table])[::-1]  # increasing
    env_y = float(np.interp(w, gaps, np.array([row[3] for row in table])[::-1]))
    tip_z = float(np.interp(w, gaps, np.array([row[4] for row in table])[::-1]))
    y_in = min(0.5 * w, rd.FINGER_ROOT_Y_M - rd.FINGER_HALF_THICKNESS_M)
    z0 = rd.FINGER_Z_RANGE_M[0]
    half = np.array([rd.FINGER_HALF_THICKNESS_M, 0.5 * (env_y - y_in), 0.5 * (tip_z - z0)])
    yc = 0.5 * (env_y + y_in)
    zc = 0.5 * (tip_z + z0)
    left = BoxShape("left_finger_box", GRIPPER_LINK, GRIPPER_LINK, frames.make_transform(None, (0.0, yc, zc)), half)
    right = BoxShape("right_finger_box", GRIPPER_LINK, GRIPPER_LINK,
                     frames.make_transform(None, (0.0, -yc, zc)), half.copy())
    return left, right


def collision_shapes_local(gripper_width_m: float = rd.GRIPPER_OPEN_WIDTH_M) -> list[Shape]:
    """Every collision shape in its link's frame: 6 link capsules, the gripper body box, the two
    finger boxes (for this opening) and the D435 box (on ``camera_link``)."""
    shapes: list[Shape] = [_capsule_from_spec(c) for c in rd.CAPSULES]
    shapes.append(_box_from_spec("gripper_body_box", rd.GRIPPER_BODY_BOX))
    shapes.extend(finger_boxes_local(gripper_width_m))
    shapes.append(_box_from_spec("camera_box", rd.CAMERA_BOX))
    return shapes


def _collision_group(link: str) -> str:
    """Shapes rigidly fixed to the gripper (fingers, camera) count as the gripper for pair filtering."""
    return GRIPPER_LINK if link in (GRIPPER_LINK, "camera_link", "dummy_link", "end_effector_link") else link


def self_collision_pairs(shapes: Sequence[Shape]) -> list[tuple[int, int]]:
    """Index pairs (i < j) of ``shapes`` to check for self-collision: every pair on different
    rigid bodies except :data:`robot_description.DISABLED_COLLISION_PAIRS` (adjacent links)."""
    disabled = {frozenset(p) for p in rd.DISABLED_COLLISION_PAIRS}
    out = []
    for i in range(len(shapes)):
        for j in range(i + 1, len(shapes)):
            a, b = _collision_group(shapes[i].link), _collision_group(shapes[j].link)
            if a != b and frozenset((a, b)) not in disabled:
                out.append((i, j))
    return out


def _coal_shape(shape: Shape) -> coal.CollisionGeometry:
    if isinstance(shape, CapsuleShape):
        return coal.Capsule(shape.radius_m, 2.0 * shape.half_length_m)
    return coal.Box(*(2.0 * shape.half_extents_m))


def build_geometry_model(model: pin.Model | None = None, gripper_width_m: float = rd.GRIPPER_OPEN_WIDTH_M,
                         padding_m: float = 0.0, self_collision: bool = True) -> pin.GeometryModel:
    """A ``pinocchio.GeometryModel`` of coal capsules and boxes, each attached to its link's joint
    (names as in :func:`collision_shapes_local`), inflated by ``padding_m``, with the
    self-collision pairs of :func:`self_collision_pairs` added when ``self_collision``.

    The finger boxes are built for one opening; rebuild (about a millisecond) for another.
    Use with ``pin.updateGeometryPlacements`` / ``pin.computeCollisions``.
    """
    if model is None:
        model = build_model()
    if not (padding_m >= 0.0):
        raise RobotError(f"padding_m: expected >= 0, got {padding_m!r}")
    geom = pin.GeometryModel()
    shapes = [s.padded(padding_m) for s in collision_shapes_local(gripper_width_m)]
    for s in shapes:
        fid = model.getFrameId(s.link)
        frame = model.frames[fid]
        placement = frame.placement * pin.SE3(s.T_frame_shape)
        geom.addGeometryObject(pin.GeometryObject(s.name, frame.parentJoint, fid, placement, _coal_shape(s)))
    if self_collision:
        for i, j in self_collision_pairs(shapes):
            geom.addCollisionPair(pin.CollisionPair(i, j))
    return geom


# --------------------------------------------------------------------------- the robot


class Gen3Lite:
    """FK, Jacobians, limits and placed collision shapes for the Gen3 Lite. Not thread-safe
    (one ``pinocchio.Data``); make one instance per thread."""

    def __init__(self) -> None:
        self.model: pin.Model = build_model()
        self.data: pin.Data = self.model.createData()
        self._frame_ids = {name: self.model.getFrameId(name) for name in FRAME_NAMES}
        self._lower = rd.lower_limits_rad()
        self._upper = rd.upper_limits_rad()
        self._vel = rd.velocity_limits_rad_s()
        self._acc = rd.acceleration_limits_rad_s2()
        self._local_shapes: dict[float, list[Shape]] = {}

    # ---------------------------------------------------------------- basics
    nq = len(rd.ARM_JOINTS)
    joint_names: tuple[str, ...] = rd.ARM_JOINT_NAMES
    frame_names: tuple[str, ...] = FRAME_NAMES

    def frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except (KeyError, TypeError):
            raise RobotError(f"frame: expected one of {', '.join(FRAME_NAMES)}, got {frame!r}") from None

    def check_q(self, q: object, name: str = "q") -> np.ndarray:
        """q as a float64 (6,) array; raises :class:`RobotError` on a wrong shape or non-finite value."""
        try:
            a = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise RobotError(f"{name}: expected {self.nq} joint angles (rad), got {type(q).__name__}") from None
        if a.shape != (self.nq,):
            raise RobotError(f"{name}: expected shape ({self.nq},) joint angles (rad), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise RobotError(f"{name}: expected finite joint angles, got {a.tolist()}")
        return a

    @property
    def lower_limits_rad(self) -> np.ndarray:
        return self._lower.copy()

    @property
    def upper_limits_rad(self) -> np.ndarray:
        return self._upper.copy()

    @property
    def velocity_limits_rad_s(self) -> np.ndarray:
        return self._vel.copy()

    @property
    def acceleration_limits_rad_s2(self) -> np.ndarray:
        return self._acc.copy()

    def within_limits(self, q: object, tol_rad: float = 0.0) -> bool:
        """True when every joint is within its position limits widened by ``tol_rad``."""
        a = self.check_q(q)
        return bool(np.all(a >= self._lower - tol_rad) and np.all(a <= self._upper + tol_rad))

    def limit_violations(self, q: object) -> dict[str, float]:
        """Joint name -> how far (rad, > 0) it lies outside its limits, for the joints that do."""
        a = self.check_q(q)
        over = np.maximum(self._lower - a, a - self._upper)
        return {n: float(v) for n, v in zip(self.joint_names, over, strict=True) if v > 0.0}

    def clamp(self, q: object) -> np.ndarray:
        return np.clip(self.check_q(q), self._lower, self._upper)

    def random_q(self, rng: np.random.Generator, margin_rad: float = 0.0) -> np.ndarray:
        """A uniform random configuration within the limits shrunk by ``margin_rad``."""
        return rng.uniform(self._lower + margin_rad, self._upper - margin_rad)

    def named_pose(self, name: str) -> np.ndarray:
        try:
            return np.array(rd.NAMED_POSES[name], dtype=float)
        except KeyError:
            raise RobotError(f"named pose: expected one of {', '.join(rd.NAMED_POSES)}, got {name!r}") from None

    # ---------------------------------------------------------------- kinematics
    def fk(self, q: object, frame: str = TOOL_FRAME) -> np.ndarray:
        """T_base_frame (4x4): the pose of ``frame`` in ``base_link`` at configuration ``q``."""
        fid = self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, self.check_q(q))
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    def fk_all(self, q: object) -> dict[str, np.ndarray]:
        """T_base_frame for every frame in :data:`FRAME_NAMES`."""
        pin.framesForwardKinematics(self.model, self.data, self.check_q(q))
        return {n: self.data.oMf[i].homogeneous.copy() for n, i in self._frame_ids.items()}

    def frame_pose_world(self, q: object, frame: str, T_world_base: object) -> np.ndarray:
        """T_world_frame = T_world_base @ T_base_frame."""
        return frames.as_transform(T_world_base, "T_world_base") @ self.fk(q, frame)

    def jacobian(self, q: object, frame: str = TOOL_FRAME, T_world_base: object | None = None) -> np.ndarray:
        """The 6x6 frame Jacobian J with ``[v; omega] = J @ qdot``: ``v`` is the velocity of the
        frame's origin and ``omega`` the frame's angular velocity, both expressed in base_link's
        axes (pinocchio's LOCAL_WORLD_ALIGNED), or in world's axes when ``T_world_base`` is given."""
        fid = self.frame_id(frame)
        pin.computeJointJacobians(self.model, self.data, self.check_q(q))
        pin.updateFramePlacement(self.model, self.data, fid)
        J = pin.getFrameJacobian(self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).copy()
        if T_world_base is not None:
            R = frames.as_transform(T_world_base, "T_world_base")[:3, :3]
            J[:3] = R @ J[:3]
            J[3:] = R @ J[3:]
        return J

    # ---------------------------------------------------------------- collision geometry
    def collision_shapes_local(self, gripper_width_m: float = rd.GRIPPER_OPEN_WIDTH_M) -> list[Shape]:
        key = round(_check_width(gripper_width_m), 9)
        if key not in self._local_shapes:
            if len(self._local_shapes) > 64:
                self._local_shapes.clear()
            self._local_shapes[key] = collision_shapes_local(key)
        return self._local_shapes[key]

    def collision_shapes_world(self, q: object, gripper_width_m: float = rd.GRIPPER_OPEN_WIDTH_M,
                               T_world_base: object | None = None, padding_m: float = 0.0) -> list[Shape]:
        """Every collision shape placed at configuration ``q``: ``T_frame_shape`` is T_world_shape
        (``frame == "world"``), or T_base_shape (``frame == "base_link"``) without ``T_world_base``."""
        poses = self.fk_all(q)
        if T_world_base is None:
            T_wb, name = np.eye(4), "base_link"
        else:
            T_wb, name = frames.as_transform(T_world_base, "T_world_base"), "world"
        out: list[Shape] = []
        for s in self.collision_shapes_local(gripper_width_m):
            placed = s.placed(T_wb @ poses[s.link], name)
            out.append(placed.padded(padding_m) if padding_m else placed)
        return out

    def self_collision_pairs(self) -> list[tuple[int, int]]:
        """Index pairs into :meth:`collision_shapes_local` / :meth:`collision_shapes_world` to check."""
        return self_collision_pairs(self.collision_shapes_local())

    def shape_names(self) -> list[str]:
        return [s.name for s in self.collision_shapes_local()]


def shapes_by_name(shapes: Iterable[Shape]) -> dict[str, Shape]:
    return {s.name: s for s in shapes}
