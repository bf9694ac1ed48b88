"""robot.py: FK of the named poses and q=0 against the facts file, reach, Jacobians against
finite differences, limits, the collision geometry (data and coal GeometryModel agree), the
camera mount, and the emitted URDF parsed by pinocchio."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest
from pomona.common import frames as fr
from pomona.common import robot_description as rd
from pomona.common.robot import (
    CAMERA_OPTICAL_FRAME,
    FRAME_NAMES,
    TOOL_FRAME,
    BoxShape,
    CapsuleShape,
    Gen3Lite,
    RobotError,
    build_geometry_model,
    finger_boxes_local,
    self_collision_pairs,
)
from pomona.common.urdf import gen3_lite_urdf

SEED = 7
GRIPPER_BASE = "gripper_base_link"
FACTS_TOL_M = 1e-4  # the facts file rounds to 0.1 mm


@pytest.fixture(scope="module")
def robot() -> Gen3Lite:
    return Gen3Lite()


# ---------------------------------------------------------------- FK against the facts file (section 1c)


def test_fk_named_poses(robot: Gen3Lite) -> None:
    T = robot.fk(robot.named_pose("home"))
    np.testing.assert_allclose(T[:3, 3], [0.4388, 0.1935, 0.4488], atol=FACTS_TOL_M)
    np.testing.assert_allclose(T[:3, 2], [0.50, 0.87, -0.01], atol=0.005)  # facts: 2 decimals
    T = robot.fk(robot.named_pose("retract"))
    np.testing.assert_allclose(T[:3, 3], [0.1633, -0.0703, 0.1404], atol=FACTS_TOL_M)
    assert T[2, 2] < -0.9  # "pointing down"
    T = robot.fk(robot.named_pose("vertical"))
    np.testing.assert_allclose(T[:3, 3], [0.057, -0.01, 1.00325], atol=FACTS_TOL_M)
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-4)


def test_fk_q0_frame_table(robot: Gen3Lite) -> None:
    poses = robot.fk_all(np.zeros(6))
    expect = {  # child link frame = joint frame
        "shoulder_link": ((0, 0, 0.12825), (0, 0, 1)),
        "arm_link": ((0, -0.03, 0.24325), (0, -1, 0)),
        "forearm_link": ((0, -0.03, 0.52325), (0, 1, 0)),
        "lower_wrist_link": ((0, -0.01, 0.66325), (0, 0, 1)),
        "upper_wrist_link": ((0.0285, -0.01, 0.76825), (1, 0, 0)),
        "end_effector_link": ((0.057, -0.01, 0.87325), (0, 0, 1)),
        "gripper_base_link": ((0.057, -0.01, 0.87325), (0, 0, 1)),
        "tool_frame": ((0.057, -0.01, 1.00325), (0, 0, 1)),
    }
    for name, (xyz, axis) in expect.items():
        np.testing.assert_allclose(poses[name][:3, 3], xyz, atol=FACTS_TOL_M, err_msg=name)
        np.testing.assert_allclose(poses[name][:3, 2], axis, atol=1e-4, err_msg=name)
    # facts 1b: tool_frame +x equals gripper_base_link +y
    np.testing.assert_allclose(poses["tool_frame"][:3, 0], poses["gripper_base_link"][:3, 1], atol=1e-9)


def test_fk_all_frames_consistent(robot: Gen3Lite) -> None:
    rng = np.random.default_rng(SEED)
    q = robot.random_q(rng)
    poses = robot.fk_all(q)
    assert set(poses) == set(FRAME_NAMES)
    for name in FRAME_NAMES:
        np.testing.assert_allclose(robot.fk(q, name), poses[name], atol=1e-15)
        fr.as_transform(poses[name], name, tol=1e-12)


def test_reach(robot: Gen3Lite) -> None:
    q0 = np.zeros(6)
    stretched = np.linalg.norm(robot.fk(q0)[:3, 3] - robot.fk(q0, "arm_link")[:3, 3])
    assert stretched == pytest.approx(0.7624, abs=FACTS_TOL_M)
    assert stretched == pytest.approx(rd.REACH_M, abs=FACTS_TOL_M)
    rng = np.random.default_rng(SEED)
    dist = [np.linalg.norm(robot.fk(q)[:3, 3] - robot.fk(q, "arm_link")[:3, 3])
            for q in (robot.random_q(rng) for _ in range(2000))]
    # the lateral offsets (0.010, 0.057 m) let a bent wrist add only a little to the stretched reach
    assert stretched - 0.01 < max(dist) < stretched * 1.005
    radius = [np.linalg.norm(robot.fk(robot.random_q(rng))[:2, 3]) for _ in range(2000)]
    assert max(radius) < 0.7627  # facts: largest horizontal radius over 100k samples is 0.7626


def test_frame_pose_world(robot: Gen3Lite) -> None:
    T_world_base = fr.make_transform(fr.rot_z(0.7), [0.1, -0.2, 0.35])
    q = robot.named_pose("home")
    np.testing.assert_allclose(robot.frame_pose_world(q, TOOL_FRAME, T_world_base),
                               T_world_base @ robot.fk(q), atol=1e-15)


# ---------------------------------------------------------------- Jacobians against finite differences


@pytest.mark.parametrize("frame", [TOOL_FRAME, CAMERA_OPTICAL_FRAME, "upper_wrist_link", "arm_link"])
def test_jacobian_finite_differences(robot: Gen3Lite, frame: str) -> None:
    rng = np.random.default_rng(SEED)
    h = 1e-6
    T_world_base = fr.make_transform(fr.rot_z(-1.1) @ fr.rot_x(0.2), [0.3, 0.1, 0.5])
    for _ in range(20):
        q = robot.random_q(rng)
        for T_wb in (None, T_world_base):
            J = robot.jacobian(q, frame, T_wb)
            Jfd = np.zeros((6, 6))
            for i in range(6):
                dq = np.zeros(6)
                dq[i] = h
                Tp, Tm = robot.fk(q + dq, frame), robot.fk(q - dq, frame)
                if T_wb is not None:
                    Tp, Tm = T_wb @ Tp, T_wb @ Tm
                Jfd[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
                Jfd[3:, i] = fr.matrix_to_rotvec(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
            # central differences: truncation O(h^2) ~ 1e-12, rounding ~ eps/h ~ 1e-10
            np.testing.assert_allclose(J, Jfd, atol=1e-8, err_msg=f"{frame} q={q}")


# ---------------------------------------------------------------- limits and validation


def test_limits(robot: Gen3Lite) -> None:
    np.testing.assert_array_equal(robot.upper_limits_rad, [2.68, 2.61, 2.61, 2.60, 2.53, 2.60])
    np.testing.assert_array_equal(robot.lower_limits_rad, -robot.upper_limits_rad)
    np.testing.assert_array_equal(robot.velocity_limits_rad_s, [1.6, 1.6, 1.6, 1.6, 1.6, 3.2])
    np.testing.assert_array_equal(robot.acceleration_limits_rad_s2, [0.86, 0.43, 0.34, 0.86, 8.6, 8.6])
    np.testing.assert_array_equal(robot.model.upperPositionLimit, robot.upper_limits_rad)
    np.testing.assert_array_equal(robot.model.velocityLimit, robot.velocity_limits_rad_s)
    for name in rd.NAMED_POSES:
        assert robot.within_limits(robot.named_pose(name))
    q = np.zeros(6)
    q[4] = 2.54
    assert not robot.within_limits(q)
    assert robot.within_limits(q, tol_rad=0.02)
    assert robot.limit_violations(q) == {"joint_5": pytest.approx(0.01)}
    np.testing.assert_allclose(robot.clamp(q)[4], 2.53)
    robot.upper_limits_rad[0] = 99.0  # accessors return copies
    assert robot.upper_limits_rad[0] == 2.68


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda r: r.fk(np.zeros(5)), r"expected shape \(6,\)"),
        (lambda r: r.fk([0, 0, 0, 0, 0, float("nan")]), "finite"),
        (lambda r: r.fk(np.zeros(6), "tool"), "expected one of base_link"),
        (lambda r: r.jacobian("abc"), "joint angles"),
        (lambda r: r.named_pose("candle"), "home"),
        (lambda r: r.collision_shapes_world(np.zeros(6), gripper_width_m=0.2), "gripper_width_m"),
        (lambda r: r.frame_pose_world(np.zeros(6), TOOL_FRAME, np.eye(3)), "T_world_base"),
    ],
)
def test_bad_input(robot: Gen3Lite, call, match) -> None:
    with pytest.raises((RobotError, fr.FrameError), match=match):
        call(robot)


# ---------------------------------------------------------------- collision geometry


def test_capsules_match_description(robot: Gen3Lite) -> None:
    shapes = robot.collision_shapes_local()
    caps = [s for s in shapes if isinstance(s, CapsuleShape)]
    assert len(caps) == len(rd.CAPSULES)
    for s, spec in zip(caps, rd.CAPSULES, strict=True):
        p0, p1 = s.endpoints()
        np.testing.assert_allclose(p0, spec.p0, atol=1e-15)
        np.testing.assert_allclose(p1, spec.p1, atol=1e-15)
        assert s.radius_m == spec.radius_m


def test_finger_boxes_follow_opening() -> None:
    left, right = finger_boxes_local(rd.GRIPPER_OPEN_WIDTH_M)
    for box, sign in ((left, 1.0), (right, -1.0)):
        y_outer = box.T_frame_shape[1, 3] + sign * box.half_extents_m[1]
        z_top = box.T_frame_shape[2, 3] + box.half_extents_m[2]
        assert y_outer == pytest.approx(sign * 0.0925)  # envelope, facts 1d
        assert z_top == pytest.approx(0.1411)
        assert box.half_extents_m[0] == rd.FINGER_HALF_THICKNESS_M
    prev_inner = math.inf
    for _, _, gap, env_y, tip_z in rd.GRIPPER_OPENING_TABLE:
        left, right = finger_boxes_local(gap)
        inner = left.T_frame_shape[1, 3] - left.half_extents_m[1]
        assert inner <= gap / 2 + 1e-12  # never narrower than the pads
        assert inner <= prev_inner + 1e-12
        prev_inner = inner
        assert left.T_frame_shape[1, 3] + left.half_extents_m[1] == pytest.approx(env_y)
        assert left.T_frame_shape[2, 3] + left.half_extents_m[2] == pytest.approx(tip_z)
        np.testing.assert_allclose(right.T_frame_shape[:3, 3] * [1, -1, 1], left.T_frame_shape[:3, 3])
    with pytest.raises(RobotError, match="gripper_width_m"):
        finger_boxes_local(-0.01)


def _coal_obj(shape: CapsuleShape | BoxShape) -> coal.CollisionObject:
    geom = (coal.Capsule(shape.radius_m, 2 * shape.half_length_m) if isinstance(shape, CapsuleShape)
            else coal.Box(*(2 * shape.half_extents_m)))
    T = shape.T_frame_shape
    return coal.CollisionObject(geom, coal.Transform3s(T[:3, :3], T[:3, 3]))


def _distance(a: CapsuleShape | BoxShape, b: CapsuleShape | BoxShape) -> float:
    res = coal.DistanceResult()
    coal.distance(_coal_obj(a), _coal_obj(b), coal.DistanceRequest(), res)
    return float(res.min_distance)


def test_geometry_model_matches_shape_data(robot: Gen3Lite) -> None:
    """Two paths to the same placed shapes: pinocchio's GeometryModel placements vs our FK of the data."""
    rng = np.random.default_rng(SEED)
    T_world_base = fr.make_transform(fr.rot_z(0.3), [0.0, 0.0, 0.2])
    for width in (rd.GRIPPER_OPEN_WIDTH_M, 0.05, 0.0):
        gm = build_geometry_model(robot.model, gripper_width_m=width)
        gd = pin.GeometryData(gm)
        assert [g.name for g in gm.geometryObjects] == [s.name for s in robot.collision_shapes_local(width)]
        for _ in range(10):
            q = robot.random_q(rng)
            pin.framesForwardKinematics(robot.model, robot.data, q)
            pin.updateGeometryPlacements(robot.model, robot.data, gm, gd)
            shapes = robot.collision_shapes_world(q, width, T_world_base)
            for k, s in enumerate(shapes):
                assert s.frame == "world"
                np.testing.assert_allclose(T_world_base @ gd.oMg[k].homogeneous, s.T_frame_shape, atol=1e-13)
                g = gm.geometryObjects[k].geometry
                if isinstance(s, CapsuleShape):
                    assert (g.radius, g.halfLength) == pytest.approx((s.radius_m, s.half_length_m))
                else:
                    np.testing.assert_allclose(g.halfSide, s.half_extents_m)
    padded = build_geometry_model(robot.model, padding_m=0.01)
    assert padded.geometryObjects[0].geometry.radius == pytest.approx(rd.CAPSULES[0].radius_m + 0.01)


