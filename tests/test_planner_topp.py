"""``services/planner/topp.py`` against the toppra package (the reference implementation), and its
own checks: limits at the gridpoints, rest at both ends, the kinematics of the sampled trajectory."""

from __future__ import annotations

import numpy as np
import pytest
import toppra as ta
import toppra.algorithm as algo
import toppra.constraint as constraint
from pomona.services.planner import timing, topp


def _random_paths(n_paths: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n_paths):
        n = int(rng.integers(2, 12))
        scale = float(rng.choice([0.01, 0.1, 0.3, 1.0]))  # approach-line steps up to long free moves
        yield np.cumsum(rng.normal(0, scale, (n, 6)), axis=0)


def _reference(path: np.ndarray, grid: np.ndarray, v: np.ndarray, a: np.ndarray):
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])  # chord length
    ta.setup_logging("ERROR")
    inst = algo.TOPPRA([constraint.JointVelocityConstraint(np.c_[-v, v]),
                        constraint.JointAccelerationConstraint(np.c_[-a, a])],
                       ta.SplineInterpolator(s, path, bc_type="clamped"), gridpoints=grid,
                       parametrizer="ParametrizeConstAccel")
    return inst.compute_trajectory(0.0, 0.0)


def test_the_parameterisation_is_toppras_on_random_paths():
    v, a = timing.limits(0.8)
    worst = 0.0
    for path in _random_paths(120, 3):
        spline, s = topp.spline_through(path)
        grid = np.linspace(0.0, s[-1], 80)
        ours, ref = topp.parameterise(spline, grid, v, a), _reference(path, grid, v, a)
        assert ours is not None and ref is not None
        worst = max(worst, abs(ours.duration_s - ref.duration) / ref.duration)
        # in the middle of each stage's time span: the path acceleration is constant per stage, so the
        # joint accelerations jump at the gridpoints, where 1e-5 s of difference would pick either side
        t_mid = 0.5 * (ours.times_s[:-1] + ours.times_s[1:])
        for order, mine in enumerate(ours.sample(t_mid)):
            want = ref(t_mid, order)
            # the same curve in time, up to toppra's LPs, which carry a 1e-9 cost on u: on a stretch at the
            # velocity limit it leaves u a little off zero (seen: 1.1e-3 of the largest acceleration)
            tol = (1e-3 if order < 2 else 3e-3) * (np.abs(want).max() + 1e-9)
            np.testing.assert_allclose(mine, want, atol=tol, rtol=0, err_msg=f"derivative {order}")
    assert worst < 1e-4, worst  # seen: 1.1e-5 (toppra's LPs carry a 1e-9 cost on u)


def test_limits_hold_at_the_gridpoints_and_the_motion_is_rest_to_rest():
    v, a = timing.limits(0.8)
    for path in _random_paths(30, 4):
        spline, s = topp.spline_through(path)
        grid = np.linspace(0.0, s[-1], 60)
        par = topp.parameterise(spline, grid, v, a)
        assert par is not None
        assert par.x[0] == 0.0 and par.x[-1] == 0.0 and np.all(par.x >= 0)
        # at the gridpoints: |q'| sdot <= v, and |q' u + q'' x| <= a at both ends of each stage
        dq, ddq = spline(grid, 1), spline(grid, 2)
        assert np.all(np.abs(dq) * np.sqrt(par.x)[:, None] <= v * (1 + 1e-9) + 1e-12)
        acc_lo = dq[:-1] * par.u[:, None] + ddq[:-1] * par.x[:-1, None]
        acc_hi = dq[1:] * par.u[:, None] + ddq[1:] * par.x[1:, None]
        assert np.all(np.abs(acc_lo) <= a * (1 + 1e-9) + 1e-12)
        assert np.all(np.abs(acc_hi) <= a * (1 + 1e-9) + 1e-12)
        # the sampled positions start and end on the path, and qdot is their derivative
        t = np.linspace(0.0, par.duration_s, 400)
        q, qd, _ = par.sample(t)
        np.testing.assert_allclose(q[[0, -1]], path[[0, -1]], atol=1e-9)
        fd = np.gradient(q, t, axis=0)
        np.testing.assert_allclose(qd[5:-5], fd[5:-5], atol=2e-2 * np.abs(qd).max() + 1e-6)


def test_time_toppra_engines_agree_and_bad_input_is_refused():
    path = next(_random_paths(1, 5))
    ours = timing.time_toppra(path, 0.8, "x")
    ref = timing.time_toppra(path, 0.8, "x", engine="toppra")
    assert ours is not None and ref is not None
    assert ours.duration_s == pytest.approx(ref.duration_s, rel=1e-3)  # (sampled on one 20 ms grid each)
    assert timing.check_limits(ours, 0.8) == []
    with pytest.raises(ValueError, match="engine"):
        timing.time_toppra(path, 0.8, "x", engine="ruckig")
    spline, _ = topp.spline_through(path)
    with pytest.raises(ValueError, match="increasing"):
        topp.parameterise(spline, np.array([0.0, 0.0, 1.0]), *timing.limits(0.8))
    # a parameterisation longer than the cap fails before it is sampled, in both engines; at the cap it passes
    for engine in timing.ENGINES:
        assert timing.time_toppra(path, 0.8, "x", engine=engine, max_duration_s=0.5 * ours.duration_s) is None
        capped = timing.time_toppra(path, 0.8, "x", engine=engine, max_duration_s=1.01 * ours.duration_s)
        assert capped is not None and capped.duration_s == pytest.approx(ours.duration_s, rel=1e-3)


def test_edge_durations_equal_edge_duration_to_the_bit() -> None:
    """The batched durations rank goal candidates: each must be exactly edge_duration_s's value, including
    joints that do not move and an edge that does not move at all."""
    rng = np.random.default_rng(12)
    q0 = rng.uniform(-2.0, 2.0, 6)
    qs = q0 + rng.normal(scale=rng.uniform(1e-3, 2.0, (500, 1)), size=(500, 6))
    qs[::7, 2] = q0[2]  # a joint that stays put
    qs[::11, :4] = q0[:4]
    qs[5] = q0  # no motion at all
    for scale in (0.8, 1.0, 0.3):
        got = timing.edge_durations_s(q0, qs, scale)
        want = [timing.edge_duration_s(q0, q, scale) for q in qs]
        assert got.tolist() == want
    assert timing.edge_durations_s(q0, qs[:0], 0.8).shape == (0,)
