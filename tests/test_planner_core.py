"""Planner core: scene, checker vs independent validator, timing limits, wire refusal, ground truth."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from planner_scenes import oracle_scene
from pomona.bench import planner as bench
from pomona.common import robot as robot_lib
from pomona.common import robot_description as rd
from pomona.common.messages import ARM_JOINT_NAMES, PlanError, PlanRequest
from pomona.services.planner import robot_model, timing
from pomona.services.planner.checker import CollisionChecker
from pomona.services.planner.core import PlanFailure, Planner, PlannerConfig, build_problem
from pomona.services.planner.goals import IkTarget, out_of_reach
from pomona.services.planner.scene import build_scene, voxelize
from pomona.services.planner.validator import (
    _FRAME_INDEX,
    TrajectoryValidator,
    _validator_shapes,
    aabb_overlaps,
    batched_link_poses,
    link_poses,
    posed_shapes,
)
from pomona.sim.generate import START_JOINTS_RAD

SEED = 1010  # a held-out benchmark scene with reachable apples (the twin says 0, 1, 4, 5, 7, 9, ...)
Q_START = np.array(START_JOINTS_RAD)


@pytest.fixture(scope="module")
def world():
    sc, _, _, ps = oracle_scene(SEED)
    return sc, ps


def test_voxelize_contains_every_point():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (2000, 3))
    vox = voxelize(pts, 0.01)
    keys = {tuple(np.floor(v / 0.01).astype(int)) for v in vox}
    assert all(tuple(np.floor(p / 0.01).astype(int)) in keys for p in pts)
    assert len(vox) == len(keys)


def test_scene_crops_and_counts(world):
    _, ps = world
    assert ps.n_hard_voxels > 1000 and ps.n_soft_voxels > 100
    assert np.all(np.linalg.norm(ps.hard_points_base_m, axis=1) <= ps.config.max_range_m + 1e-9)
    assert np.all(ps.hard_points_base_m[:, 2] >= -ps.config.crop_below_base_m - 1e-9)
    s = ps.summary()
    assert s.n_apples == len(ps.apples) and s.resolution_m == 0.01


def test_validator_fk_matches_pinocchio():
    rob = robot_lib.Gen3Lite()
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad())
        np.testing.assert_allclose(link_poses(q)["tool_frame"], rob.fk(q, "tool_frame"), atol=1e-9)


def test_validator_shape_poses_equal_the_batched_link_poses():
    """The compiled pass that poses the validator's shapes gives the products of batched_link_poses (numpy),
    for every shape of a validator with a held apple, at random configurations and at the limits."""
    rng = np.random.default_rng(4)
    lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
    qs = np.concatenate([rng.uniform(lo, hi, (300, 6)), [lo, hi, np.zeros(6)]])
    shapes = _validator_shapes(0.04)
    frame = np.array([_FRAME_INDEX[sh.link] for sh in shapes])
    got = posed_shapes(qs, frame, np.stack([sh.T_local for sh in shapes]))
    poses = batched_link_poses(qs)
    assert got.shape == (len(shapes), len(qs), 4, 4)
    for h, sh in enumerate(shapes):
        np.testing.assert_allclose(got[h], poses[sh.link] @ sh.T_local, rtol=0, atol=1e-14)


def test_lipschitz_constants_bound_displacement():
    rob = robot_lib.Gen3Lite()
    rng = np.random.default_rng(2)
    for _ in range(200):
        q = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad())
        dq = rng.normal(0, 0.01, 6)
        a = rob.collision_shapes_world(q)
        b = rob.collision_shapes_world(q + dq)
        moved = 0.0
        for sa, sb in zip(a, b, strict=True):
            if sa.kind == "capsule":
                pa, pb = np.array(sa.endpoints()), np.array(sb.endpoints())
                extra = sa.radius_m
            else:
                corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * sa.half_extents_m
                pa = corners @ sa.T_frame_shape[:3, :3].T + sa.T_frame_shape[:3, 3]
                pb = corners @ sb.T_frame_shape[:3, :3].T + sb.T_frame_shape[:3, 3]
                extra = 0.0
            rot = np.linalg.norm(sb.T_frame_shape[:3, :3] - sa.T_frame_shape[:3, :3], 2)
            moved = max(moved, float(np.max(np.linalg.norm(pb - pa, axis=1))) + rot * extra)
        assert moved <= float(robot_model.displacement_bound_m(dq)) * 1.05 + 1e-6


def test_checker_agrees_with_independent_validator(world):
    """Checker (coal, padded) free => validator (fcl, unpadded) free; validator hit => checker hit."""
    _, ps = world
    planner = Planner(ps)
    chk = planner.checker(None)
    val = TrajectoryValidator(ps, None)
    rng = np.random.default_rng(3)
    n_free = n_hit = 0
    for _ in range(300):
        q = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad())
        c = chk.in_collision(q)
        v = val.config_hits(q)
        if not c:
            n_free += 1
            assert v == "", f"checker free but validator hit {v} at {q}"
        if v:
            n_hit += 1
            assert c
    assert n_free > 30 and n_hit > 10  # both outcomes are exercised


def _brute_force_point_hits(val: TrajectoryValidator, qs: np.ndarray) -> list[tuple[int, str]]:
    """The validator's hard-point hits by testing every point against every posed shape (no KD-tree)."""
    poses = batched_link_poses(qs)
    out = []
    for sh in val.shapes:
        T = poses[sh.link] @ sh.T_local
        for i in range(len(qs)):
            c, R = T[i, :3, 3], T[i, :3, :3]
            p = val.points
            if sh.kind == "capsule":
                r, h = sh.size
                a, v = c - h * R[:, 2], 2 * h * R[:, 2]
                t = np.clip((p - a) @ v / (v @ v), 0.0, 1.0)
                inside = np.linalg.norm(p - (a + t[:, None] * v), axis=1) <= r
            elif sh.kind == "box":
                inside = np.all(np.abs((p - c) @ R) <= sh.size, axis=1)
            else:
                inside = np.linalg.norm(p - c, axis=1) <= sh.size[0]
            if inside.any():
                out.append((i, f"{sh.link}~hard_point"))
                break
    return out


