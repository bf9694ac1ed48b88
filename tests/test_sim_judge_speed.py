"""The fast judge (``judge.execute``) against the reference (``judge.execute_reference``, every
sub-step checked with full kinematics): the same contacts, and each shortcut checked on its own.

* robot-only kinematics (``ArmProbe.place``) gives bitwise the full model's robot poses;
* the sub-step schedule is bitwise the reference's;
* the clearance bounds (``scene_clearance_m``, ``self_clearance_m``) never exceed
  ``mj_geomDistance``, and ``self_pairs`` covers every robot pair MuJoCo collides;
* the travel bound (``step_travel_m``) is never exceeded by densely sampled geom points;
* whole trajectories (through a branch, a 2 mm wire, leaves, the arm itself, carrying an
  apple, harvest-like motions in a generated scene) give identical contact lists.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import pytest
from pomona.common import robot_description as rd
from pomona.common.messages import ARM_JOINT_NAMES, JointTrajectory
from pomona.sim import judge
from pomona.sim.generate import generate_scene
from pomona.sim.scene import Apple, BranchSegment, Leaf, Scene, Wire, load_scene
from pomona.sim.world import World
from sim_scenes import SIMPLE, empty, joint1_sweep, traj


@pytest.fixture(scope="module")
def simple() -> Scene:
    return load_scene(SIMPLE)


@pytest.fixture(scope="module")
def orchard() -> Scene:
    return generate_scene(1050)


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
    return lo + (hi - lo) * rng.random((n, 6))


def key(c):
    return (c.time_s, c.link, c.object_name, c.object_class, c.hard, c.depth_m)


def run_both(scene: Scene, moves: list, *, before=None) -> tuple[list, list, int, int]:
    """Run the same moves (JointTrajectory or "close"/"open") in two worlds: reference and fast."""
    w_ref, w_new = World(scene), World(scene)
    if before is not None:
        before(w_ref)
        before(w_new)
    ref, new = [], []
    steps = checks = 0
    for mv in moves:
        if mv == "close":
            assert w_ref.close_gripper().grasped_apple_id == w_new.close_gripper().grasped_apple_id
            continue
        if mv == "open":
            assert w_ref.open_gripper().message == w_new.open_gripper().message
            continue
        tr = mv(w_ref.q_rad) if callable(mv) else mv
        a = judge.execute_reference(w_ref, tr)
        b = judge.execute(w_new, tr)
        assert a.success == b.success and a.message == b.message
        assert a.n_steps == b.n_steps
        assert np.array_equal(a.final_joints_rad, b.final_joints_rad)
        ref += [key(c) for c in a.contacts]
        new += [key(c) for c in b.contacts]
        steps += a.n_steps
        checks += b.n_checks
    assert w_ref.sim_time_s == w_new.sim_time_s
    for aid in w_ref.apples:
        assert np.array_equal(w_ref.apple_centre(aid), w_new.apple_centre(aid))
    assert np.array_equal(w_ref.data.site_xpos, w_new.data.site_xpos)
    return ref, new, steps, checks


# --------------------------------------------------------------------------- the pieces

def test_substeps_are_the_reference_floats():
    rng = np.random.default_rng(3)
    q = random_q(rng, 7) * 0.3
    t = np.cumsum(np.r_[0.0, rng.uniform(0.001, 0.3, 6)])
    tr = JointTrajectory("x", list(ARM_JOINT_NAMES), t, q, np.zeros_like(q), np.zeros_like(q))
    ts, qs = [], []
    for k in range(len(t) - 1):  # the loop of execute_reference
        dq, dt = q[k + 1] - q[k], t[k + 1] - t[k]
        n = max(1, int(np.ceil(np.max(np.abs(dq)) / judge.MAX_STEP_RAD)), int(np.ceil(dt / judge.MAX_DT_S)))
        for s in range(1, n + 1):
            a = s / n
            ts.append(t[k] + a * dt)
            qs.append(q[k] + a * dq)
    t_new, q_new = judge.substeps(tr)
    assert np.array_equal(t_new, np.array(ts)) and np.array_equal(q_new, np.array(qs))


def test_robot_only_kinematics_is_bitwise(orchard):
    w = World(orchard)
    ref = World(orchard)
    probe = w.arm_probe()
    rng = np.random.default_rng(0)
    robot = np.flatnonzero(w.built.geoms.is_robot)
    bodies = np.unique(w.model.geom_bodyid[robot])
    for width in (rd.GRIPPER_OPEN_WIDTH_M, 0.03):
        w.set_gripper_width(width)
        ref.set_gripper_width(width)
        probe.sync()
        for q in random_q(rng, 20):
            probe.place(q)
            ref.set_arm(q)
            for name in ("geom_xpos", "geom_xmat"):
                assert np.array_equal(getattr(w.data, name)[robot], getattr(ref.data, name)[robot]), name
            for name in ("xpos", "xmat", "xipos", "ximat", "xquat"):
                assert np.array_equal(getattr(w.data, name)[bodies], getattr(ref.data, name)[bodies]), name


def _min_distance(m, d, g1s, g2s, cap_m: float) -> float:
    """Smallest mj_geomDistance over the pairs (not excluded) whose bounding spheres come within
    cap_m (planes: always)."""
    g1s, g2s = np.asarray(g1s), np.asarray(g2s)
    gap = (np.linalg.norm(d.geom_xpos[g1s][:, None] - d.geom_xpos[g2s][None], axis=2)
           - m.geom_rbound[g1s][:, None] - m.geom_rbound[g2s][None])
    plane = mujoco.mjtGeom.mjGEOM_PLANE
    near = (gap <= cap_m) | (m.geom_type[g1s] == plane)[:, None] | (m.geom_type[g2s] == plane)[None]
    excluded = set(m.exclude_signature.tolist())
    best = cap_m
    for i, j in zip(*np.nonzero(near), strict=True):
        g1, g2 = int(g1s[i]), int(g2s[j])
        b1, b2 = sorted((int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])))
        if (b1 << 16) + b2 in excluded:  # e.g. base_link on its platform: never a contact
            continue
        best = min(best, mujoco.mj_geomDistance(m, d, g1, g2, cap_m, None))
    return best


def test_clearance_bounds_are_conservative(orchard):
    """scene_clearance_m / self_clearance_m never exceed MuJoCo's own geom distances."""
    w = World(orchard)
    probe = w.arm_probe()
    probe.prepare_scene()
    m, d = w.model, w.data
    am, ad = probe.arm_model, probe.arm_data
    robot = probe.robot_geoms
    scene_geoms = np.flatnonzero(~w.built.geoms.is_robot)
    rng = np.random.default_rng(1)
    q0 = w.q_rad
    seen_scene, seen_self = [], []
    for q in [q0 + 2.0 * (rng.random(6) - 0.5) for _ in range(15)]:
        probe.place(np.clip(q, rd.lower_limits_rad(), rd.upper_limits_rad()))
        bound = probe.scene_clearance_m()
        seen_scene.append(bound)
        if bound > 0:  # 0: may touch
            assert _min_distance(m, d, robot, scene_geoms, 2 * probe.PROBE_RANGE_M) >= bound - 1e-9
        own = probe.self_clearance_m()
        seen_self += own.tolist()
        for k, (a, b) in enumerate(probe.self_pairs):
            if own[k] > 0:
                assert mujoco.mj_geomDistance(am, ad, int(a), int(b), 1.0, None) >= own[k] - 1e-9
    assert min(seen_scene) < 0.005 and max(seen_scene) > 0.05  # near and clear configurations were both exercised
    assert max(seen_self) > 0.0


