"""ik.py: random reachable poses (FK of seeded random q) are solved, checked with an independent FK;
unreachable ones fail cleanly with the problem attached; bad problems are refused."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pomona.common import frames as fr
from pomona.common.ik import IkError, IkFailedError, IkProblem, IkSolver, solve_ik
from pomona.common.robot import CAMERA_OPTICAL_FRAME, TOOL_FRAME, Gen3Lite

SEED = 11
POS_TOL_M = 1e-4
ROT_TOL_RAD = 1e-3


@pytest.fixture(scope="module")
def robot() -> Gen3Lite:
    return Gen3Lite()


@pytest.fixture(scope="module")
def solver() -> IkSolver:
    return IkSolver(Gen3Lite())  # its own model instance, so FK checks below are independent


def _targets(robot: Gen3Lite, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = robot.random_q(rng)
        out.append((q, robot.fk(q)))
    return out


@pytest.mark.parametrize("mode", ["pose", "approach"])
def test_random_reachable_poses(robot: Gen3Lite, solver: IkSolver, mode: str) -> None:
    failures = []
    for k, (_, T) in enumerate(_targets(robot, 100, SEED)):
        res = solver.solve(IkProblem(T, mode=mode), rng=k)
        if not res.success:
            failures.append((k, res.reason, res.position_error_m, res.rotation_error_rad))
            continue
        assert robot.within_limits(res.q)
        T_got = robot.fk(res.q)
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) < POS_TOL_M
        if mode == "pose":
            assert fr.rotation_angle_between(T_got[:3, :3], T[:3, :3]) < ROT_TOL_RAD
        else:
            assert math.acos(min(1.0, float(T_got[:3, 2] @ T[:3, 2]))) < ROT_TOL_RAD
        assert res.position_error_m < POS_TOL_M and res.rotation_error_rad < ROT_TOL_RAD
        assert res.seeds_tried >= 1 and res.iterations >= 1 and res.reason == ""
    assert not failures, failures


def test_approach_mode_leaves_roll_free(robot: Gen3Lite, solver: IkSolver) -> None:
    """The roll about the approach axis is free: the unrolled configuration already solves a rolled target."""
    q = robot.named_pose("home")
    T = robot.fk(q)
    T_rolled = T @ fr.make_transform(fr.rot_z(2.0), None)
    res = solver.solve(IkProblem(T_rolled, mode="approach"), seeds=[q])
    assert res.success and res.seed_index == 0 and res.iterations == 0  # the seed already satisfies it
    res = solver.solve(IkProblem.from_position_and_axis(T[:3, 3] + [0.0, 0.0, 0.05], T[:3, 2]))
    assert res.success
    np.testing.assert_allclose(robot.fk(res.q)[:3, 2], T[:3, 2], atol=2e-3)


def test_seed_near_solution_stays_near(robot: Gen3Lite, solver: IkSolver) -> None:
    rng = np.random.default_rng(SEED)
    for q_true, T in _targets(robot, 20, SEED + 1):
        q_seed = robot.clamp(q_true + rng.normal(scale=0.03, size=6))
        res = solver.solve(IkProblem(T), seeds=[q_seed])
        assert res.success and res.seed_index == 0
        assert np.max(np.abs(res.q - q_true)) < 0.01


def test_deterministic(robot: Gen3Lite, solver: IkSolver) -> None:
    _, T = _targets(robot, 1, SEED + 2)[0]
    a = solver.solve(IkProblem(T), rng=3)
    b = solver.solve(IkProblem(T), rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.q, b.q)


def test_limit_margin_and_world_targets(robot: Gen3Lite) -> None:
    T_world_base = fr.make_transform(fr.rot_z(0.4), [0.2, -0.1, 0.3])
    margin = 0.1
    solved = 0
    for k, (_, T) in enumerate(_targets(robot, 10, SEED + 3)):
        problem = IkProblem.from_world(T_world_base @ T, T_world_base, limit_margin_rad=margin)
        np.testing.assert_allclose(problem.T_base_target, T, atol=1e-12)
        res = solve_ik(problem, robot, rng=k)
        if res.success:  # a target near a limit may need the margin; then it fails cleanly
            solved += 1
            assert np.all(res.q >= robot.lower_limits_rad + margin - 1e-12)
            assert np.all(res.q <= robot.upper_limits_rad - margin + 1e-12)
        else:
            assert res.reason == "not_converged"
    assert solved >= 8


def test_other_frame(robot: Gen3Lite, solver: IkSolver) -> None:
    q = robot.named_pose("home")
    T = robot.fk(q, CAMERA_OPTICAL_FRAME) @ fr.make_transform(fr.rot_x(0.2), [0.02, 0.0, 0.0])
    res = solver.solve(IkProblem(T, frame=CAMERA_OPTICAL_FRAME), seeds=[q])
    assert res.success
    np.testing.assert_allclose(robot.fk(res.q, CAMERA_OPTICAL_FRAME), T, atol=1e-4)


def test_unreachable_fails_cleanly(robot: Gen3Lite, solver: IkSolver) -> None:
    far = IkProblem(fr.make_transform(None, [1.5, 0.0, 0.3]))
    res = solver.solve(far)
    assert not res.success and res.reason == "out_of_reach" and res.iterations == 0
    assert res.problem is far
    with pytest.raises(IkFailedError, match="out_of_reach") as info:
        res.raise_if_failed()
    assert info.value.problem is far and info.value.result is res
    # inside the quick bound (0.799 m from the shoulder) but beyond the real reach (0.764 m)
    just_out = IkProblem.from_position_and_axis([0.785, 0.0, 0.24325], [1, 0, 0], max_seeds=5)
    res = solver.solve(just_out)
    assert not res.success and res.reason == "not_converged"
    assert res.seeds_tried == 5
    assert robot.within_limits(res.q)
    assert 0.015 < res.position_error_m < 0.1  # the best attempt stretched towards it
    with pytest.raises(IkFailedError, match="not_converged"):
        res.raise_if_failed()


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: IkProblem(np.eye(4), mode="full"), "mode"),
        (lambda: IkProblem(np.eye(3)), "T_base_target"),
        (lambda: IkProblem(np.eye(4), position_tol_m=-1.0), "position_tol_m"),
        (lambda: IkProblem(np.eye(4), max_seeds=0), "max_seeds"),
        (lambda: IkProblem(np.eye(4), limit_margin_rad=2.0), "limit_margin_rad"),
        (lambda: IkProblem.from_position_and_axis([0.3, 0, 0.3], [0, 0, 0]), "z_axis: expected a non-zero"),
        (lambda: IkProblem.from_position_and_axis([0.3, 0, 0.3], [0, np.nan, 1]), "z_axis: expected finite"),
        (lambda: IkProblem.from_position_and_axis([0.3, 0], [0, 0, 1]), r"position_m: expected shape \(3,\)"),
        (lambda: IkProblem.from_position_and_axis([0.3, 0, 0.3], [0, 0, 1], max_iterations=0), "max_iterations"),
        (lambda: IkProblem.from_position_and_axis([0.3, 0, 0.3], [0, 0, 1], rotation_tol_rad=np.inf),
         "rotation_tol_rad"),
    ],
)
def test_bad_problems(make, match) -> None:
    with pytest.raises(ValueError, match=match):
        make()


def test_problem_from_position_and_axis_equals_the_checked_constructor() -> None:
    """The shortcut that skips checking its own rigid transform again builds the same problem as the
    constructor that checks it, setting by setting; an unknown or conflicting argument is refused."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        p, axis = rng.uniform(-0.5, 0.5, 3), rng.normal(size=3)
        settings = {"position_tol_m": float(rng.uniform(1e-5, 1e-3)), "max_seeds": int(rng.integers(1, 9))}
        fast = IkProblem.from_position_and_axis(p, axis, **settings)
        ref = IkProblem(fr.make_transform(fr.frame_from_z_axis(axis), p), mode="approach", **settings)
        for f in dataclasses.fields(IkProblem):
            np.testing.assert_array_equal(getattr(fast, f.name), getattr(ref, f.name), err_msg=f.name)
        assert fast.T_base_target.dtype == np.float64 and fast.T_base_target.flags.writeable
    with pytest.raises(TypeError, match="unexpected arguments"):
        IkProblem.from_position_and_axis([0.3, 0, 0.3], [0, 0, 1], tolerance=1e-3)
    with pytest.raises(TypeError, match="always 'approach'"):
        IkProblem.from_position_and_axis([0.3, 0, 0.3], [0, 0, 1], mode="pose")