def test_self_collision_pairs(robot: Gen3Lite) -> None:
    shapes = robot.collision_shapes_local()
    names = [s.name for s in shapes]
    pairs = {(names[i], names[j]) for i, j in self_collision_pairs(shapes)}
    assert ("base_link_capsule", "shoulder_link_capsule") not in pairs  # adjacent: disabled
    assert ("upper_wrist_link_capsule", "camera_box") not in pairs  # camera rides on the gripper
    assert ("gripper_body_box", "left_finger_box") not in pairs  # same rigid body
    assert ("base_link_capsule", "camera_box") in pairs
    assert ("arm_link_capsule", "left_finger_box") in pairs
    gm = build_geometry_model(robot.model)
    assert len(gm.collisionPairs) == len(pairs)
    # the named poses are free of self-collision; a folded configuration is not
    gd = pin.GeometryData(gm)
    for name in rd.NAMED_POSES:
        assert not pin.computeCollisions(robot.model, robot.data, gm, gd, robot.named_pose(name), False), name
    folded = np.array([0.0, 2.0, 2.6, 0.0, 2.5, 0.0])
    assert pin.computeCollisions(robot.model, robot.data, gm, gd, folded, False)


# ---------------------------------------------------------------- camera mount


def test_camera_looks_along_tool_z_and_sits_clear(robot: Gen3Lite) -> None:
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        q = robot.random_q(rng)
        T_tool = robot.fk(q, TOOL_FRAME)
        T_cam = robot.fk(q, CAMERA_OPTICAL_FRAME)
        T_tool_cam = fr.invert(T_tool) @ T_cam
        # z forward = approach axis, x right = finger closing direction, y down
        # (1e-10: the description's tool yaw is URDF's 1.57079632679, the camera's is pi/2)
        np.testing.assert_allclose(T_tool_cam[:3, :3], np.eye(3), atol=1e-10)
        # behind the fingertips and beside the fingers' plane
        assert T_tool_cam[2, 3] < -0.05
        assert abs(T_tool_cam[1, 3]) > 0.04
    q0 = np.zeros(6)
    T_g_b = fr.invert(robot.fk(q0, GRIPPER_BASE))
    T_g_camlink = T_g_b @ robot.fk(q0, "camera_link")
    T_g_opt = T_g_b @ robot.fk(q0, CAMERA_OPTICAL_FRAME)
    # the line of sight: a thin capsule 1 m along the optical z axis
    ray = CapsuleShape("ray", GRIPPER_BASE, GRIPPER_BASE, T_g_opt @ fr.make_transform(None, [0, 0, 0.5]), 1e-4, 0.5)
    for width in [row[2] for row in rd.GRIPPER_OPENING_TABLE]:
        shapes = {s.name: s for s in robot.collision_shapes_local(width)}
        cam = shapes["camera_box"].placed(T_g_camlink, GRIPPER_BASE)
        for other in ("left_finger_box", "right_finger_box", "gripper_body_box"):
            assert _distance(cam, shapes[other]) > 0.005, (width, other)
            assert _distance(ray, shapes[other]) > 0.02, (width, other)