def test_self_pairs_cover_what_mujoco_collides(simple):
    """Every robot-robot contact MuJoCo reports is between a pair in ArmProbe.self_pairs."""
    w = World(empty(simple))
    probe = w.arm_probe()
    robot_index = {int(g): k for k, g in enumerate(probe.robot_geoms)}
    pairs = {tuple(p) for p in probe.self_pairs.tolist()}
    rng = np.random.default_rng(4)
    n_self = 0
    for q in random_q(rng, 400):
        w.set_arm(q)
        for c in w.contacts():
            if w.built.geoms.kind[c.other_geom] == "robot":
                a, b = sorted((robot_index[c.robot_geom], robot_index[c.other_geom]))
                assert (a, b) in pairs
                n_self += 1
    assert n_self > 0


def test_segment_distance_against_brute_force():
    from pomona.sim.world import segment_distance

    rng = np.random.default_rng(0)
    p0, p1, q0, q1 = (rng.normal(size=(200, 3)) for _ in range(4))
    q1[:40] = q0[:40]  # points
    p1[40:60] = p0[40:60]
    p1[60:100] = p0[60:100] + 0.5 * (q1[60:100] - q0[60:100])  # parallel
    got = segment_distance(p0, p1, q0, q1)
    s = np.linspace(0, 1, 201)
    for i in range(200):
        a = p0[i] + s[:, None] * (p1[i] - p0[i])
        b = q0[i] + s[:, None] * (q1[i] - q0[i])
        brute = np.linalg.norm(a[:, None] - b[None], axis=2).min()
        assert brute - 2e-2 <= got[i] <= brute + 1e-12


