"""The move to the collection box: which apple is held, stepping out of a start that touches an apple,
the drop over the box opening, and the fastest goal first."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from planner_scenes import oracle_scene, twin_contacts
from pomona.common import frames
from pomona.common import robot as robot_lib
from pomona.common.messages import AppleDetection, AppleList, PlanError, PlanRequest
from pomona.services.planner import timing
from pomona.services.planner.core import PlanFailure, Planner, PlannerConfig, box_opening, build_problem
from pomona.services.planner.scene import build_scene
from pomona.sim.generate import START_JOINTS_RAD

SEED = 1010
AID = 9  # reachable and planned with a direct edge in this scene
Q_START = np.array(START_JOINTS_RAD)


@pytest.fixture(scope="module")
def world():
    sc, clouds, apples, ps = oracle_scene(SEED)
    planner = Planner(ps)
    res = planner.solve(build_problem(PlanRequest("h", Q_START, "apple", apple_id=AID, timeout_s=30.0), ps,
                                      planner.config))
    return sc, clouds, apples, ps, planner, res


def _over_box(ps, q, radius_m: float) -> bool:
    """The twin's rule (sim/world.py over_box) for the apple held at tool_frame at q."""
    T_wb = np.asarray(ps.config.base_pose_world)
    c = (T_wb @ robot_lib.Gen3Lite().fk(q))[:3, 3]
    (bx, by, bz), ix, iy, _ = box_opening(ps.config)
    return abs(c[0] - bx) <= ix - 0.5 * radius_m and abs(c[1] - by) <= iy - 0.5 * radius_m and bz < c[2] < bz + 0.6


def test_box_move_naming_no_apple_infers_the_held_one(world):
    """The orchestrator's box request names no apple, only the held radius: the planner finds the held
    apple (where it hung, ahead of the tool) and leaves it and its cluster out, instead of finding the
    start (the end of the validated retreat) in collision with it."""
    sc, _, _, ps, planner, res = world
    q_end = res.segments[-1].positions_rad[-1]
    r = ps.apples[AID].radius_m
    box = planner.solve(build_problem(PlanRequest("b", q_end, "box", options={"held_apple_radius_m": r},
                                                  timeout_s=30.0), ps, planner.config))
    assert box.info["held_apple_inferred"] == AID
    assert [s.label for s in box.segments] == ["to_box"]
    np.testing.assert_allclose(box.segments[0].positions_rad[0], q_end)
    assert _over_box(ps, box.segments[-1].positions_rad[-1], r)
    assert timing.check_limits(box.segments[0], 0.8) == []
    assert twin_contacts(sc, box.segments)[0] == []
    # a configuration far from every apple infers nothing
    assert planner.infer_held_apple(Q_START, r) is None


def test_box_move_steps_out_of_a_start_touching_an_apple(world):
    """A start whose held apple overlaps another apple (hard in the planner, soft in the twin) is left
    along a short edge checked with the apples soft, then validated, instead of START_IN_COLLISION."""
    sc, clouds, apples, ps, _, res = world
    q_end = res.segments[-1].positions_rad[-1]
    held = ps.apples[AID]
    T = robot_lib.Gen3Lite().fk(q_end)
    p, z = T[:3, 3], T[:3, 2]
    r_new = 0.03
    up = np.linalg.inv(np.asarray(ps.config.base_pose_world))[:3, :3] @ np.array([0.0, 0.0, 1.0])
    d = -up - 0.3 * z  # below the held apple and a little back (farther from where it hung)
    c_base = p + d / np.linalg.norm(d) * (held.radius_m + r_new - 0.004)  # overlapping it by 4 mm
    cfg = PlannerConfig(cluster_gap_m=0.05)  # the new apple is then outside the held one's cluster: hard
    assert np.linalg.norm(c_base - held.centre_base_m) - held.radius_m - r_new > cfg.cluster_gap_m
    c_world = (np.asarray(ps.config.base_pose_world) @ np.append(c_base, 1.0))[:3]
    extra = AppleDetection(999, c_world, frames.matrix_to_quat_xyzw(np.eye(3)), r_new, method="oracle")
    ps2 = build_scene(ps.config, clouds, AppleList(apples.stamp_ns, apples.seq, [*apples.apples, extra]))
    req = PlanRequest("b2", q_end, "box", apple_id=AID, timeout_s=30.0)
    p2 = Planner(ps2, cfg)
    assert p2.checker(AID, round(held.radius_m, 4), cluster_soft=True).in_collision(q_end)
    no_escape = dataclasses.replace(cfg, escape_steps_m=(), brush_apples=False)
    with pytest.raises(PlanFailure) as ei:
        Planner(ps2, no_escape).solve(build_problem(req, ps2, no_escape))
    assert ei.value.error is PlanError.START_IN_COLLISION
    # without the escape, the last resort (the apples near the held one soft) plans it from where it is
    brush_only = dataclasses.replace(cfg, escape_steps_m=())
    brushed = Planner(ps2, brush_only).solve(build_problem(req, ps2, brush_only))
    assert brushed.info["brush"] == 1.0 and [s.label for s in brushed.segments] == ["to_box"]
    np.testing.assert_allclose(brushed.segments[0].positions_rad[0], q_end)
    assert _over_box(ps2, brushed.segments[-1].positions_rad[-1], held.radius_m)
    assert twin_contacts(sc, brushed.segments)[0] == []
    box = p2.solve(build_problem(req, ps2, p2.config))
    labels = [s.label for s in box.segments]
    assert labels == ["to_box_escape", "to_box"]
    assert box.info["escape_m"] <= 0.10
    for a, b in itertools.pairwise(box.segments):
        np.testing.assert_allclose(a.positions_rad[-1], b.positions_rad[0], atol=1e-9)
    np.testing.assert_allclose(box.segments[0].positions_rad[0], q_end)
    strict = p2.checker(AID, round(held.radius_m, 4), cluster_soft=True)
    assert not strict.in_collision(box.segments[1].positions_rad[0])
    assert _over_box(ps2, box.segments[-1].positions_rad[-1], held.radius_m)
    assert twin_contacts(sc, box.segments)[0] == []  # the extra apple is not in the twin; everything hard is


