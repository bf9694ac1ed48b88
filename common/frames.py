"""Rotations and rigid transforms: the one module in Pomona that converts between representations.

Conventions (see ``docs/FRAMES.md``):

* Quaternions are ``(x, y, z, w)`` everywhere in our code and on the wire. MuJoCo's
  ``(w, x, y, z)`` is converted only here (:func:`quat_wxyz_to_xyzw`, :func:`quat_xyzw_to_wxyz`).
* ``T_a_b`` (a 4x4 homogeneous matrix) is the pose of frame ``b`` in frame ``a``: it maps
  b-coordinates to a-coordinates, ``p_a = T_a_b @ [p_b, 1]``. Compose as ``T_a_c = T_a_b @ T_b_c``.
* ``rpy`` is URDF's fixed-axis roll-pitch-yaw: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
* Rotation vectors / axis-angle follow the right-hand rule.

Every public function validates its inputs and raises :class:`FrameError` (a ``ValueError``)
naming the argument and what was expected: the shape, finite values, a unit quaternion, an
orthonormal right-handed matrix, a homogeneous bottom row. Nothing here mutates its inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # messages imports codec; keep frames importable on its own
    from .messages import Pose

__all__ = [
    "QUAT_TOL",
    "ROT_TOL",
    "FrameError",
    "as_quat_xyzw",
    "as_rotation_matrix",
    "as_transform",
    "as_vector3",
    "axis_angle_to_matrix",
    "compose",
    "frame_from_z_axis",
    "invert",
    "look_at",
    "make_transform",
    "matrix_to_axis_angle",
    "matrix_to_pose",
    "matrix_to_quat_xyzw",
    "matrix_to_rotvec",
    "matrix_to_rpy",
    "orthonormalize",
    "pose_to_matrix",
    "quat_conjugate_xyzw",
    "quat_multiply_xyzw",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_matrix",
    "quat_xyzw_to_wxyz",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_angle_between",
    "rotation_between_vectors",
    "rotvec_to_matrix",
    "rpy_to_matrix",
    "transform_from_pos_quat",
    "transform_points",
    "transform_to_pos_quat",
]

QUAT_TOL = 1e-6
"""Largest accepted | |q| - 1 | for a quaternion input (it is then renormalised)."""

ROT_TOL = 1e-6
"""Largest accepted max|R^T R - I| for a rotation-matrix input."""


class FrameError(ValueError):
    """A rotation or transform input is malformed. ``argument`` names it, ``expected`` says what was wanted."""

    def __init__(self, argument: str, expected: str, got: str = "") -> None:
        self.argument = argument
        self.expected = expected
        self.got = got
        msg = f"{argument}: expected {expected}"
        if got:
            msg += f", got {got}"
        super().__init__(msg)


# --------------------------------------------------------------------------- validation


def _as_array(x: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise FrameError(name, f"a numeric array of shape {shape}", f"{type(x).__name__} ({e})") from None
    if a.shape != shape:
        raise FrameError(name, f"shape {shape}", f"shape {a.shape}")
    if not np.isfinite(a).all():
        raise FrameError(name, "finite values", f"{a.tolist()}")
    return a


def as_vector3(v: object, name: str = "vector") -> np.ndarray:
    """A finite float64 3-vector (a copy)."""
    return _as_array(v, (3,), name).copy()


def as_quat_xyzw(q: object, name: str = "quaternion_xyzw", tol: float = QUAT_TOL) -> np.ndarray:
    """A unit quaternion (x, y, z, w), renormalised; raises if its norm is off by more than ``tol``."""
    a = _as_array(q, (4,), name)
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > tol:
        raise FrameError(name, f"a unit quaternion (x, y, z, w) (| |q| - 1 | <= {tol:g})", f"norm {n:.9g}")
    return a / n


def as_rotation_matrix(R: object, name: str = "rotation", tol: float = ROT_TOL) -> np.ndarray:
    """A 3x3 proper rotation matrix (orthonormal within ``tol``, determinant +1), as float64 copy."""
    a = _as_array(R, (3, 3), name)
    err = float(np.max(np.abs(a.T @ a - np.eye(3))))
    if err > tol:
        raise FrameError(name, f"an orthonormal 3x3 matrix (max|R^T R - I| <= {tol:g})", f"max|R^T R - I| = {err:.3g}")
    det = float(np.linalg.det(a))
    if det <= 0.0:
        raise FrameError(name, "a right-handed rotation (det +1)", f"det {det:.6g}")
    return a.copy()


def as_transform(T: object, name: str = "transform", tol: float = ROT_TOL) -> np.ndarray:
    """A 4x4 homogeneous rigid transform (rotation block validated, bottom row exactly-ish [0 0 0 1])."""
    a = _as_array(T, (4, 4), name)
    if not np.allclose(a[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9, rtol=0.0):
        raise FrameError(name, "a homogeneous bottom row [0, 0, 0, 1]", f"{a[3].tolist()}")
    as_rotation_matrix(a[:3, :3], name + "[:3, :3]", tol)
    out = a.copy()
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def orthonormalize(R: object, name: str = "rotation") -> np.ndarray:
    """The nearest proper rotation to a roughly orthonormal 3x3 matrix (SVD projection)."""
    a = _as_array(R, (3, 3), name)
    u, _, vt = np.linalg.svd(a)
    d = np.sign(np.linalg.det(u @ vt))
    if d == 0:
        raise FrameError(name, "a matrix of rank 3", "a singular matrix")
    return u @ np.diag([1.0, 1.0, d]) @ vt


# --------------------------------------------------------------------------- elementary rotations


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- quaternions


def quat_xyzw_to_matrix(q_xyzw: object) -> np.ndarray:
    """Unit quaternion (x, y, z, w) to a 3x3 rotation matrix."""
    x, y, z, w = as_quat_xyzw(q_xyzw)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array(
        [
            [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
            [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
            [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
        ]
    )


def matrix_to_quat_xyzw(R: object) -> np.ndarray:
    """3x3 rotation matrix to the unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
    m = as_rotation_matrix(R)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