def test_travel_bound_holds(orchard):
    """Densely sampled points of every robot geom (its bounding sphere's poles) never move, nor
    two collidable robot geoms approach, more than step_travel_m says along a linear joint step."""
    w = World(orchard)
    probe = w.arm_probe()
    rng = np.random.default_rng(2)
    local = np.concatenate([np.eye(3), -np.eye(3), np.zeros((1, 3))])  # unit poles and the centre
    am, ad = probe.arm_model, probe.arm_data
    rb = am.geom_rbound

    def points(q):
        ad.qpos[:] = q
        mujoco.mj_kinematics(am, ad)
        R = ad.geom_xmat.reshape(-1, 3, 3)
        return ad.geom_xpos[:, None, :] + np.einsum("gij,pj->gpi", R, local) * rb[:, None, None]

    def in_body(q, body, pts):  # points expressed in a body's frame
        ad.qpos[:] = q
        mujoco.mj_kinematics(am, ad)
        R = ad.xmat[body].reshape(3, 3)
        return (pts - ad.xpos[body]) @ R

    for q0 in random_q(rng, 10):
        dq = 0.3 * (rng.random(6) - 0.5)
        scene_bound, pair_bound = probe.step_travel_m(dq[None])
        p0 = points(q0)
        for a in np.linspace(0, 1, 21)[1:]:
            moved = np.linalg.norm(points(q0 + a * dq) - p0, axis=2).max()
            assert moved <= scene_bound[0] + 1e-12
        for k, (ga, gb) in enumerate(probe.self_pairs):
            body = int(am.geom_bodyid[ga])  # the pair's other geom moves in this geom's body frame by at most the bound
            ref = in_body(q0, body, points(q0)[gb])
            for a in np.linspace(0, 1, 11)[1:]:
                q = q0 + a * dq
                rel = np.linalg.norm(in_body(q, body, points(q)[gb]) - ref, axis=1).max()
                assert rel <= pair_bound[0, k] + 1e-12, (ga, gb)


# --------------------------------------------------------------------------- whole trajectories

@pytest.fixture(scope="module")
def sweep(simple):
    """A joint_1 swing from the start pose, and tool positions along it."""
    return joint1_sweep(simple)