def test_validator_point_hits_equal_a_brute_force_test(world):
    """The KD-tree prefilter and the batched inside tests find the first colliding sample of every shape,
    as testing every hard point against every shape does (configurations near the canopy, half hitting)."""
    _, ps = world
    val = TrajectoryValidator(ps, None)
    rng = np.random.default_rng(7)
    qs = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (120, 6))
    fast = [h for h in val.hits(qs) if h[1].endswith("~hard_point")]
    assert fast == _brute_force_point_hits(val, qs)
    assert len(fast) >= 3  # several shapes hit points


def test_validator_self_hits_equal_a_brute_force_test(world):
    """The validator's self-collision test (bounding-sphere and axis prefilters, then fcl) finds the first
    colliding sample of every pair, as fcl on every pair at every sample does; with a held apple too."""
    import fcl

    _, ps = world
    rng = np.random.default_rng(23)
    qs = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (150, 6))
    for held_m in (0.0, 0.04):
        val = TrajectoryValidator(ps, None, attached_radius_m=held_m)
        links = {sh.link for sh in val.shapes}
        fast = [h for h in val.hits(qs) if h[1].split("~")[1] in links]  # robot~robot: the self hits
        poses = batched_link_poses(qs)
        brute = []
        for i, j in val.self_pairs:
            a, b = val.shapes[i], val.shapes[j]
            Ta, Tb = poses[a.link] @ a.T_local, poses[b.link] @ b.T_local
            for s in range(len(qs)):
                oa = fcl.CollisionObject(a.fcl_geom, fcl.Transform(Ta[s, :3, :3], Ta[s, :3, 3]))
                ob = fcl.CollisionObject(b.fcl_geom, fcl.Transform(Tb[s, :3, :3], Tb[s, :3, 3]))
                if fcl.collide(oa, ob, fcl.CollisionRequest(), fcl.CollisionResult()):
                    brute.append((s, f"{a.link}~{b.link}"))
                    break
        assert sorted(fast) == sorted(brute)
        assert len(brute) >= 5  # random configurations: many pairs touch
    assert len(TrajectoryValidator(ps, None).self_pairs) == 25  # adjacent links and the gripper's own parts left out
    assert ("forearm_link", "tool_frame") in {(val.shapes[i].link, val.shapes[j].link) for i, j in val.self_pairs}


