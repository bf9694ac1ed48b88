"""frames.py: conversions checked against each other (round trips on seeded random rotations),
against pinocchio's independent implementations, and against hand-derived values."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from pomona.common import frames as fr
from pomona.common.codec import decode, encode
from pomona.common.messages import Pose

RNG_SEED = 20240613
N = 200


def random_quats(n: int, seed: int = RNG_SEED) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_rotations(n: int, seed: int = RNG_SEED) -> list[np.ndarray]:
    return [fr.quat_xyzw_to_matrix(q) for q in random_quats(n, seed)]


def same_rotation_quat(a: np.ndarray, b: np.ndarray, atol: float = 1e-12) -> bool:
    return bool(np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol))


# ---------------------------------------------------------------- hand-derived reference values


def test_reference_values() -> None:
    s = math.sqrt(0.5)
    # 90 deg about z: x -> y
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(fr.quat_xyzw_to_matrix([0, 0, s, s]), Rz90, atol=1e-15)
    np.testing.assert_allclose(fr.matrix_to_quat_xyzw(Rz90), [0, 0, s, s], atol=1e-15)
    np.testing.assert_allclose(fr.rot_z(math.pi / 2), Rz90, atol=1e-15)
    np.testing.assert_allclose(fr.rpy_to_matrix([0, 0, math.pi / 2]), Rz90, atol=1e-15)
    # 180 deg about x: quaternion (1, 0, 0, 0)
    np.testing.assert_allclose(fr.matrix_to_quat_xyzw(np.diag([1.0, -1.0, -1.0])), [1, 0, 0, 0], atol=1e-15)
    # URDF rpy order: roll about x first, then pitch about y, then yaw about z (fixed axes)
    R = fr.rpy_to_matrix([math.pi / 2, 0.0, math.pi / 2])
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-15)  # roll takes y to z, yaw keeps z
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)  # yaw takes x to y
    # 120 deg about (1,1,1) permutes the axes
    R = fr.axis_angle_to_matrix([1, 1, 1], 2 * math.pi / 3)
    np.testing.assert_allclose(R, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    # rot_y(pi/2) maps z to x
    np.testing.assert_allclose(fr.rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)


def test_mujoco_order() -> None:
    q_xyzw = np.array([0.1, 0.2, 0.3, math.sqrt(1 - 0.14)])
    q_wxyz = fr.quat_xyzw_to_wxyz(q_xyzw)
    np.testing.assert_allclose(q_wxyz, [q_xyzw[3], 0.1, 0.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(fr.quat_wxyz_to_xyzw(q_wxyz), q_xyzw, atol=1e-15)
    # MuJoCo's own converter agrees
    mujoco = pytest.importorskip("mujoco")
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q_wxyz)
    np.testing.assert_allclose(m.reshape(3, 3), fr.quat_xyzw_to_matrix(q_xyzw), atol=1e-14)


# ---------------------------------------------------------------- against pinocchio


def test_quaternion_matches_pinocchio() -> None:
    for q in random_quats(N):
        x, y, z, w = q
        Rp = pin.Quaternion(w, x, y, z).toRotationMatrix()  # pinocchio's ctor is (w, x, y, z)
        np.testing.assert_allclose(fr.quat_xyzw_to_matrix(q), Rp, atol=1e-14)
        qp = pin.Quaternion(Rp).coeffs()  # coeffs() is (x, y, z, w)
        assert same_rotation_quat(fr.matrix_to_quat_xyzw(Rp), np.asarray(qp), atol=1e-12)


def test_rpy_matches_pinocchio() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(N):
        rpy = rng.uniform([-math.pi, -math.pi / 2, -math.pi], [math.pi, math.pi / 2, math.pi])
        np.testing.assert_allclose(fr.rpy_to_matrix(rpy), pin.rpy.rpyToMatrix(*rpy), atol=1e-14)
        np.testing.assert_allclose(fr.matrix_to_rpy(fr.rpy_to_matrix(rpy)), pin.rpy.matrixToRpy(pin.rpy.rpyToMatrix(*rpy)),
                                   atol=1e-9)


def test_rotvec_matches_pinocchio_exp_log() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(N):
        v = rng.normal(size=3)
        v *= rng.uniform(0, math.pi - 1e-3) / np.linalg.norm(v)
        np.testing.assert_allclose(fr.rotvec_to_matrix(v), pin.exp3(v), atol=1e-13)
        np.testing.assert_allclose(fr.matrix_to_rotvec(pin.exp3(v)), pin.log3(pin.exp3(v)), atol=1e-9)
    # tiny angles stay exact
    v = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(fr.matrix_to_rotvec(fr.rotvec_to_matrix(v)), v, atol=1e-18)


def test_transform_matches_pinocchio_se3() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for R in random_rotations(50):
        p = rng.normal(size=3)
        T = fr.make_transform(R, p)
        M = pin.SE3(R, p)
        np.testing.assert_allclose(fr.invert(T), M.inverse().homogeneous, atol=1e-14)
        R2 = random_rotations(1, int(rng.integers(1 << 30)))[0]
        T2 = fr.make_transform(R2, rng.normal(size=3))
        np.testing.assert_allclose(fr.compose(T, T2), (M * pin.SE3(T2)).homogeneous, atol=1e-13)


# ---------------------------------------------------------------- round trips


def test_round_trips_random() -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    for q in random_quats(N, RNG_SEED + 2):
        R = fr.quat_xyzw_to_matrix(q)
        q2 = fr.matrix_to_quat_xyzw(R)
        assert q2[3] >= 0.0
        assert same_rotation_quat(q2, q)
        np.testing.assert_allclose(fr.rpy_to_matrix(fr.matrix_to_rpy(R)), R, atol=1e-12)
        axis, angle = fr.matrix_to_axis_angle(R)
        assert 0.0 <= angle <= math.pi
        np.testing.assert_allclose(np.linalg.norm(axis), 1.0, atol=1e-14)
        np.testing.assert_allclose(fr.axis_angle_to_matrix(axis, angle), R, atol=1e-12)
        np.testing.assert_allclose(fr.rotvec_to_matrix(fr.matrix_to_rotvec(R)), R, atol=1e-12)
        p = rng.normal(size=3)
        T = fr.transform_from_pos_quat(p, q)
        p2, q3 = fr.transform_to_pos_quat(T)
        np.testing.assert_allclose(p2, p, atol=0)
        assert same_rotation_quat(q3, q)
        np.testing.assert_allclose(fr.compose(T, fr.invert(T)), np.eye(4), atol=1e-13)
        np.testing.assert_allclose(fr.quat_wxyz_to_xyzw(fr.quat_xyzw_to_wxyz(q)), q, atol=1e-15)
        # quaternion product matches matrix product
        q_other = random_quats(1, int(rng.integers(1 << 30)))[0]
        np.testing.assert_allclose(fr.quat_xyzw_to_matrix(fr.quat_multiply_xyzw(q, q_other)),
                                   R @ fr.quat_xyzw_to_matrix(q_other), atol=1e-13)
        np.testing.assert_allclose(fr.quat_xyzw_to_matrix(fr.quat_conjugate_xyzw(q)), R.T, atol=1e-14)


def test_round_trip_edge_rotations() -> None:
    """Angles of exactly 0 and pi, and the gimbal lock of rpy."""
    for R in (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
              fr.axis_angle_to_matrix([1, 1, 0], math.pi), fr.rpy_to_matrix([0.3, math.pi / 2, 0.2]),
              fr.rpy_to_matrix([0.3, -math.pi / 2, 0.2])):
        np.testing.assert_allclose(fr.quat_xyzw_to_matrix(fr.matrix_to_quat_xyzw(R)), R, atol=1e-14)
        np.testing.assert_allclose(fr.rpy_to_matrix(fr.matrix_to_rpy(R)), R, atol=1e-12)
        np.testing.assert_allclose(fr.rotvec_to_matrix(fr.matrix_to_rotvec(R)), R, atol=1e-12)
    assert fr.matrix_to_axis_angle(np.diag([1.0, -1.0, -1.0]))[1] == pytest.approx(math.pi, abs=1e-15)


def test_pose_message_round_trip() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for R in random_rotations(20):
        T = fr.make_transform(R, rng.normal(size=3))
        pose = fr.matrix_to_pose(T)
        assert isinstance(pose, Pose)
        back = decode(encode(pose), Pose)
        np.testing.assert_allclose(fr.pose_to_matrix(back), T, atol=1e-14)


def test_transform_points() -> None:
    rng = np.random.default_rng(RNG_SEED)
    T = fr.make_transform(random_rotations(1)[0], rng.normal(size=3))
    pts = rng.normal(size=(10, 3))
    out = fr.transform_points(T, pts)
    for p, o in zip(pts, out, strict=True):
        np.testing.assert_allclose((T @ np.append(p, 1.0))[:3], o, atol=1e-14)
        np.testing.assert_allclose(fr.transform_points(T, p), o, atol=1e-14)
    np.testing.assert_allclose(fr.transform_points(fr.invert(T), out), pts, atol=1e-13)


# ---------------------------------------------------------------- frames from an axis


def test_frame_from_z_axis_general_and_degenerate() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(N):
        z = rng.normal(size=3)
        hint = rng.normal(size=3)
        R = fr.frame_from_z_axis(z, hint)
        fr.as_rotation_matrix(R, tol=1e-12)
        np.testing.assert_allclose(R[:, 2], z / np.linalg.norm(z), atol=1e-14)
        assert np.dot(R[:, 0], hint) >= 0.0  # x is the hint's projection, not its opposite
        assert abs(np.dot(R[:, 1], hint)) < 1e-12  # the hint lies in the x-z plane
    # z parallel or anti-parallel to the hint (world z looking straight up or down)
    for z_d, hint_d in (([0, 0, 1], [0, 0, 1]), ([0, 0, -2], [0, 0, 1]), ([1, 0, 0], [1, 0, 0]),
                    ([0, 0, 1], [0, 0, 1 + 1e-9]), ([0, 0, 1], np.cross([0, 0, 1], [0, 0, 1])),
                    ([0, 0, -1], [0, 0, 0])):
        R = fr.frame_from_z_axis(z_d, hint_d)
        fr.as_rotation_matrix(R, tol=1e-12)
        np.testing.assert_allclose(R[:, 2], np.asarray(z_d) / np.linalg.norm(z_d), atol=1e-14)
        assert np.all(np.isfinite(R))
    # the grasp-frame recipe of docs/FRAMES.md: x = cross(world z, v) is horizontal
    for v in ([0.2, 0.9, 0.4], [-0.5, 0.1, -0.8], [0.0, 1.0, 0.0]):
        R = fr.frame_from_z_axis(v, np.cross([0, 0, 1], v))
        assert abs(R[2, 0]) < 1e-15
    # nearly parallel but not within tolerance: still uses the hint
    R = fr.frame_from_z_axis([0, 0, 1], [1e-3, 0, 1])
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)


def _frame_from_z_axis_numpy(z_axis: object, x_hint: object, parallel_tol: float = 1e-6) -> np.ndarray:
    """frame_from_z_axis as it was written with numpy's vector calls (the reference of the scalar one).

    Dot products and norms are numpy's elementwise product and sum, not ``np.dot`` / ``np.linalg.norm``:
    those go to the BLAS, whose kernel (chosen by CPU, or by ``OPENBLAS_CORETYPE``) rounds differently,
    so the reference itself moved by 1-2 ulp from one environment to the next."""
    def dot(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.sum(a * b))

    def norm(a: np.ndarray) -> float:
        return float(np.sqrt(dot(a, a)))

    z = np.asarray(z_axis, float)
    z = z / norm(z)
    h = np.asarray(x_hint, float)
    nh = norm(h)
    x = h / nh - dot(h / nh, z) * z if nh > 1e-12 else np.zeros(3)
    if norm(x) <= parallel_tol:
        for cand in np.eye(3):
            if abs(dot(cand, z)) < 0.9:
                x = cand - dot(cand, z) * z
                break
    x /= norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def test_frame_from_z_axis_matches_the_numpy_formulation() -> None:
    rng = np.random.default_rng(RNG_SEED)
    cases = [(rng.normal(size=3) * rng.uniform(1e-3, 1e3), rng.normal(size=3)) for _ in range(2000)]
    cases += [(z, np.cross([0.0, 0.0, 1.0], z)) for z in rng.normal(size=(500, 3))]  # the grasp recipe
    cases += [([0, 0, 1], [0, 0, 1]), ([0, 0, -2], [0, 0, 1]), ([1, 0, 0], [2, 0, 0]), ([0, 0, 1], [0, 0, 0]),
              ([0, 0, 1], [1e-3, 0, 1]), ([0.3, 0.1, 0.9], (1.0, 0.0, 0.0))]
    for z, hint in cases:
        np.testing.assert_allclose(fr.frame_from_z_axis(z, hint), _frame_from_z_axis_numpy(z, hint), rtol=0,
                                   atol=4 * np.finfo(np.float64).eps)
    # list, tuple and integer inputs too; the result is a fresh float64 array
    R = fr.frame_from_z_axis((0, 1, 0), [1, 0, 0])
    assert R.dtype == np.float64 and R.shape == (3, 3)
    np.testing.assert_array_equal(R, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])


def test_rotation_between_vectors() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(N):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = fr.rotation_between_vectors(a, b)
        fr.as_rotation_matrix(R, tol=1e-12)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        axis, _ = fr.matrix_to_axis_angle(R)
        assert abs(axis @ a) < 1e-9 * np.linalg.norm(a)  # the smallest rotation turns about a normal of a
    # reference value: z onto x is a quarter turn about +y
    np.testing.assert_allclose(fr.rotation_between_vectors([0, 0, 1], [1, 0, 0]), fr.rot_y(math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(fr.rotation_between_vectors([0, 0, 1], [0, 0, 3]), np.eye(3), atol=0)
    for a_list in ([0, 0, 1], [1, 0, 0], [0.3, -0.2, 0.9]):
        a = np.asarray(a_list, dtype=float)
        R = fr.rotation_between_vectors(a, -a)  # anti-parallel: still a proper half turn
        fr.as_rotation_matrix(R, tol=1e-12)
        np.testing.assert_allclose(R @ a, -np.asarray(a, dtype=float), atol=1e-12)
        assert fr.matrix_to_axis_angle(R)[1] == pytest.approx(math.pi)
    with pytest.raises(fr.FrameError, match="b: expected a non-zero"):
        fr.rotation_between_vectors([1, 0, 0], [0, 0, 0])


def test_look_at() -> None:
    T = fr.look_at([1.0, 2.0, 3.0], [1.0, 3.0, 3.0], x_hint=[0, 0, -1])
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 0], [0, 0, -1], atol=1e-15)
    with pytest.raises(fr.FrameError, match="distinct"):
        fr.look_at([1, 2, 3], [1, 2, 3])


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: fr.quat_xyzw_to_matrix([0, 0, 1]), r"quaternion_xyzw: expected shape \(4,\)"),
        (lambda: fr.quat_xyzw_to_matrix([0, 0, 0, 2]), "unit quaternion"),
        (lambda: fr.quat_xyzw_to_matrix([0, 0, 0, float("nan")]), "finite"),
        (lambda: fr.quat_xyzw_to_matrix("abcd"), "numeric"),
        (lambda: fr.matrix_to_quat_xyzw(np.eye(3) * 1.01), "orthonormal"),
        (lambda: fr.matrix_to_quat_xyzw(np.diag([1.0, 1.0, -1.0])), "right-handed"),
        (lambda: fr.matrix_to_quat_xyzw(np.eye(4)), r"expected shape \(3, 3\)"),
        (lambda: fr.invert(np.zeros((4, 4))), "bottom row"),
        (lambda: fr.invert(np.eye(3)), r"expected shape \(4, 4\)"),
        (lambda: fr.compose(np.eye(4), np.ones((4, 4))), r"transforms\[1\]"),
        (lambda: fr.frame_from_z_axis([0, 0, 0]), "non-zero"),
        (lambda: fr.frame_from_z_axis([0, 0, float("nan")]), "z_axis: expected finite"),
        (lambda: fr.frame_from_z_axis([0, 1]), r"z_axis: expected shape \(3,\)"),
        (lambda: fr.frame_from_z_axis("up"), "z_axis: expected a numeric array"),
        (lambda: fr.frame_from_z_axis([0, 0, 1], [1, float("inf"), 0]), "x_hint: expected finite"),
        (lambda: fr.frame_from_z_axis([0, 0, 1], [[1, 0, 0]]), r"x_hint: expected shape \(3,\)"),
        (lambda: fr.axis_angle_to_matrix([0, 0, 0], 1.0), "non-zero"),
        (lambda: fr.transform_points(np.eye(4), np.zeros((3, 4))), r"\(N, 3\)"),
        (lambda: fr.pose_to_matrix(np.eye(4)), "Pose message"),
        (lambda: fr.quat_wxyz_to_xyzw([2, 0, 0, 0]), "quaternion_wxyz"),
    ],
)
def test_bad_input_names_the_problem(call, match) -> None:
    with pytest.raises(fr.FrameError, match=match):
        call()


def test_near_unit_inputs_accepted_and_cleaned() -> None:
    q = np.array([0.0, 0.0, 0.0, 1.0 + 5e-7])
    np.testing.assert_allclose(fr.quat_xyzw_to_matrix(q), np.eye(3), atol=1e-15)
    R = fr.rot_z(0.3) + 1e-4  # far off orthonormal
    with pytest.raises(fr.FrameError):
        fr.as_rotation_matrix(R)
    Rn = fr.orthonormalize(R)
    fr.as_rotation_matrix(Rn, tol=1e-12)
    assert fr.rotation_angle_between(Rn, fr.rot_z(0.3)) < 1e-3
    assert fr.rotation_angle_between(fr.rot_x(0.2), fr.rot_x(-0.5)) == pytest.approx(0.7, abs=1e-12)
