"""ik_kernel.py, the compiled IK loop: its kinematics against pinocchio and a finite difference, its log3
against pinocchio's, and whole IK runs against the Python reference loop (same solutions, same iterations)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from pomona.common import ik_kernel as kernel
from pomona.common.ik import IkError, IkProblem, IkSolver
from pomona.common.robot import CAMERA_OPTICAL_FRAME, TOOL_FRAME, Gen3Lite

SEED = 23


@pytest.fixture(scope="module")
def robot() -> Gen3Lite:
    return Gen3Lite()


def _fk_j(robot: Gen3Lite, q: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
    M, n_used, M_frame = kernel.chain_for_frame(robot.model, robot.frame_id(frame))
    T, J = np.empty((4, 4)), np.empty((6, 6))
    kernel.fk_and_jacobian(q, M, n_used, M_frame, T, J)
    return T, J


@pytest.mark.parametrize("frame", [TOOL_FRAME, CAMERA_OPTICAL_FRAME, "forearm_link"])
def test_kinematics_match_pinocchio(robot: Gen3Lite, frame: str) -> None:
    rng = np.random.default_rng(SEED)
    for _ in range(100):
        q = robot.random_q(rng)
        T, J = _fk_j(robot, q, frame)
        np.testing.assert_allclose(T, robot.fk(q, frame), rtol=0, atol=1e-12)
        np.testing.assert_allclose(J, robot.jacobian(q, frame), rtol=0, atol=1e-12)


def test_jacobian_matches_a_finite_difference(robot: Gen3Lite) -> None:
    """Column i: d p / d q_i (central difference) and the angular velocity log3(R(q+h) R(q-h)^T) / 2h."""
    rng = np.random.default_rng(SEED + 1)
    h = 1e-6
    for _ in range(20):
        q = robot.random_q(rng)
        _, J = _fk_j(robot, q, TOOL_FRAME)
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            Tp, _ = _fk_j(robot, q + dq, TOOL_FRAME)
            Tm, _ = _fk_j(robot, q - dq, TOOL_FRAME)
            np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * h), J[:3, i], rtol=0, atol=1e-8)
            np.testing.assert_allclose(pin.log3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h), J[3:, i], rtol=0, atol=1e-8)


def test_log3_matches_pinocchio_near_zero_and_near_pi() -> None:
    rng = np.random.default_rng(SEED + 2)
    angles = np.concatenate([rng.uniform(0, np.pi, 300), 10.0 ** rng.uniform(-10, -3, 100),
                             np.pi - 10.0 ** rng.uniform(-8, -2, 100), [0.0]])
    for angle in angles:
        axis = rng.normal(size=3)
        w = angle * axis / np.linalg.norm(axis)
        R = pin.exp3(w)
        np.testing.assert_allclose(kernel.log3(R), pin.log3(R), rtol=0, atol=1e-7)
        np.testing.assert_allclose(pin.exp3(kernel.log3(R)), R, rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["approach", "pose"])
def test_compiled_runs_equal_the_python_reference(robot: Gen3Lite, mode: str) -> None:
    """Same seeds, same steps: every solution and every iteration count of solve_all agree, failures too.
    The q agree to 1e-7 rad, not to rounding: a run ends anywhere within the 1e-5 m tolerance, and
    rounding differences (numba's FK vs pinocchio's) move that end by up to a few 1e-9 rad here."""
    compiled, python = IkSolver(Gen3Lite()), IkSolver(Gen3Lite(), backend="python")
    rng = np.random.default_rng(SEED + 3)
    n_solutions = 0
    for k in range(60):
        T = robot.fk(robot.random_q(rng))
        if k % 4 == 0:  # some targets out of the arm's workspace's interior: runs that fail or stall
            T[:3, 3] *= 1.35
        problem = IkProblem(T, mode=mode, max_seeds=5)
        a = compiled.solve_all(problem, rng=k)
        b = python.solve_all(problem, rng=k)
        assert [r.seed_index for r in a] == [r.seed_index for r in b]
        assert [r.iterations for r in a] == [r.iterations for r in b]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_allclose(x.q, y.q, rtol=0, atol=1e-7)
        n_solutions += len(a)
        fa, fb = compiled.solve(problem, rng=k), python.solve(problem, rng=k)
        assert (fa.success, fa.reason, fa.seeds_tried) == (fb.success, fb.reason, fb.seeds_tried)
        if fa.success:
            assert fa.iterations == fb.iterations
            np.testing.assert_allclose(fa.q, fb.q, rtol=0, atol=1e-7)
        else:  # runs that stall at a local minimum: near-ties between a step's cost and the current one
            # are decided by rounding, so the iteration counts over 5 seeds differ by up to ~6 of ~100-200
            # here (joint_6 is free in approach mode, so q may too); the best error may not
            assert abs(fa.iterations - fb.iterations) <= max(3, 0.1 * fb.iterations)
            assert abs(fa.position_error_m - fb.position_error_m) <= 1e-6
    assert n_solutions > 60  # the comparison covered converged runs, not only failures


def test_solve_all_runs_its_given_seeds_in_one_call_with_the_same_results(robot: Gen3Lite) -> None:
    """solve_all runs the given seeds in one compiled call (lm_run_many): each run must be the very one that
    a solve from that seed alone makes (q to the bit, iterations), and the distinct converged ones come in
    seed order with the running iteration count."""
    solver = IkSolver(Gen3Lite())
    rng = np.random.default_rng(SEED + 4)
    n_solutions = 0
    for k in range(40):
        T = robot.fk(robot.random_q(rng))
        if k % 5 == 0:
            T[:3, 3] *= 1.3  # some seeds fail or stall
        seeds = [robot.random_q(rng) for _ in range(7)]
        problem = IkProblem(T, mode="approach" if k % 2 else "pose", max_seeds=len(seeds))
        batched = solver.solve_all(problem, seeds, rng=None, max_solutions=8, min_separation_rad=0.05)
        one = dataclasses.replace(problem, max_seeds=1)
        alone = [solver.solve(one, [s], rng=None) for s in seeds]
        want, total = [], 0
        for i, r in enumerate(alone):
            total += r.iterations
            if r.success and all(np.abs(r.q - w[1]).max() > 0.05 for w in want):
                want.append((i, r.q, total))
        assert [(r.seed_index, r.iterations) for r in batched] == [(i, it) for i, _, it in want]
        for r, (_, q, _) in zip(batched, want, strict=True):
            np.testing.assert_array_equal(r.q, q)
        n_solutions += len(batched)
    assert n_solutions > 40


def test_limits_and_other_frames_hold_in_the_compiled_loop(robot: Gen3Lite) -> None:
    solver = IkSolver(Gen3Lite())
    rng = np.random.default_rng(SEED + 4)
    for _ in range(20):
        q = robot.random_q(rng)
        res = solver.solve(IkProblem(robot.fk(q, CAMERA_OPTICAL_FRAME), frame=CAMERA_OPTICAL_FRAME,
                                     limit_margin_rad=0.05), seeds=[np.clip(q, robot.lower_limits_rad + 0.05,
                                                                            robot.upper_limits_rad - 0.05)])
        if res.success:
            assert np.all(res.q >= robot.lower_limits_rad + 0.05 - 1e-12)
            assert np.all(res.q <= robot.upper_limits_rad - 0.05 + 1e-12)
            np.testing.assert_allclose(robot.fk(res.q, CAMERA_OPTICAL_FRAME)[:3, 3],
                                       robot.fk(q, CAMERA_OPTICAL_FRAME)[:3, 3], rtol=0, atol=2e-5)


def test_a_chain_that_is_not_revolute_z_is_refused() -> None:
    model = pin.Model()
    model.addJoint(0, pin.JointModelRX(), pin.SE3.Identity(), "joint_x")
    with pytest.raises(ValueError, match="revolute-z"):
        kernel.chain_for_frame(model, 0)


def test_an_unknown_backend_is_refused() -> None:
    with pytest.raises(IkError, match="backend"):
        IkSolver(Gen3Lite(), backend="fortran")  # type: ignore[arg-type]