def test_branch_wire_leaves_same_contacts(simple, sweep):
    q0, q1, tool = sweep
    mid = tool[5]
    branch = BranchSegment("b", "t", tuple(mid - np.array([0, 0, 0.3])), tuple(mid + np.array([0, 0, 0.3])), 0.01)
    wire = Wire("w", tuple(tool[3] - np.array([0, 0, 1.0])), tuple(tool[3] + np.array([0, 0, 1.0])), 0.001)
    leaves = [Leaf(f"l{i}", tuple(p), (0.04, 0.02, 0.0012)) for i, p in enumerate(tool[6:10])]
    for objects, duration in (({"branches": [branch]}, 1.0), ({"wires": [wire]}, 0.2),
                              ({"leaves": leaves}, 1.0), ({"branches": [branch], "wires": [wire], "leaves": leaves}, 3.0)):
        ref, new, steps, checks = run_both(empty(simple, **objects), [traj([q0, q1], duration),
                                                                      traj([q1, q0], duration)])
        assert ref and ref == new, objects.keys()
    ref, new, steps, checks = run_both(empty(simple), [traj([q0, q1], 4.0)])
    assert ref == new == [] and checks < steps / 4  # free motion is mostly skipped


def test_self_contact_same_contacts(simple):
    w = World(empty(simple))
    q0 = w.q_rad
    rng = np.random.default_rng(5)
    target = None
    for q in q0 + (random_q(rng, 400) - q0) * 0.8:
        w.set_arm(q)
        if any(w.built.geoms.kind[c.other_geom] == "robot" for c in w.contacts()):
            target = q
            break
    assert target is not None
    ref, new, _, _ = run_both(empty(simple), [traj([q0, target], 2.0), traj([target, q0], 2.0)])
    assert any(c[3] == "self" for c in ref) and ref == new


def test_carrying_an_apple_same_contacts(simple):
    w = World(empty(simple))
    T = w.world_from_tool()
    c = T[:3, 3]
    apple = Apple(0, tuple(c), 0.04, "red", stem_top_m=tuple(c + np.array([0, 0, 0.07])))
    other = Apple(1, tuple(c + np.array([0.0, 0.0, -0.3])), 0.04, "red", stem_top_m=tuple(c + np.array([0, 0, -0.23])))
    leaves = [Leaf("l0", tuple(c + np.array([0.05, 0.1, 0.0])), (0.04, 0.02, 0.0012))]
    q0 = w.q_rad
    q1 = q0 + np.array([0.5, 0.4, -0.3, 0.2, 0.3, 0.1])
    ref, new, _, _ = run_both(empty(simple, apples=[apple, other], leaves=leaves),
                              ["close", traj([q0, q1], 2.0), traj([q1, q0], 2.0), "open"])
    assert ref == new


def test_wind_falls_back_to_reference(simple, sweep):
    q0, q1, _ = sweep
    windy = dataclasses.replace(simple, wind=dataclasses.replace(simple.wind, enabled=True))
    ref, new, steps, checks = run_both(windy, [traj([q0, q1], 1.0)])
    assert ref == new and checks == steps


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "apple_ids"), [(1050, (2, 7)), (1051, (6,))])
def test_harvest_motions_same_contacts(seed, apple_ids):
    """Harvest-like joint-space motions (bench/sim_judge.py) on generated scenes; 1051's apple 6
    has several pairs starting at one sub-step (their order must be the reference's too)."""
    from pomona.bench.sim_judge import harvest_steps, run_harvest
    from pomona.common.ik import IkSolver
    from pomona.sim.reachability import ReachabilityChecker

    scene = generate_scene(seed)
    solver = IkSolver()
    checker = ReachabilityChecker(World(scene), solver)
    w_ref, w_new = World(scene), World(scene)
    rows = []
    for aid in apple_ids:
        steps = harvest_steps(w_ref, checker, solver, aid)
        assert steps is not None
        rows.append(run_harvest(w_ref, w_new, steps))
    assert all(r["identical"] for r in rows)
    assert sum(r["contacts"] for r in rows) > 0 and sum(r["checks"] for r in rows) < sum(r["sub_steps"] for r in rows)