def test_bad_solve_arguments(solver: IkSolver) -> None:
    with pytest.raises(IkError, match=r"seeds\[1\]"):
        solver.solve(IkProblem(np.eye(4)), seeds=[np.zeros(6), np.zeros(5)])
    with pytest.raises(IkError, match="frame"):
        solver.solve(IkProblem(np.eye(4), frame="gripper"))
    with pytest.raises(IkError, match="IkProblem"):
        solver.solve(np.eye(4))


def test_tool_frame_default(solver: IkSolver) -> None:
    assert IkProblem(np.eye(4)).frame == TOOL_FRAME


def test_accept_filters_solutions(robot: Gen3Lite, solver: IkSolver) -> None:
    q_true, T = _targets(robot, 1, SEED + 4)[0]
    first = solver.solve(IkProblem(T), seeds=[q_true])
    assert first.success and first.seed_index == 0
    seen: list[np.ndarray] = []

    def not_the_first(q: np.ndarray) -> bool:
        seen.append(q)
        return bool(np.max(np.abs(q - first.q)) > 0.1)

    res = solver.solve(IkProblem(T), seeds=[q_true], accept=not_the_first)
    assert res.success  # another IK branch exists within the limits for this target
    assert np.max(np.abs(res.q - first.q)) > 0.1
    assert len(seen) >= 2 and res.seed_index > 0
    never = solver.solve(IkProblem(T, max_seeds=3), seeds=[q_true], accept=lambda q: False)
    assert not never.success and never.reason == "rejected" and never.seeds_tried == 3
    np.testing.assert_allclose(never.q, first.q, atol=1e-6)  # carries the first refused solution