def quat_multiply_xyzw(a_xyzw: object, b_xyzw: object) -> np.ndarray:
    """Hamilton product a*b (rotation b first, then a), both (x, y, z, w)."""
    ax, ay, az, aw = as_quat_xyzw(a_xyzw, "a_xyzw")
    bx, by, bz, bw = as_quat_xyzw(b_xyzw, "b_xyzw")
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate_xyzw(q_xyzw: object) -> np.ndarray:
    """The inverse rotation of a unit quaternion (x, y, z, w)."""
    x, y, z, w = as_quat_xyzw(q_xyzw)
    return np.array([-x, -y, -z, w])


def quat_wxyz_to_xyzw(q_wxyz: object) -> np.ndarray:
    """MuJoCo's (w, x, y, z) to our (x, y, z, w). The only place this reordering happens."""
    a = as_quat_xyzw(np.roll(_as_array(q_wxyz, (4,), "quaternion_wxyz"), -1), "quaternion_wxyz")
    return a


def quat_xyzw_to_wxyz(q_xyzw: object) -> np.ndarray:
    """Our (x, y, z, w) to MuJoCo's (w, x, y, z)."""
    return np.roll(as_quat_xyzw(q_xyzw), 1)


# --------------------------------------------------------------------------- rpy and axis-angle


def rpy_to_matrix(rpy: object) -> np.ndarray:
    """URDF fixed-axis roll, pitch, yaw (rad) to ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = _as_array(rpy, (3,), "rpy")
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def matrix_to_rpy(R: object) -> np.ndarray:
    """Rotation matrix to URDF roll, pitch, yaw with pitch in [-pi/2, pi/2].

    At the gimbal lock (|pitch| = pi/2) roll is set to 0 and the remaining angle goes to yaw.
    """
    m = as_rotation_matrix(R)
    cp = math.hypot(m[0, 0], m[1, 0])
    pitch = math.atan2(-m[2, 0], cp)
    if cp > 1e-9:
        roll = math.atan2(m[2, 1], m[2, 2])
        yaw = math.atan2(m[1, 0], m[0, 0])
    else:  # pitch = +-pi/2: only yaw -+ roll is defined
        roll = 0.0
        yaw = math.atan2(-m[0, 1], m[1, 1])
    return np.array([roll, pitch, yaw])


def axis_angle_to_matrix(axis: object, angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about ``axis`` (any non-zero length; it is normalised)."""
    a = _as_array(axis, (3,), "axis")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise FrameError("axis", "a non-zero 3-vector", f"{a.tolist()}")
    if not math.isfinite(angle_rad):
        raise FrameError("angle_rad", "a finite angle", repr(angle_rad))
    return rotvec_to_matrix(a / n * angle_rad)