def test_validator_refuses_a_trajectory_through_a_self_collision(world):
    """A move whose waypoints are free but that passes through the arm touching itself (the gripper against
    the forearm or the upper arm, nothing else) is refused, with the pair named."""
    _, ps = world
    val = TrajectoryValidator(ps, None)
    lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
    rng = np.random.default_rng(29)
    for _ in range(2000):
        q = rng.uniform(lo, hi)
        hit = val.config_hits(q)
        if not hit.startswith(("forearm_link~", "arm_link~")) or len(val.hits(q[None])) != 1:
            continue
        # free ends on either side, the touching pose halfway: one joint turned either way
        for j, step in itertools.product(range(1, 6), (0.3, 0.6, 0.9)):
            ends = [q - step * np.eye(6)[j], q + step * np.eye(6)[j]]
            if all(np.all(e >= lo) and np.all(e <= hi) and val.config_hits(e) == "" for e in ends):
                break
        else:
            continue
        break
    else:
        pytest.fail("no free-ended move through a self-collision found")
    r = val.validate(timing.time_linear(np.stack([ends[0], ends[1]]), 0.8, "edge"))
    assert not r.ok and r.hit.split("~")[0] in ("forearm_link", "arm_link"), r
    assert r.hit.split("~")[1] in ("gripper_base_link", "camera_link"), r


def test_validator_point_hits_on_trajectory_samples_equal_a_brute_force_test(world):
    """With ``consecutive`` samples (the blocked KD-tree prefilter), the first colliding sample of every
    shape is the one found asking sample by sample, on 40 short moves (5 of them hit the canopy), and the
    brute-force one on three of them (two that hit)."""
    _, ps = world
    val = TrajectoryValidator(ps, None)
    rng = np.random.default_rng(17)
    lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
    n_hit, brute = 0, {True: 0, False: 0}
    for _ in range(40):
        q0 = rng.uniform(lo, hi)
        traj = timing.time_linear(np.stack([q0, np.clip(q0 + rng.uniform(-0.3, 0.3, 6), lo, hi)]), 0.8, "x")
        _, qs = val.samples(traj)
        fast = [h for h in val.hits(qs, consecutive=True) if h[1].endswith("~hard_point")]
        assert fast == [h for h in val.hits(qs) if h[1].endswith("~hard_point")]
        n_hit += bool(fast)
        if brute[bool(fast)] < (2 if fast else 1) and len(qs) > 3 * 8:  # (3-4 s each)
            brute[bool(fast)] += 1
            assert fast == _brute_force_point_hits(val, qs)
    assert n_hit >= 3 and brute == {True: 2, False: 1}