def test_solve_all_distinct_branches(robot: Gen3Lite, solver: IkSolver) -> None:
    q = robot.named_pose("home")
    T = robot.fk(q)
    sols = solver.solve_all(IkProblem(T), seeds=[q], max_solutions=6)
    assert 2 <= len(sols) <= 6
    np.testing.assert_allclose(sols[0].q, q, atol=1e-9)  # the given seed's solution comes first
    for i, a in enumerate(sols):
        np.testing.assert_allclose(robot.fk(a.q)[:3, 3], T[:3, 3], atol=POS_TOL_M)
        for b in sols[i + 1:]:
            assert np.max(np.abs(a.q - b.q)) > 0.1
    assert solver.solve_all(IkProblem(fr.make_transform(None, [2.0, 0.0, 0.0]))) == []


def test_moved_problem_keeps_orientation_and_checks_the_position(robot: Gen3Lite, solver: IkSolver) -> None:
    base = IkProblem.from_position_and_axis([0.35, 0.05, 0.35], [1.0, 0.0, 0.0], position_tol_m=1e-4)
    moved = base.moved_to([0.37, 0.05, 0.33])
    np.testing.assert_array_equal(moved.T_base_target[:3, :3], base.T_base_target[:3, :3])
    np.testing.assert_array_equal(moved.T_base_target[:3, 3], [0.37, 0.05, 0.33])
    np.testing.assert_array_equal(base.T_base_target[:3, 3], [0.35, 0.05, 0.35])  # the original is untouched
    assert (moved.mode, moved.position_tol_m, moved.max_seeds) == (base.mode, base.position_tol_m, base.max_seeds)
    r = solver.solve(moved, seeds=[np.zeros(6)])
    fresh = solver.solve(IkProblem.from_position_and_axis([0.37, 0.05, 0.33], [1.0, 0.0, 0.0], position_tol_m=1e-4),
                         seeds=[np.zeros(6)])
    assert r.success and fresh.success
    np.testing.assert_allclose(r.q, fresh.q, atol=1e-12)
    with pytest.raises(ValueError, match="position_m"):
        base.moved_to([0.3, float("nan"), 0.3])


def test_spd_solve_matches_lu_and_falls_back_when_not_positive_definite() -> None:
    from pomona.common.ik import _spd_solve

    rng = np.random.default_rng(4)
    J = rng.normal(size=(5, 6))
    A, b = J @ J.T + 1e-3 * np.eye(5), rng.normal(size=5)
    np.testing.assert_allclose(_spd_solve(A, b), np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
    indefinite = np.diag([1.0, -2.0, 3.0])  # Cholesky fails: the LU solve answers
    np.testing.assert_allclose(_spd_solve(indefinite, np.ones(3)), [1.0, -0.5, 1.0 / 3.0])