def rotvec_to_matrix(rotvec: object) -> np.ndarray:
    """Rotation vector (axis * angle, rad) to a rotation matrix (Rodrigues; exact near 0)."""
    v = _as_array(rotvec, (3,), "rotvec")
    theta = float(np.linalg.norm(v))
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(theta) / theta * K + (1.0 - math.cos(theta)) / theta**2 * K @ K


def matrix_to_axis_angle(R: object) -> tuple[np.ndarray, float]:
    """Rotation matrix to (unit axis, angle in [0, pi]). For the identity the axis is +z."""
    x, y, z, w = matrix_to_quat_xyzw(R)
    s = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(s, w)
    if s < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return np.array([x, y, z]) / s, angle


def matrix_to_rotvec(R: object) -> np.ndarray:
    """Rotation matrix to its rotation vector (axis * angle, |angle| <= pi)."""
    axis, angle = matrix_to_axis_angle(R)
    return axis * angle


def rotation_angle_between(Ra: object, Rb: object) -> float:
    """The angle (rad, in [0, pi]) of the rotation taking ``Ra`` to ``Rb``."""
    A = as_rotation_matrix(Ra, "Ra")
    B = as_rotation_matrix(Rb, "Rb")
    return matrix_to_axis_angle(orthonormalize(A.T @ B))[1]


# --------------------------------------------------------------------------- homogeneous transforms


def make_transform(rotation: object | None = None, translation: object | None = None) -> np.ndarray:
    """4x4 transform from a 3x3 rotation (default identity) and a translation (default 0)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = as_rotation_matrix(rotation)
    if translation is not None:
        T[:3, 3] = as_vector3(translation, "translation")
    return T


def transform_from_pos_quat(position_m: object, quat_xyzw: object) -> np.ndarray:
    """4x4 transform from a position and a quaternion (x, y, z, w)."""
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(quat_xyzw)
    T[:3, 3] = as_vector3(position_m, "position_m")
    return T


def transform_to_pos_quat(T: object) -> tuple[np.ndarray, np.ndarray]:
    """4x4 transform to (position (3,), quaternion (x, y, z, w) with w >= 0)."""
    M = as_transform(T)
    return M[:3, 3].copy(), matrix_to_quat_xyzw(M[:3, :3])


def compose(*transforms: object) -> np.ndarray:
    """Product of 4x4 transforms left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    out = np.eye(4)
    for i, T in enumerate(transforms):
        out = out @ as_transform(T, f"transforms[{i}]")
    return out


def invert(T: object) -> np.ndarray:
    """Inverse of a rigid transform: ``invert(T_a_b) == T_b_a``."""
    M = as_transform(T)
    out = np.eye(4)
    out[:3, :3] = M[:3, :3].T
    out[:3, 3] = -M[:3, :3].T @ M[:3, 3]
    return out


def transform_points(T: object, points: object) -> np.ndarray:
    """Apply ``T_a_b`` to points (N, 3) or (3,) given in b; returns them in a."""
    M = as_transform(T)
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError("points", "a numeric array of shape (N, 3) or (3,)", type(points).__name__) from None
    if p.shape == (3,):
        return M[:3, :3] @ p + M[:3, 3]
    if p.ndim != 2 or p.shape[1] != 3:
        raise FrameError("points", "shape (N, 3) or (3,)", f"shape {p.shape}")
    return p @ M[:3, :3].T + M[:3, 3]


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """A :class:`~pomona.common.messages.Pose` message to a 4x4 transform."""
    try:
        position, quat = pose.position_m, pose.quaternion_xyzw
    except AttributeError:
        raise FrameError("pose", "a Pose message (position_m, quaternion_xyzw)", type(pose).__name__) from None
    return transform_from_pos_quat(position, quat)


def matrix_to_pose(T: object) -> Pose:
    """A 4x4 transform to a :class:`~pomona.common.messages.Pose` message (w >= 0)."""
    from .messages import Pose

    p, q = transform_to_pos_quat(T)
    return Pose(position_m=p, quaternion_xyzw=q)


# --------------------------------------------------------------------------- frames from an axis


_FALLBACK_HINTS = (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))