def test_box_move_from_a_hard_collision_is_still_refused(world):
    _, _, _, ps, planner, _ = world
    bad_start = np.array([0.0, 2.6, -2.6, 0.0, 0.0, 0.0])  # folded into itself / the platform
    with pytest.raises(PlanFailure) as ei:
        planner.solve(build_problem(PlanRequest("x", bad_start, "box", apple_id=AID), ps, planner.config))
    assert ei.value.error is PlanError.START_IN_COLLISION


def test_box_goal_is_the_fastest_free_candidate(world):
    """The returned drop is over the opening, and it is the fastest (direct-edge duration) of the
    planner's collision-free drop candidates whose direct edge is free (among the first six)."""
    import zlib

    from pomona.services.planner.goals import default_seeds

    _, _, _, ps, planner, res = world
    q_end = res.segments[-1].positions_rad[-1]
    r = round(ps.apples[AID].radius_m, 4)
    box = planner.solve(build_problem(PlanRequest("b3", q_end, "box", apple_id=AID, timeout_s=30.0), ps,
                                      planner.config))
    seg = box.segments[-1]
    assert _over_box(ps, seg.positions_rad[-1], r)
    chk = planner.checker(AID, r, cluster_soft=True)
    seeds = default_seeds(q_end, np.random.default_rng(zlib.crc32(b"b3")), planner.config.n_ik_random_seeds)
    cands = planner._box_goals(q_end, r, seeds)  # the same candidates the solve ranked
    assert len(cands) >= 4 and all(_over_box(ps, q, r) for q in cands)
    free = sorted((q for q in cands if not chk.in_collision(q)), key=lambda q: timing.edge_duration_s(q_end, q, 0.8))
    first_direct = next(q for q in free[:6] if chk.edge_free(q_end, q))
    assert box.info.get("direct") == 1
    np.testing.assert_allclose(seg.positions_rad[-1], first_direct, atol=1e-9)
    np.testing.assert_allclose(seg.duration_s, timing.edge_duration_s(q_end, first_direct, 0.8), rtol=1e-6, atol=0.021)


def test_box_opening_matches_the_twin_box(world):
    sc, _, _, ps, _, _ = world
    (bx, by, bz), ix, iy, h = box_opening(ps.config)
    b = sc.station.box
    np.testing.assert_allclose((bx, by, bz), b.centre_m, atol=1e-9)
    np.testing.assert_allclose((ix, iy, h), (*b.inner_half_m, b.wall_height_m), atol=1e-9)
    assert box_opening(dataclasses.replace(ps.config, static_boxes=())) is None


def test_edge_duration_is_the_timed_direct_edge_and_above_the_bound():
    rng = np.random.default_rng(7)
    for _ in range(50):
        q0, q1 = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)
        d = timing.edge_duration_s(q0, q1, 0.8)
        np.testing.assert_allclose(d, timing.time_linear(np.stack([q0, q1]), 0.8, "e").duration_s, rtol=1e-9)
        assert d >= timing.lower_bound_s(q0, q1, 0.8) - 1e-9
    q = np.zeros(6)
    q1 = q.copy()
    q1[2] = 1.0  # one joint moving: the straight edge is that joint's own time-optimal move
    np.testing.assert_allclose(timing.edge_duration_s(q, q1, 0.8), timing.lower_bound_s(q, q1, 0.8))