@pytest.mark.parametrize("block", [1, 7, 32, 1000])
def test_blocked_aabb_overlaps_match_the_full_matrix(block):
    """The validator's blocked broad phase returns exactly np.nonzero of the full overlap matrix."""
    rng = np.random.default_rng(11)
    c = np.cumsum(rng.normal(0, 0.02, (203, 3)), axis=0)  # a swept shape: consecutive boxes are close
    lo, hi = c - 0.05, c + 0.05
    pc = rng.uniform(c.min(0), c.max(0), (40, 3))
    plo, phi = pc - rng.uniform(0.01, 0.1, (40, 3)), pc + rng.uniform(0.01, 0.1, (40, 3))
    ok = rng.random(40) > 0.3
    full = np.all(lo[:, None] <= phi[None], axis=2) & np.all(hi[:, None] >= plo[None], axis=2)
    for mask in (None, ok):
        want = np.nonzero(full if mask is None else full & mask[None])
        got = aabb_overlaps(lo, hi, plo, phi, mask, block=block)
        assert len(want[0]) > 20
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_checker_with_other_padding_shares_obstacles_and_matches_a_fresh_build(world):
    """``with_config`` (shared octrees, new margins) gives the verdicts of a checker built from scratch."""
    _, ps = world
    planner = Planner(ps)
    base = planner.checker(0, cluster_soft=True)
    shared = planner.checker(0, cluster_soft=True, pad_m=0.003)
    fresh_cfg = dataclasses.replace(base.config, pad_m=0.003, validator_margin_m=0.001)
    fresh = type(base)(ps, 0, fresh_cfg, base.soft_apple_ids)
    assert shared.config == fresh_cfg and shared.geom_model is base.geom_model
    rng = np.random.default_rng(5)
    qs = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (300, 6))
    a = [shared.in_collision(q) for q in qs]
    assert a == [fresh.in_collision(q) for q in qs]
    assert 30 < sum(a) < 270
    assert sum(base.in_collision(q) for q in qs) >= sum(a)  # more padding: never fewer hits
    with pytest.raises(ValueError, match="attached_radius_m"):
        base.with_config(dataclasses.replace(base.config, attached_radius_m=0.04))


def test_remembered_path_verdicts_equal_fresh_checks_and_stay_with_their_padding(world):
    _, ps = world
    planner = Planner(ps)
    chk = planner.checker(0, cluster_soft=True)
    rng = np.random.default_rng(8)
    edges = [rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (2, 6)) * 0.5 for _ in range(40)]
    first = [chk.path_free(e) for e in edges]
    n = chk.n_checks
    assert [chk.path_free(e.copy()) for e in edges] == first  # equal arrays, other objects: remembered
    assert chk.n_checks == n  # ... without checking again
    assert [chk._path_free(e) for e in edges] == first  # and what a fresh check says
    assert 3 < sum(first) < 37
    loose = planner.checker(0, cluster_soft=True, pad_m=0.003)
    assert not loose._verdicts  # a padding variant does not inherit verdicts made at another padding
    assert all(loose.path_free(e) for e, ok in zip(edges, first, strict=True) if ok)  # less padding: still free


def test_partial_shortcut_shortens_a_zigzag_and_keeps_it_free(world):
    from pomona.services.planner.ompl_planner import partial_shortcut

    _, ps = world
    chk = Planner(ps).checker(None)
    goal = Q_START + np.array([0.4, 0.0, 0.0, 0.5, 0.0, 0.0])  # base and wrist turn: a free straight edge
    assert chk.edge_free(Q_START, goal)
    t = np.linspace(0.0, 1.0, 7)[:, None]
    zig = Q_START + t * (goal - Q_START)
    zig[1:-1:2, 4] += 0.15  # the wrist swings out and back on every other waypoint
    assert chk.path_free(zig)
    out = partial_shortcut(chk, zig, np.random.default_rng(0), tries=30)
    np.testing.assert_array_equal(out[0], zig[0])
    np.testing.assert_array_equal(out[-1], zig[-1])
    assert chk.path_free(out)

    def length(p):
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    assert length(out) < length(zig) - 0.1


def _timed_random_path(kind: str, seed: int, label: str = "x"):
    """A random 5-waypoint joint path and its timing at 0.8 scaling (``kind``: linear, toppra (our
    engine) or toppra-package)."""
    path = np.cumsum(np.random.default_rng(seed).normal(0, 0.3, (5, 6)), axis=0)
    if kind == "linear":
        traj = timing.time_linear(path, 0.8, label)
    else:
        traj = timing.time_toppra(path, 0.8, label, engine="toppra" if kind == "toppra-package" else "pomona")
    assert traj is not None
    return path, traj


