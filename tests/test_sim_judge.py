"""Judging motion in the twin: hard and soft contacts, refused trajectories, the grasp rules, reachability."""

from __future__ import annotations

import dataclasses

import numpy as np
import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import pytest
from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.ik import IkProblem, IkSolver
from pomona.common.messages import JointTrajectory
from pomona.sim import judge
from pomona.sim.generate import generate_scene
from pomona.sim.reachability import ReachabilityChecker
from pomona.sim.scene import Apple, BranchSegment, Leaf, Scene, Wire, load_scene
from pomona.sim.world import World
from sim_scenes import SIMPLE, empty, joint1_sweep, traj


@pytest.fixture(scope="module")
def simple() -> Scene:
    return load_scene(SIMPLE)


@pytest.fixture(scope="module")
def sweep(simple):
    """A joint_1 swing from the start pose, and tool positions along it."""
    return joint1_sweep(simple)


def test_motion_through_branch_is_hard(simple, sweep):
    q0, q1, tool = sweep
    mid = tool[5]
    branch = BranchSegment("b", "t", tuple(mid - np.array([0, 0, 0.3])), tuple(mid + np.array([0, 0, 0.3])), 0.01)
    w = World(empty(simple, branches=[branch]))
    j = judge.execute(w, traj([q0, q1]))
    assert j.success
    hard = j.hard_contacts
    assert hard and {c.object_class for c in hard} == {"branch"} and hard[0].object_name == "b"
    assert all(c.link in ("gripper_base_link", "left_finger", "right_finger", "camera_link", "upper_wrist_link",
                          "lower_wrist_link") for c in hard)
    assert 0.0 < hard[0].time_s < 0.5  # the fingers lead the tool by up to 9 cm
    assert np.allclose(w.q_rad, q1)


def test_motion_through_leaves_is_soft(simple, sweep):
    q0, q1, tool = sweep
    leaves = [Leaf(f"l{i}", tuple(p), (0.04, 0.02, 0.0012)) for i, p in enumerate(tool[3:8])]
    w = World(empty(simple, leaves=leaves))
    j = judge.execute(w, traj([q0, q1]))
    assert j.contacts and not j.hard_contacts
    assert {c.object_class for c in j.contacts} == {"leaf"}
    assert len({c.object_name for c in j.contacts}) >= 4


def test_free_motion_has_no_contacts(simple, sweep):
    q0, q1, _ = sweep
    w = World(empty(simple))
    assert judge.execute(w, traj([q0, q1])).contacts == []


def test_thin_wire_is_caught(simple, sweep):
    """A 2 mm wire across the path of a fast swing (1 rad in 0.2 s) is still a hard contact."""
    q0, q1, tool = sweep
    wire = Wire("w", tuple(tool[5] - np.array([0, 0, 1.0])), tuple(tool[5] + np.array([0, 0, 1.0])), 0.001)
    w = World(empty(simple, wires=[wire]))
    j = judge.execute(w, traj([q0, q1], 0.2))
    assert [c.object_class for c in j.hard_contacts][:1] == ["wire"]


def test_refused_trajectories(simple):
    w = World(empty(simple))
    q0 = w.q_rad
    far = judge.execute(w, traj([q0 + 0.1, q0 + 0.2]))
    assert not far.success and "starts" in far.message
    over = q0.copy()
    over[2] = rd.upper_limits_rad()[2] + 0.1
    lim = judge.execute(w, traj([q0, over]))
    assert not lim.success and "joint_3" in lim.message
    bad = JointTrajectory("x", ["a", "b", "c", "d", "e", "f"], np.array([0.0, 1.0]), np.stack([q0, q0]),
                          np.zeros((2, 6)), np.zeros((2, 6)))
    assert "joint_names" in judge.execute(w, bad).message
    assert np.allclose(w.q_rad, q0)


# --------------------------------------------------------------------------- grasping

def apple_world(simple, offset_gripper_m=(0.0, 0.0, 0.0), radius_m=0.04) -> World:
    w = World(empty(simple))
    T = w.world_from_tool()
    Tg = w.world_from_gripper()
    c = T[:3, 3] + Tg[:3, :3] @ np.asarray(offset_gripper_m)
    apple = Apple(0, tuple(c), radius_m, "red", stem_top_m=tuple(c + np.array([0, 0, radius_m + 0.03])))
    return World(empty(simple, apples=[apple]))


def test_grasp_carry_drop(simple):
    w = apple_world(simple)
    g = w.close_gripper()
    assert g.grasped_apple_id == 0 and g.width_m == pytest.approx(0.08)
    q0 = w.q_rad
    q1 = q0 + np.array([0.4, -0.2, 0.1, 0, 0, 0])
    j = judge.execute(w, traj([q0, q1]))
    assert j.success and not j.contacts  # the held apple is not a contact
    assert np.allclose(w.apple_centre(0), w.world_from_tool()[:3, 3], atol=1e-9)
    gt = {a.apple_id: a for a in w.ground_truth().apples}
    assert gt[0].picked and not gt[0].in_box
    o = w.open_gripper()
    assert "dropped" in o.message and o.grasped_apple_id is None
    assert w.apple_centre(0)[2] == pytest.approx(0.04)
    assert not w.ground_truth().apples[0].in_box