def test_camera_clear_of_wrist_when_straight(robot: Gen3Lite) -> None:
    shapes = {s.name: s for s in robot.collision_shapes_world(np.zeros(6))}
    assert _distance(shapes["camera_box"], shapes["upper_wrist_link_capsule"]) > 0.0
    assert _distance(shapes["camera_box"], shapes["lower_wrist_link_capsule"]) > 0.0


# ---------------------------------------------------------------- URDF cross-check


def test_urdf_round_trip(robot: Gen3Lite) -> None:
    text = gen3_lite_urdf()
    model = pin.buildModelFromXML(text)
    data = model.createData()
    assert model.nq == 6
    assert list(model.names)[1:] == list(rd.ARM_JOINT_NAMES)
    np.testing.assert_array_equal(model.lowerPositionLimit, robot.lower_limits_rad)
    np.testing.assert_array_equal(model.velocityLimit, robot.velocity_limits_rad_s)
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        q = robot.random_q(rng)
        pin.framesForwardKinematics(model, data, q)
        for name in FRAME_NAMES:
            np.testing.assert_allclose(data.oMf[model.getFrameId(name)].homogeneous, robot.fk(q, name), atol=1e-12)
    geom = pin.buildGeomFromUrdfString(model, text, pin.GeometryType.COLLISION)
    n_caps = len(rd.CAPSULES)
    assert len(geom.geometryObjects) == 3 * n_caps + 4  # cylinder + 2 spheres per capsule, 4 boxes