@pytest.mark.parametrize("kind", ["linear", "toppra", "toppra-package"])
def test_timing_respects_limits(kind):
    path, traj = _timed_random_path(kind, 4)
    v, a = timing.limits(0.8)
    dt = np.diff(traj.times_s)
    vel = np.diff(traj.positions_rad, axis=0) / dt[:, None]
    assert np.all(np.abs(vel) <= v * 1.001 + 1e-9)
    assert np.all(np.abs(traj.velocities_rad_s) <= v * 1.001 + 1e-9)
    assert np.all(np.abs(traj.accelerations_rad_s2) <= a * 1.005 + 1e-6)  # TOPP-RA grid: 0.2 % seen
    assert timing.check_limits(traj, 0.8) == []
    np.testing.assert_allclose(traj.positions_rad[0], path[0])
    np.testing.assert_allclose(traj.positions_rad[-1], path[-1])
    assert traj.joint_names == list(ARM_JOINT_NAMES)


def test_a_declared_acceleration_over_the_limit_is_caught_where_finite_differences_pass():
    """The arm refuses a trajectory on its declared accelerations (harvest, seed 1066): so does the check."""
    _, traj = _timed_random_path("toppra", 4)
    assert timing.check_limits(traj, 0.8) == []
    v, a = timing.limits(0.8)
    bad = dataclasses.replace(traj, accelerations_rad_s2=traj.accelerations_rad_s2.copy())
    bad.accelerations_rad_s2[len(bad.times_s) // 2, 2] = 1.5 * a[2]
    assert any("declared acceleration" in p for p in timing.check_limits(bad, 0.8))
    bad = dataclasses.replace(traj, velocities_rad_s=traj.velocities_rad_s.copy())
    bad.velocities_rad_s[len(bad.times_s) // 2, 1] = 1.1 * v[1]
    assert any("declared velocity" in p for p in timing.check_limits(bad, 0.8))


@pytest.mark.parametrize("kind", ["linear", "toppra"])
def test_reversed_timing_plays_the_same_motion_backwards_within_the_limits(kind):
    path, fwd = _timed_random_path(kind, 5, "approach")
    back = timing.time_reversed(fwd, "retreat")
    assert back.label == "retreat" and back.duration_s == pytest.approx(fwd.duration_s)
    np.testing.assert_allclose(back.positions_rad[0], path[-1])
    np.testing.assert_allclose(back.positions_rad[-1], path[0])
    np.testing.assert_allclose(back.velocities_rad_s[[0, -1]], 0.0, atol=1e-12)
    # velocity = finite difference of the positions (a sign error would flip it)
    mid = len(back.times_s) // 2
    fd = (back.positions_rad[mid + 1] - back.positions_rad[mid - 1]) / (back.times_s[mid + 1] - back.times_s[mid - 1])
    np.testing.assert_allclose(back.velocities_rad_s[mid], fd, atol=0.05 * np.abs(fd).max() + 1e-3)
    assert timing.check_limits(back, 0.8) == []


def test_toppra_with_reused_constraints_equals_a_fresh_build():
    """The cached TOPP-RA constraints are not changed by a run: a later run gives what fresh ones give."""
    rng = np.random.default_rng(11)
    paths = [np.cumsum(rng.normal(0, 0.15, (6, 6)), axis=0) + Q_START for _ in range(2)]
    timing._toppra_constraints.cache_clear()
    fresh = timing.time_toppra(paths[0], 0.8, "a", engine="toppra")
    timing.time_toppra(paths[1], 0.8, "b", engine="toppra")
    timing.time_toppra(paths[1], 0.5, "c", engine="toppra")
    again = timing.time_toppra(paths[0], 0.8, "a", engine="toppra")
    assert fresh is not None and again is not None
    assert timing._toppra_constraints.cache_info().hits >= 1
    for f in ("times_s", "positions_rad", "velocities_rad_s", "accelerations_rad_s2"):
        np.testing.assert_array_equal(getattr(fresh, f), getattr(again, f))


def test_lower_bound_is_met_by_a_straight_move():
    q0, q1 = np.zeros(6), np.array([1.0, -0.5, 0.8, 0.2, -1.0, 2.0])
    traj = timing.time_linear(np.stack([q0, q1]), 0.8, "x")
    lb = timing.lower_bound_s(q0, q1, 0.8)
    assert lb <= traj.duration_s + 1e-9


def _plan_apple(ps, aid, cfg=None):
    cfg = cfg or PlannerConfig()
    planner = Planner(ps, cfg)
    req = PlanRequest(f"t-{aid}", Q_START, "apple", apple_id=aid, timeout_s=30.0)  # load-independent
    return planner.solve(build_problem(req, ps, cfg))


def _twin_hard_contacts(world, segments) -> list[str]:
    from pomona.sim import judge as sim_judge

    out = []
    for seg in segments:
        world.set_arm(seg.positions_rad[0])
        j = sim_judge.execute(world, seg)
        assert j.success, j.message
        out += [f"{seg.label}:{c.link}~{c.object_name}" for c in j.contacts if c.hard]
    return out


@pytest.mark.slow
def test_returned_trajectories_do_not_collide_in_ground_truth(world):
    """Every segment (to_pregrasp, approach, retreat, to_box) executed in the twin: no hard contact."""
    from pomona.sim.reachability import ReachabilityChecker
    from pomona.sim.world import World

    sc, ps = world
    w = World(sc)
    reachable = [aid for aid, r in ReachabilityChecker(w).check_all().items() if r.reachable][:4]
    assert reachable
    n_ok = 0
    planner = Planner(ps)
    for aid in reachable:
        try:
            res = planner.solve(build_problem(PlanRequest(f"t-{aid}", Q_START, "apple", apple_id=aid, timeout_s=30.0),
                                              ps, planner.config))
            box = planner.solve(build_problem(PlanRequest(f"t-{aid}-box", res.segments[-1].positions_rad[-1], "box",
                                                          apple_id=aid, timeout_s=30.0), ps, planner.config))
        except PlanFailure:
            continue
        n_ok += 1
        segs = [*res.segments, *box.segments]
        assert [s.label for s in segs] == ["to_pregrasp", "approach", "retreat", "to_box"]
        np.testing.assert_allclose(segs[0].positions_rad[0], Q_START)
        for a, b in itertools.pairwise(segs):  # segments join up
            np.testing.assert_allclose(a.positions_rad[-1], b.positions_rad[0], atol=1e-9)
        for s in segs:
            assert timing.check_limits(s, 0.8) == []
        assert _twin_hard_contacts(w, segs) == [], aid
    assert n_ok >= 2


@pytest.mark.slow
def test_apple_behind_a_wire_is_refused_or_reached_around(world):
    from pomona.sim.scene import Wire

    sc, ps = world
    reachable = []
    for aid in (9, 7, 0, 1):  # plannable in this scene without the wire
        try:
            _plan_apple(ps, aid)
            reachable.append(aid)
            break
        except PlanFailure:
            pass
    assert reachable, "the test scene must have a plannable apple"
    aid = reachable[0]
    apple = sc.apple(aid)
    base = np.array(sc.station.base_m)
    c = np.array(apple.centre_m)
    toward = (c - base) * np.array([1, 1, 0])
    toward /= np.linalg.norm(toward)
    mid = c - toward * (apple.radius_m + 0.03)  # a bare 2 mm wire across the approach, 3 cm in front
    side = np.cross(toward, [0, 0, 1.0])
    wire = Wire("test_wire", tuple(mid - side), tuple(mid + side), 0.001)
    sc2 = dataclasses.replace(sc, wires=[*sc.wires, wire])
    clouds, apples = bench.oracle_perception(sc2)
    ps2 = build_scene(bench.scene_config_for(sc2), clouds, apples)
    from pomona.sim.world import World

    try:
        res = _plan_apple(ps2, aid)
    except PlanFailure as exc:
        assert exc.error in (PlanError.GOAL_IN_COLLISION, PlanError.NO_IK, PlanError.NO_PATH)
        return
    hard = _twin_hard_contacts(World(sc2), res.segments)  # reached around the wire: no hard contact
    assert hard == []
    assert not any("test_wire" in h for h in hard)


def test_bad_problems_raise_with_the_problem(world):
    _, ps = world
    cfg = PlannerConfig()
    with pytest.raises(PlanFailure) as ei:
        build_problem(PlanRequest("x", Q_START, "apple", apple_id=99999), ps, cfg)
    assert ei.value.error is PlanError.INVALID_REQUEST and ei.value.problem is not None
    with pytest.raises(PlanFailure) as ei:
        build_problem(PlanRequest("x", Q_START, "joints", joints_rad=np.zeros(6), planner="Nope"), ps, cfg)
    assert "unknown planner" in ei.value.message
    planner = Planner(ps, cfg)
    bad_start = np.array([0.0, 2.6, -2.6, 0.0, 0.0, 0.0])  # folded into itself / the platform
    with pytest.raises(PlanFailure) as ei:
        planner.solve(build_problem(PlanRequest("x", bad_start, "joints", joints_rad=Q_START), ps, cfg))
    assert ei.value.error is PlanError.START_IN_COLLISION


def test_an_apple_out_of_reach_is_refused_before_any_checker_is_built(world):
    _, ps = world
    cfg = PlannerConfig()
    planner = Planner(ps, cfg)
    far = max(ps.apples.values(), key=lambda a: np.linalg.norm(a.centre_base_m))
    assert out_of_reach(IkTarget(far.centre_base_m, far.approach_base))
    with pytest.raises(PlanFailure) as ei:
        planner.solve(build_problem(PlanRequest("far", Q_START, "apple", apple_id=far.apple_id), ps, cfg))
    assert ei.value.error is PlanError.NO_IK and f"apple {far.apple_id} is out of reach" in ei.value.message
    assert planner._checkers == {}  # (about 25 ms each on this scene)


def test_edges_certified_by_the_checker_pass_the_validator(world):
    """Whole-edge checks (coarse + fine levels, Lipschitz-sized steps) never pass an edge that the
    independent validator, at 4 mm, finds colliding."""
    _, ps = world
    chk = Planner(ps).checker(None)
    val = TrajectoryValidator(ps, None)
    rng = np.random.default_rng(5)
    n_free = n_blocked = 0
    for _ in range(150):
        q = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad())
        if chk.in_collision(q):
            continue
        q1 = np.clip(q + rng.normal(0, 0.4, 6), rd.lower_limits_rad(), rd.upper_limits_rad())
        path = np.stack([q, q1])
        if chk.path_free(path):
            n_free += 1
            traj = timing.time_linear(path, 0.8, "edge")
            r = val.validate(traj)
            assert r.ok, (q, q1, r.hit)
        else:
            n_blocked += 1
    assert n_free > 20 and n_blocked > 5


def _param_samples_numpy(path: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The numpy that ``CollisionChecker.param_samples`` compiles (its version before session 18)."""
    d = robot_model.displacement_bound_m(np.diff(path, axis=0))
    u_pts = np.concatenate([[0.0], np.cumsum(d)])
    if u_pts[-1] == 0.0:
        return path[:1].copy(), np.zeros(1)
    u = np.linspace(0.0, u_pts[-1], max(1, int(np.ceil(u_pts[-1] / step_m))) + 1)
    return np.stack([np.interp(u, u_pts, path[:, j]) for j in range(path.shape[1])], axis=1), u


def test_param_samples_equal_numpys_linspace_and_interp_to_the_bit() -> None:
    rng = np.random.default_rng(31)
    n_samples = 0
    for t in range(3000):
        m = int(rng.integers(2, 8))
        path = rng.uniform(-3.0, 3.0, (m, 6))
        if t % 5 == 0:
            path[int(rng.integers(0, m))] = path[int(rng.integers(0, m))]  # a repeated waypoint
        if t % 7 == 0:
            path[:, int(rng.integers(0, 6))] = 0.5  # a joint that does not move
        step = (0.012, 0.076, 0.5)[t % 3]
        qs, u = CollisionChecker.param_samples(path, step)
        ref_qs, ref_u = _param_samples_numpy(path, step)
        assert np.array_equal(qs, ref_qs) and np.array_equal(u, ref_u), t
        n_samples += len(u)
    still = np.zeros((3, 6))
    assert [a.shape for a in CollisionChecker.param_samples(still, 0.01)] == [(1, 6), (1,)]
    assert n_samples > 100_000
