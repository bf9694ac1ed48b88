"""Goals from an apple pose: the fingers-level pre-grasps made by turning joint_6 (``level_rolls``)
against full-pose IK (``solve_horizontal_closing``, the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from pomona.common import robot_description as rd
from pomona.services.planner.goals import (
    IkSolver,
    IkTarget,
    default_seeds,
    level_rolls,
    solve_horizontal_closing,
    solve_many,
)

LOWER, UPPER = rd.lower_limits_rad(), rd.upper_limits_rad()


def _targets(n: int, rng: np.random.Generator) -> list[IkTarget]:
    """Pre-grasp-like targets in front of the robot, approach axes roughly forward (never vertical)."""
    out = []
    for _ in range(n):
        p = np.array([rng.uniform(0.35, 0.55), rng.uniform(-0.25, 0.25), rng.uniform(0.2, 0.5)])
        a = np.array([1.0, rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.3)])
        out.append(IkTarget(p, a / np.linalg.norm(a)))
    return out


@pytest.fixture(scope="module")
def ik() -> IkSolver:
    return IkSolver()


def test_turning_joint_6_keeps_the_tool_position_and_axis_and_levels_the_fingers(ik):
    rng = np.random.default_rng(7)
    q0 = np.array(rd.NAMED_POSES["home"])
    robot = ik.solver.robot
    checked = 0
    for tgt in _targets(6, rng):
        sols = solve_many(ik, tgt, default_seeds(q0, rng, 8))
        h = np.cross([0.0, 0.0, 1.0], tgt.approach_base)
        h /= np.linalg.norm(h)
        level = level_rolls(ik, tgt, sols, q0, 0.8, max_per_side=8)
        for q in level:
            parent = min(sols, key=lambda s: float(np.max(np.abs(s[:5] - q[:5]))))
            np.testing.assert_array_equal(q[:5], parent[:5])  # only joint_6 turned
            assert LOWER[5] <= q[5] <= UPPER[5]
            T, Tp = robot.fk(q), robot.fk(parent)
            np.testing.assert_allclose(T[:3, 3], Tp[:3, 3], atol=1e-12)  # tool_frame lies on joint_6's axis
            np.testing.assert_allclose(T[:3, 2], Tp[:3, 2], atol=1e-12)
            # tool x on +-h, to within the parent's approach-axis tolerance (5 mrad)
            assert abs(float(T[:3, 0] @ h)) > np.cos(ik.tol_rad * 1.01)
            checked += 1
        # +h side first, then -h
        signs = [float(np.sign(robot.fk(q)[:3, 0] @ h)) for q in level]
        assert signs == sorted(signs, reverse=True)
    assert checked >= 12


def test_every_full_pose_ik_solution_is_found_from_its_branch_at_another_roll(ik):
    """The reference: full-pose IK with the fingers level. Its solution, with joint_6 turned anywhere
    else, must come back from ``level_rolls`` (to within the IK tolerance)."""
    rng = np.random.default_rng(11)
    q0 = np.array(rd.NAMED_POSES["home"])
    n = 0
    for tgt in _targets(5, rng):
        for q_ref in solve_horizontal_closing(ik, tgt, default_seeds(q0, rng, 6)):
            q_other = q_ref.copy()
            q_other[5] = rng.uniform(LOWER[5], UPPER[5])
            level = level_rolls(ik, tgt, [q_other], q0, 0.8)
            assert any(float(np.max(np.abs(q - q_ref))) < 2 * ik.tol_rad for q in level), (q_ref, level)
            n += 1
    assert n >= 5


def test_no_level_roll_for_a_vertical_approach(ik):
    tgt = IkTarget(np.array([0.4, 0.0, 0.2]), np.array([0.0, 0.0, -1.0]))
    sols = solve_many(ik, tgt, default_seeds(np.array(rd.NAMED_POSES["home"]), np.random.default_rng(0), 6))
    assert sols
    assert level_rolls(ik, tgt, sols, sols[0], 0.8) == []
