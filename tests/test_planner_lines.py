"""Approach lines near the edge of the workspace, and the last-resort approach axes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pomona.services.planner.cartesian import straight_line
from pomona.services.planner.core import Planner, PlannerConfig
from pomona.services.planner.goals import (
    IkSolver,
    IkTarget,
    approach_axes,
    pregrasp_target,
    roll_variants,
    solve_many,
)
from pomona.services.planner.scene import SHOULDER_CENTRE_BASE_M, SceneConfig, build_scene
from pomona.sim.generate import START_JOINTS_RAD

# seed 1008, apple 2 (the planner benchmark): radially out from the shoulder, 0.748 m from it, so the
# line's last centimetre turns joint_4 by 0.22 rad (the arm is nearly stretched)
AXIS = np.array([0.5131047, 0.25238277, 0.82038193])
GRASP = SHOULDER_CENTRE_BASE_M + 0.7483869932459726 * AXIS


@pytest.fixture(scope="module")
def line_case():
    ik = IkSolver()
    grasp = IkTarget(GRASP, AXIS)
    pre = pregrasp_target(grasp, 0.10)
    seeds = [np.array(START_JOINTS_RAD), *[np.random.default_rng(k).uniform(-2, 2, 6) for k in range(8)]]
    sols = solve_many(ik, pre, seeds)
    assert sols, "no IK at the pre-grasp"
    return ik, pre, grasp, sols


def test_a_line_to_the_edge_of_the_workspace_is_tracked_in_finer_steps(line_case):
    ik, pre, grasp, sols = line_case
    coarse = [straight_line(ik, q, pre, grasp, max_halvings=0) for q in sols]
    fine = [straight_line(ik, q, pre, grasp, max_halvings=PlannerConfig().line_max_halvings) for q in sols]
    assert any(c is None and f is not None for c, f in zip(coarse, fine, strict=True))
    for line in (f for f in fine if f is not None):
        assert np.max(np.abs(np.diff(line, axis=0))) <= 0.15 + 1e-12
        tool = np.array([ik.solver.robot.fk(q)[:3, 3] for q in line])
        z = np.array([ik.solver.robot.fk(q)[:3, 2] for q in line])
        # every waypoint on the segment pre -> grasp (IK tolerance), approach axis kept, in order
        seg = grasp.position_base_m - pre.position_base_m
        t = (tool - pre.position_base_m) @ seg / (seg @ seg)
        off = tool - pre.position_base_m - t[:, None] * seg
        assert np.max(np.linalg.norm(off, axis=1)) < 2e-3
        assert np.all(np.diff(t) > 0) and abs(t[-1] - 1.0) < 0.02
        assert np.min(z @ AXIS) > np.cos(np.radians(1.0))
        assert len(line) > 11  # finer steps where the joints turn fast


def test_lines_that_needed_no_halving_are_unchanged(line_case):
    ik, _, _, sols = line_case
    # a short line well inside the workspace: the same waypoints with and without halving
    mid = IkTarget(SHOULDER_CENTRE_BASE_M + 0.5 * AXIS, AXIS)
    start = pregrasp_target(mid, 0.10)
    q = solve_many(ik, start, [np.array(START_JOINTS_RAD), *sols])[0]
    a, b = straight_line(ik, q, start, mid, max_halvings=0), straight_line(ik, q, start, mid, max_halvings=3)
    assert a is not None and b is not None
    np.testing.assert_array_equal(a, b)


def test_last_resort_axes_are_new_unit_tilts_of_the_extra_axes():
    scene = build_scene(SceneConfig(), [], None)
    planner = Planner(scene, PlannerConfig(extra_tilt_deg=20.0))
    given = np.array([0.0, -1.0, 0.0])  # (far from the levelled shoulder axis, so that one is new)
    tried = approach_axes(given, 30.0)
    extra = [AXIS / np.linalg.norm(AXIS), np.array([0.0, 1.0, 0.0])]
    out = planner._last_resort_axes(GRASP, extra, [*tried, *extra])
    assert out
    for k, a in enumerate(out):
        assert abs(np.linalg.norm(a) - 1.0) < 1e-9
        assert all(a @ b < np.cos(np.radians(5.0)) + 1e-12 for b in [*tried, *extra, *out[:k]])
        tilt = min(np.degrees(np.arccos(np.clip(a @ e, -1, 1))) for e in extra)
        levelled = abs(a[2]) < 1e-9
        assert abs(tilt - 20.0) < 1e-6 or levelled
    radial = GRASP - SHOULDER_CENTRE_BASE_M
    radial[2] = 0.0
    assert any(np.allclose(a, radial / np.linalg.norm(radial)) for a in out)
    none = Planner(scene, PlannerConfig(extra_tilt_deg=0.0))._last_resort_axes(GRASP, extra, [*tried, *extra])
    assert len(none) == 1  # only the levelled shoulder axis


def test_finer_line_voxels_cover_only_what_the_scene_voxels_cover():
    from planner_scenes import oracle_scene

    _, _, _, ps = oracle_scene(1007)
    fine = ps.hard_voxels_at(0.005)
    assert fine is ps.hard_voxels_at(0.005)  # cached
    assert ps.hard_voxels_at(None) is ps.hard_voxels_base_m and ps.hard_voxels_at(0.01) is ps.hard_voxels_base_m
    coarse = {tuple(k) for k in np.floor(ps.hard_voxels_base_m / 0.01).astype(int)}
    # every 5 mm voxel lies inside an occupied 1 cm voxel (both grids anchored at the origin): a line free
    # at the scene's voxels stays free at the finer ones
    assert all(tuple(k) in coarse for k in np.floor(fine / 0.01).astype(int))
    assert len(fine) > len(ps.hard_voxels_base_m)
    pl = Planner(ps, PlannerConfig())
    chk = pl.checker(10, 0.0, cluster_soft=True, pad_m=0.003, voxel_m=0.005)
    assert chk.config.voxel_m == 0.005 and chk.config.pad_m == 0.003
    assert chk.n_voxels == len(ps.hard_voxels_excluding(10, None, 0.005))
    with pytest.raises(ValueError, match="voxel_m"):
        chk.with_config(dataclasses.replace(chk.config, voxel_m=None))


def test_checker_voxel_size_is_checked():
    from pomona.services.planner.checker import CheckerConfig

    for bad in (0.0, 0.5):
        with pytest.raises(ValueError, match="voxel_m"):
            CheckerConfig(voxel_m=bad)


@pytest.fixture(scope="module")
def scene_1008():
    from planner_scenes import oracle_scene

    return oracle_scene(1008)


def _plan(ps, aid: int, tight: bool):
    from pomona.common.messages import PlanRequest
    from pomona.services.planner.core import PlanFailure, build_problem

    planner = Planner(ps, PlannerConfig(tight_pass=tight, brush_apples=False))  # (the tight pass alone)
    req = PlanRequest(f"1008-{aid}", np.array(START_JOINTS_RAD), "apple", apple_id=aid, timeout_s=5.0)
    try:
        return planner.solve(build_problem(req, ps, planner.config))
    except PlanFailure as exc:
        return exc


def test_the_tight_pass_plans_an_apple_the_usual_search_refuses(scene_1008):
    from pomona.services.planner.core import PlanFailure
    from pomona.sim import judge
    from pomona.sim.world import World

    sc, _, _, ps = scene_1008
    usual, tight = _plan(ps, 2, tight=False), _plan(ps, 2, tight=True)
    assert isinstance(usual, PlanFailure) and usual.error.value == "goal_in_collision"
    assert not isinstance(tight, PlanFailure), tight
    assert tight.info["tight_pass"] == 1.0
    w = World(sc)  # the twin's judge: no hard contact on any segment
    for seg in tight.segments:
        w.set_arm(seg.positions_rad[0])
        assert not judge.execute(w, seg).hard_contacts


def test_an_apple_the_usual_search_plans_keeps_its_plan(scene_1008):
    _, _, _, ps = scene_1008
    for aid in (0, 1, 4, 7):  # reachable apples of seed 1008 that the usual search plans
        a = _plan(ps, aid, tight=False)
        if isinstance(a, Exception) or a.info.get("ompl"):  # (OMPL draws from one stream per process)
            continue
        b = _plan(ps, aid, tight=True)
        assert "tight_pass" not in b.info
        for sa, sb in zip(a.segments, b.segments, strict=True):
            np.testing.assert_array_equal(sa.positions_rad, sb.positions_rad)
        return
    pytest.fail("no apple of seed 1008 was planned by the usual search")


def test_the_compiled_line_tracker_gives_the_one_solve_at_a_time_waypoints(line_case):
    """``IkSolver.track_line`` in one compiled call against the same line solved point by point with
    ``IkSolver.solve`` (its reference): the same waypoints to the bit, or both None; with and without
    halved steps, at the edge of the workspace and inside it, and on random lines."""
    ik, pre, grasp, sols = line_case
    solver = ik.solver
    rng = np.random.default_rng(8)
    cases = [(q, pre.position_base_m, grasp.position_base_m, pre.approach_base) for q in sols]
    for _ in range(25):  # random short lines from random reachable starts
        q = rng.uniform(-1.5, 1.5, 6)
        T = solver.robot.fk(q)
        step = rng.normal(0, 0.06, 3)
        cases.append((q, T[:3, 3], T[:3, 3] + step, T[:3, 2]))
    n_none = n_halved = 0
    for q, a, b, axis in cases:
        problem = ik.problem(IkTarget(b, axis), 1, max_iter=20)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.01)) + 1)
        for h in (0, 3):
            got = solver.track_line(problem, q, a, b, n, 0.15, h)
            want = solver._track_line_python(problem, q, a, b - a, np.linspace(0.0, 1.0, n), 0.15, h)
            assert (got is None) == (want is None)
            if got is not None:
                np.testing.assert_array_equal(got, want)
                n_halved += h > 0 and len(got) > n
            n_none += got is None
    assert n_none and n_halved  # both outcomes were exercised


def test_the_line_tracker_refuses_bad_arguments(line_case):
    from pomona.common.ik import IkError

    ik, pre, grasp, sols = line_case
    problem = ik.problem(grasp, 1)
    for kw, match in (({"n_points": 1}, "n_points"), ({"max_halvings": 9}, "max_halvings")):
        args = {"n_points": 11, "max_halvings": 0, **kw}
        with pytest.raises(IkError, match=match):
            ik.solver.track_line(problem, sols[0], pre.position_base_m, grasp.position_base_m,
                                 args["n_points"], 0.15, args["max_halvings"])
    with pytest.raises(IkError, match="seeds"):
        ik.solver.track_line(problem, np.full(6, np.nan), pre.position_base_m, grasp.position_base_m, 11, 0.15)


def test_roll_variants_keep_the_tool_and_its_axis_and_turn_joint_6_only(line_case):
    from pomona.common import robot_description as rd

    ik, _, _, sols = line_case
    out = roll_variants(sols, 8)
    assert out
    lo, hi = rd.lower_limits_rad()[5], rd.upper_limits_rad()[5]
    robot = ik.solver.robot
    for q in out:
        src = [s for s in sols if np.abs(s[:5] - q[:5]).max() <= 0.05]
        assert src, "a variant of no given branch"
        s = src[0]
        np.testing.assert_array_equal(q[:5], s[:5])
        turn = (q[5] - s[5]) / (2 * np.pi / 8)
        assert abs(turn - round(turn)) < 1e-9 and lo <= q[5] <= hi
        T, Ts = robot.fk(q), robot.fk(s)
        np.testing.assert_allclose(T[:3, 3], Ts[:3, 3], atol=1e-12)
        np.testing.assert_allclose(T[:3, 2], Ts[:3, 2], atol=1e-12)
        assert all(np.abs(q - o).max() > 0.05 for o in sols)
    for i, a in enumerate(out):
        assert all(np.abs(a - b).max() > 0.05 for b in out[:i])
    for bad in (1, 65):
        with pytest.raises(ValueError, match="n_rolls"):
            roll_variants(sols, bad)
    assert roll_variants([], 8) == []


def _roll_variants_reference(sols, n_rolls):
    """roll_variants written plainly: every candidate against every solution and every kept one."""
    from pomona.common import robot_description as rd

    lo, hi = rd.lower_limits_rad()[5], rd.upper_limits_rad()[5]
    branches = []
    for q in sols:
        if all(np.abs(q[:5] - b[:5]).max() > 0.05 for b in branches):
            branches.append(q)
    kept = []
    step = 2.0 * np.pi / n_rolls
    for b in branches:
        for k in range(1, n_rolls):
            for q6 in (b[5] + k * step, b[5] + k * step - 2 * np.pi):
                qq = b.copy()
                qq[5] = q6
                if lo <= q6 <= hi and all(np.abs(qq - o).max() > 0.05 for o in (*sols, *kept)):
                    kept.append(qq)
    return kept


@pytest.mark.parametrize("n_rolls", [2, 3, 8, 16])
def test_roll_variants_equal_the_plain_loop(n_rolls):
    rng = np.random.default_rng(7)
    for _ in range(200):
        base = rng.uniform(-2.5, 2.5, (int(rng.integers(1, 4)), 6))
        # some solutions on one branch at other rolls, some within 0.05 rad of a variant, some near-duplicates
        sols = [*base]
        for b in base:
            for _ in range(int(rng.integers(0, 4))):
                q = b.copy()
                q[:5] += rng.uniform(-0.06, 0.06, 5) * (rng.random() < 0.5)
                q[5] = b[5] + rng.integers(-n_rolls, n_rolls) * 2 * np.pi / n_rolls + rng.uniform(-0.07, 0.07)
                sols.append(q)
        rng.shuffle(sols)
        got, want = roll_variants(sols, n_rolls), _roll_variants_reference(sols, n_rolls)
        assert len(got) == len(want)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)


def test_the_tight_pass_tries_more_rolls():
    """Seed 1001, apple 13 (3.9 mm from a branch at the twin's best approach): every level and free roll
    of its pre-grasps meets the branch; one of the 45-degree rolls of the tight pass passes it."""
    from planner_scenes import oracle_scene, twin_contacts
    from pomona.common.messages import PlanRequest
    from pomona.services.planner.core import PlanFailure, build_problem

    sc, _, _, ps = oracle_scene(1001)
    req = PlanRequest("1001-13", np.array(START_JOINTS_RAD), "apple", apple_id=13, timeout_s=5.0)
    no_rolls = PlannerConfig(tight_rolls=0, brush_apples=False)
    with pytest.raises(PlanFailure) as ei:
        Planner(ps, no_rolls).solve(build_problem(req, ps, no_rolls))
    assert ei.value.error.value == "goal_in_collision"
    cfg = PlannerConfig(brush_apples=False)
    res = Planner(ps, cfg).solve(build_problem(req, ps, cfg))
    assert res.info["tight_pass"] == 1.0
    assert twin_contacts(sc, res.segments)[0] == []


@pytest.mark.parametrize("bad", [{"tight_rolls": 1}, {"tight_rolls": -2}, {"tight_random_seeds": -1}])
def test_tight_pass_settings_are_checked(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        PlannerConfig(**bad)


def test_cross3_is_numpy_cross_to_the_bit():
    from pomona.services.planner.goals import cross3

    rng = np.random.default_rng(3)
    for _ in range(2000):
        a, b = rng.normal(size=3) * 10.0 ** rng.integers(-6, 6), rng.normal(size=3)
        np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))