def test_grasp_and_place_in_box(simple):
    w = apple_world(simple)
    assert w.close_gripper().grasped_apple_id == 0
    box = np.asarray(w.scene.station.box.centre_m)
    T_target = frames.make_transform(frames.frame_from_z_axis([0, 0, -1.0]), box + np.array([0, 0, 0.25]))
    prob = IkProblem.from_world(T_target, w.world_from_base(), mode="approach", max_seeds=40)
    sol = IkSolver().solve(prob, [w.q_rad])
    assert sol.success
    path = [w.q_rad + a * (sol.q - w.q_rad) for a in np.linspace(0, 1, 20)]
    judge.execute(w, traj(path, 3.0))
    assert w.over_box(w.apple_centre(0), 0.04)
    assert "placed" in w.open_gripper().message
    a = w.ground_truth().apples[0]
    assert a.picked and a.in_box


@pytest.mark.parametrize(("offset", "radius", "width", "why"), [
    ((0.03, 0.0, 0.0), 0.04, None, "off the finger pads in x"),
    ((0.0, 0.03, 0.0), 0.04, None, "off centre between the fingers"),
    ((0.0, 0.0, 0.04), 0.04, None, "beyond the fingertips"),
    ((0.0, 0.0, -0.03), 0.04, None, "too deep: inside the gripper body"),
    ((0.0, 0.0, 0.0), 0.04, 0.085, "commanded width wider than the apple"),
    ((0.0, 0.0, 0.0), 0.058, None, "wider than the open gripper"),
])
def test_grasp_refused(simple, offset, radius, width, why):
    w = apple_world(simple, offset, radius)
    g = w.close_gripper(width)
    assert g.success and g.grasped_apple_id is None, why
    assert not w.ground_truth().apples[0].picked


def test_close_width_validated(simple):
    w = apple_world(simple)
    assert not w.close_gripper(0.5).success
    assert w.close_gripper(0.0).grasped_apple_id == 0


# --------------------------------------------------------------------------- reachability

def test_reachability_hand_written(simple):
    w = World(simple)
    r = ReachabilityChecker(w).check_all()
    assert r[0].reachable and not r[1].reachable
    # the arm at the grasp holds tool_frame at the apple
    w.set_arm(r[0].q_grasp_rad)
    assert np.linalg.norm(w.world_from_tool()[:3, 3] - np.array(simple.apples[0].centre_m)) < 1e-3


def _hard_distance_m(w: World, q: np.ndarray, apple_id: int) -> float:
    """Smallest distance between the arm at ``q`` and any hard geom (the target apple left out), by
    MuJoCo's geom-to-geom distance: no contact margins involved."""
    import mujoco

    w.set_arm(q)
    m, g = w.model, w.built.geoms
    excluded = {int(x) for x in m.exclude_signature}  # body pairs MuJoCo never collides (base on platform)
    robot = np.flatnonzero(g.is_robot)
    hard = [int(h) for h in np.flatnonzero(g.hard & ~g.is_robot) if g.apple_id[h] != apple_id]
    best = np.inf
    for r in robot:
        for h in hard:
            a, b = sorted((int(m.geom_bodyid[r]), int(m.geom_bodyid[h])))
            if (a << 16) + b not in excluded:
                best = min(best, mujoco.mj_geomDistance(m, w.data, int(r), h, 0.05, None))
    return float(best)


def test_reachability_with_clearance_keeps_that_room():
    w = World(generate_scene(1001))  # 6 reachable apples, 4 of them with 5 mm of room (docs/BENCHMARKS.md)
    margins = w.model.geom_margin.copy()
    plain = ReachabilityChecker(w).check_all()
    roomy = ReachabilityChecker(w, clearance_m=0.005).check_all()
    np.testing.assert_array_equal(w.model.geom_margin, margins)  # the margins are put back
    assert {a for a, r in roomy.items() if r.reachable} < {a for a, r in plain.items() if r.reachable}
    for aid, r in roomy.items():
        if not r.reachable:
            continue
        samples = [r.q_pregrasp_rad + (r.q_grasp_rad - r.q_pregrasp_rad) * t for t in np.linspace(0, 1, 6)]
        w.set_gripper_width(rd.GRIPPER_OPEN_WIDTH_M)
        assert min(_hard_distance_m(w, q, aid) for q in samples) >= 0.005 - 1e-4


def test_reachability_clearance_is_checked():
    w = World(generate_scene(1001))
    for bad in (-0.001, 0.2, float("nan")):
        with pytest.raises(ValueError, match="clearance_m"):
            ReachabilityChecker(w, clearance_m=bad)


@pytest.mark.slow
def test_generated_scenes_have_reachable_and_unreachable():
    counts = []
    for seed in (1, 2):
        r = ReachabilityChecker(World(generate_scene(seed))).check_all()
        counts.append(sum(x.reachable for x in r.values()))
        assert 0 < counts[-1] < len(r)


def test_wind_sways_the_tree(simple):
    calm = World(simple)
    calm.apply_wind(0.4)
    assert np.allclose(calm.apple_centre(0), simple.apples[0].centre_m)
    windy = World(dataclasses.replace(simple, wind=dataclasses.replace(simple.wind, enabled=True)))
    gid = windy.built.geoms.name.index("branch_0")
    R0 = windy.data.geom_xmat[gid].reshape(3, 3).copy()
    moved = []
    for t in (0.1, 0.4, 0.7):
        windy.apply_wind(t)
        moved.append(np.linalg.norm(windy.apple_centre(0) - np.array(simple.apples[0].centre_m)))
    assert 0.002 < max(moved) < 0.1  # a few cm at 1.3 m height for 0.03 rad
    # geoms turn with their tree (orientation updated consistently with position)
    R1 = windy.data.geom_xmat[gid].reshape(3, 3)
    assert not np.allclose(R0, R1) and np.allclose(R1 @ R1.T, np.eye(3), atol=1e-9)
    assert not windy.apples[0].picked