def frame_from_z_axis(z_axis: object, x_hint: Sequence[float] | np.ndarray = (1.0, 0.0, 0.0),
                      *, parallel_tol: float = 1e-6) -> np.ndarray:
    """A rotation whose third column is ``z_axis`` (normalised) and whose x axis is ``x_hint``
    projected onto the plane normal to z (Gram-Schmidt); y = z x x completes a right-handed frame.

    Degenerate case: when ``x_hint`` is (anti)parallel to z (|sin| <= ``parallel_tol`` after
    normalising) or zero (e.g. ``cross(world_z, z)`` for a vertical z), the hint is replaced by the first of world x, y, z that is far from parallel
    (``|dot| < 0.9``), so the result is always defined and deterministic.

    Written in scalar arithmetic on the three components (the IK builds tens of these per plan request:
    about 10 us a call against 130 us with numpy's small-array calls); ``tests/test_frames.py`` holds it
    to the numpy formulation.
    """
    zx, zy, zz = _finite3(z_axis, "z_axis")
    nz = math.sqrt(zx * zx + zy * zy + zz * zz)
    if nz < 1e-12:
        raise FrameError("z_axis", "a non-zero 3-vector", f"{[zx, zy, zz]}")
    zx, zy, zz = zx / nz, zy / nz, zz / nz
    hx, hy, hz = _finite3(x_hint, "x_hint")
    nh = math.sqrt(hx * hx + hy * hy + hz * hz)
    if nh > 1e-12:
        hx, hy, hz = hx / nh, hy / nh, hz / nh
        d = hx * zx + hy * zy + hz * zz
        xx, xy, xz = hx - d * zx, hy - d * zy, hz - d * zz
    else:
        xx = xy = xz = 0.0
    if math.sqrt(xx * xx + xy * xy + xz * xz) <= parallel_tol:
        for cx, cy, cz in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
            d = cx * zx + cy * zy + cz * zz
            if abs(d) < 0.9:
                xx, xy, xz = cx - d * zx, cy - d * zy, cz - d * zz
                break
    nx = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / nx, xy / nx, xz / nx
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx  # y = z x x
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


def _finite3(v: object, name: str) -> tuple[float, float, float]:
    """The three components of a finite 3-vector as floats (the errors are :func:`_as_array`'s)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is not None and a.shape == (3,):
        x, y, z = a.tolist()
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            return x, y, z
    x, y, z = _as_array(v, (3,), name).tolist()  # raises the FrameError that names what is wrong
    return x, y, z


def rotation_between_vectors(a: object, b: object) -> np.ndarray:
    """The smallest rotation R with ``R @ a_hat == b_hat`` (about ``a x b`` by the angle between them).

    Degenerate cases: parallel vectors give the identity; anti-parallel ones give a half turn about
    an axis normal to ``a`` (the normalised ``a x e``, for the first of world x, y, z with
    ``|a_hat . e| < 0.9``), so the result is always a valid, deterministic rotation.
    """
    u = _as_array(a, (3,), "a")
    v = _as_array(b, (3,), "b")
    nu, nv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if nu < 1e-12:
        raise FrameError("a", "a non-zero 3-vector", f"{u.tolist()}")
    if nv < 1e-12:
        raise FrameError("b", "a non-zero 3-vector", f"{v.tolist()}")
    u, v = u / nu, v / nv
    c = np.cross(u, v)
    s = float(np.linalg.norm(c))
    angle = math.atan2(s, float(u @ v))
    if s > 1e-9:
        return rotvec_to_matrix(c / s * angle)
    if angle < 1.0:
        return np.eye(3)
    for cand in _FALLBACK_HINTS:
        if abs(float(u @ cand)) < 0.9:
            axis = np.cross(u, cand)
            return axis_angle_to_matrix(axis, math.pi)
    raise AssertionError("unreachable: one of x, y, z is never parallel to a unit vector")


def look_at(origin: object, target: object, x_hint: Sequence[float] | np.ndarray = (1.0, 0.0, 0.0),
            *, parallel_tol: float = 1e-6) -> np.ndarray:
    """4x4 transform at ``origin`` whose z axis points at ``target`` (x from ``x_hint``, see
    :func:`frame_from_z_axis` for the degenerate case). Raises if origin and target coincide."""
    o = as_vector3(origin, "origin")
    t = as_vector3(target, "target")
    d = t - o
    if float(np.linalg.norm(d)) < 1e-12:
        raise FrameError("target", "a point distinct from origin", f"{t.tolist()} == origin")
    T = np.eye(4)
    T[:3, :3] = frame_from_z_axis(d, x_hint, parallel_tol=parallel_tol)
    T[:3, 3] = o
    return T
