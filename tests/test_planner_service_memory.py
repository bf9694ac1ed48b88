"""The planner's scene memory: the views of a harvest run fuse into one map, a new run starts empty.

Pure tests of :class:`SceneMemory`, then the planner as its own process fed over zenoh on loopback.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    LabeledPointCloud,
    PixelClass,
    PlanError,
    PlanningSceneSummary,
    PlanReply,
    PlanRequest,
)
from pomona.common.robot import Gen3Lite
from pomona.common.transport import Latest, QueryTimeout, TransportConfig, TypedPublisher, open_session, query
from pomona.services.planner.scene import (
    MemoryConfig,
    SceneConfig,
    SceneError,
    SceneMemory,
    base_pose,
    build_scene,
)
from pomona.services.planner.service import build_parser
from pomona.sim.generate import START_JOINTS_RAD


def cloud(cls: PixelClass, xyz, seq: int, run_id: str = "r1", stamp_s: float | None = None) -> LabeledPointCloud:
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    n = xyz.shape[0]
    stamp = int(1e9 * (seq if stamp_s is None else stamp_s))
    return LabeledPointCloud(stamp_ns=stamp, seq=seq, frame_id="world", xyz_m=xyz,
                             class_id=np.full(n, int(cls), np.uint8), instance_id=np.full(n, -1, np.int32),
                             run_id=run_id)


def block(centre, half=0.03, step=0.005):
    """Points filling a cube (a dense branch knot)."""
    g = np.arange(-half, half + 1e-9, step)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1) + np.asarray(centre)


def points_of(mem: SceneMemory, cls: PixelClass) -> np.ndarray:
    for c in mem.clouds():
        if c.class_id.size and int(c.class_id[0]) == int(cls):
            return c.xyz_m
    return np.zeros((0, 3), np.float32)


# --------------------------------------------------------------------------- pure


def test_accumulate_fuses_hard_and_soft_classes_and_keeps_apples_from_the_newest_update():
    mem = SceneMemory()
    mem.add(cloud(PixelClass.BRANCH, [[0.1, 0.5, 0.8]], 1))
    mem.add(cloud(PixelClass.LEAVES, [[0.2, 0.5, 0.8]], 1))
    mem.add(cloud(PixelClass.APPLE, [[0.3, 0.5, 0.8]], 1))
    mem.add(cloud(PixelClass.BRANCH, [[-0.1, 0.5, 0.8], [0.1, 0.5, 0.8]], 2))  # one new point, one seen before
    mem.add(cloud(PixelClass.METAL_WIRE, [[0.0, 0.6, 0.9]], 2))
    mem.add(cloud(PixelClass.APPLE, [[0.4, 0.5, 0.8]], 2))
    assert mem.n_updates == 2 and mem.run_id == "r1"
    br = points_of(mem, PixelClass.BRANCH)
    assert br.shape == (2, 3)  # the point seen twice is kept once
    np.testing.assert_allclose(sorted(br[:, 0]), [-0.1, 0.1], atol=1e-6)
    assert points_of(mem, PixelClass.LEAVES).shape == (1, 3)  # from update 1, not seen in 2: kept
    assert points_of(mem, PixelClass.METAL_WIRE).shape == (1, 3)
    np.testing.assert_allclose(points_of(mem, PixelClass.APPLE), [[0.4, 0.5, 0.8]], atol=1e-6)  # newest only
    assert all(c.seq == 2 and c.run_id == "r1" for c in mem.clouds())


def test_clear_keeps_only_the_newest_update():
    mem = SceneMemory(MemoryConfig(policy="clear"))
    mem.add(cloud(PixelClass.BRANCH, [[0.1, 0.5, 0.8]], 1))
    mem.add(cloud(PixelClass.BRANCH, [[-0.1, 0.5, 0.8]], 2))
    mem.add(cloud(PixelClass.LEAVES, [[0.2, 0.5, 0.8]], 1))  # late cloud of the older update: dropped
    assert mem.n_updates == 1
    np.testing.assert_allclose(points_of(mem, PixelClass.BRANCH), [[-0.1, 0.5, 0.8]], atol=1e-6)
    assert points_of(mem, PixelClass.LEAVES).shape == (0, 3)


def test_a_new_run_starts_an_empty_map_and_late_clouds_of_the_old_run_are_ignored():
    mem = SceneMemory()
    mem.add(cloud(PixelClass.BRANCH, [[0.1, 0.5, 0.8]], 1, "a"))
    mem.add(cloud(PixelClass.BRANCH, [[0.2, 0.5, 0.8]], 2, "a"))
    assert mem.add(cloud(PixelClass.BRANCH, [[0.3, 0.5, 0.8]], 3, "b"))
    assert mem.n_updates == 1 and mem.run_id == "b"
    np.testing.assert_allclose(points_of(mem, PixelClass.BRANCH), [[0.3, 0.5, 0.8]], atol=1e-6)
    assert not mem.add(cloud(PixelClass.BRANCH, [[0.2, 0.5, 0.8]], 2, "a"))  # older than run b's map
    assert mem.run_id == "b" and points_of(mem, PixelClass.BRANCH).shape == (1, 3)


def test_bounds_max_updates_and_max_age():
    mem = SceneMemory(MemoryConfig(max_updates=2))
    for k in range(1, 5):
        mem.add(cloud(PixelClass.BRANCH, [[0.1 * k, 0.5, 0.8]], k))
    assert mem.n_updates == 2
    np.testing.assert_allclose(sorted(points_of(mem, PixelClass.BRANCH)[:, 0]), [0.3, 0.4], atol=1e-6)
    mem = SceneMemory(MemoryConfig(max_age_s=10.0))
    mem.add(cloud(PixelClass.BRANCH, [[0.1, 0.5, 0.8]], 1, stamp_s=100.0))
    mem.add(cloud(PixelClass.BRANCH, [[0.2, 0.5, 0.8]], 2, stamp_s=105.0))
    mem.add(cloud(PixelClass.BRANCH, [[0.3, 0.5, 0.8]], 3, stamp_s=112.0))  # update 1 is now 12 s old
    assert mem.n_updates == 2
    np.testing.assert_allclose(sorted(points_of(mem, PixelClass.BRANCH)[:, 0]), [0.2, 0.3], atol=1e-6)


def test_fused_clouds_build_a_scene_with_both_views_obstacles():
    cfg = SceneConfig(base_pose_world=base_pose((0.0, 0.0, 0.6), np.pi / 2))
    mem = SceneMemory()
    mem.add(cloud(PixelClass.BRANCH, block((0.2, 0.5, 0.9), 0.02), 1))
    mem.add(cloud(PixelClass.BRANCH, block((-0.2, 0.5, 0.9), 0.02), 2))
    both = build_scene(cfg, mem.clouds(), None)
    first = build_scene(cfg, [cloud(PixelClass.BRANCH, block((0.2, 0.5, 0.9), 0.02), 1)], None)
    last = build_scene(cfg, [cloud(PixelClass.BRANCH, block((-0.2, 0.5, 0.9), 0.02), 2)], None)
    assert both.n_hard_voxels == first.n_hard_voxels + last.n_hard_voxels  # disjoint knots
    assert last.n_hard_voxels > 0
    assert both.cloud_seq == 2


def test_bad_memory_inputs_are_refused():
    with pytest.raises(ValueError, match="policy"):
        MemoryConfig(policy="forever")
    with pytest.raises(ValueError, match="max_updates"):
        MemoryConfig(max_updates=0)
    mem = SceneMemory()
    with pytest.raises(SceneError, match="frame 'world'"):
        c = cloud(PixelClass.BRANCH, [[0, 0, 0]], 1)
        mem.add(LabeledPointCloud(c.stamp_ns, c.seq, "camera_color_optical_frame", c.xyz_m, c.class_id,
                                  c.instance_id))
    mixed = cloud(PixelClass.BRANCH, [[0, 0, 0], [0, 0, 0.1]], 1)
    mixed.class_id[1] = int(PixelClass.LEAVES)
    with pytest.raises(SceneError, match="per-class"):
        mem.add(mixed)
    with pytest.raises(SceneError, match="key of class"):  # a branch cloud on the wire key
        mem.add(cloud(PixelClass.BRANCH, [[0, 0, 0]], 1), int(PixelClass.METAL_WIRE))


def test_missing_classes_names_the_clouds_an_update_lacks_empty_ones_included():
    mem = SceneMemory()
    assert mem.missing_classes(3) == {int(c) for c in PixelClass}
    mem.add(cloud(PixelClass.BRANCH, [[0, 0, 0]], 3), int(PixelClass.BRANCH))
    mem.add(cloud(PixelClass.METAL_WIRE, np.zeros((0, 3)), 3), int(PixelClass.METAL_WIRE))  # empty: its key says
    assert mem.missing_classes(3) == {int(c) for c in PixelClass} - {int(PixelClass.BRANCH), int(PixelClass.METAL_WIRE)}
    for c in set(PixelClass) - {PixelClass.BRANCH, PixelClass.METAL_WIRE}:
        mem.add(cloud(c, np.zeros((0, 3)), 3), int(c))
    assert mem.missing_classes(3) == set()
    assert len(points_of(mem, PixelClass.BRANCH)) == 1  # empty clouds of other classes change nothing


# --------------------------------------------------------------------------- the service process


def _start_planner(rid: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pomona.services.planner.service", "--robot-id", rid, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _publish_until(session, ks: KeySpace, summary: Latest, clouds: list[LabeledPointCloud], ok, timeout_s=40.0):
    pubs = {int(c.class_id[0]): TypedPublisher(session, ks.perception_cloud(PixelClass(int(c.class_id[0]))),
                                               LabeledPointCloud) for c in clouds}
    time.sleep(0.3)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for c in clouds:
            pubs[int(c.class_id[0])].put(c)
        try:
            s = summary.wait(3.0, newer_than=summary.count)
            while not ok(s):
                s = summary.wait(2.0, newer_than=summary.count)
            return s
        except QueryTimeout:
            continue
    raise AssertionError(f"the planner showed no scene matching the condition; last: {summary.get()}")


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["accumulate", "clear"])
def test_planner_process_plans_around_a_branch_seen_only_from_an_earlier_view(policy):
    """Update 1 sees a branch knot where the goal pose puts the gripper; update 2 (another view) does not.
    With memory the goal stays in collision; with ``clear`` (the thesis) it is planned into. A new run
    forgets the knot."""
    rid = f"t{os.getpid()}m{policy[0]}"
    ks = KeySpace(rid)
    proc = _start_planner(rid, "--scene-memory", policy)
    session = open_session(TransportConfig.from_env())
    try:
        summary = Latest(session, ks.planner_scene, PlanningSceneSummary)
        q0 = np.array(START_JOINTS_RAD)
        goal = q0 + np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])  # a base pan: the tool moves 19 cm
        defaults = build_parser().parse_args([])  # the service's default station
        T_world_base = base_pose(tuple(defaults.base_xyz), defaults.base_yaw)
        tool_world = (T_world_base @ np.append(Gen3Lite().fk(goal)[:3, 3], 1.0))[:3]
        knot = block(tool_world, 0.03)
        far = block(tool_world + np.array([0.0, 0.4, 0.3]), 0.01)  # some other branch, out of the way
        s = _publish_until(session, ks, summary, [cloud(PixelClass.BRANCH, knot, 1, "run1", stamp_s=time.time())],
                           lambda s: s.cloud_seq == 1)
        assert s.run_id == "run1" and s.n_updates == 1 and s.n_hard_voxels > 0
        n_knot = s.n_hard_voxels
        s = _publish_until(session, ks, summary, [cloud(PixelClass.BRANCH, far, 2, "run1", stamp_s=time.time())],
                           lambda s: s.cloud_seq == 2)
        req = PlanRequest("g", q0, "joints", joints_rad=goal, timeout_s=5.0)
        rep = query(session, ks.planner_plan, req, PlanReply, 30.0)
        if policy == "accumulate":
            assert s.n_updates == 2 and s.n_hard_voxels > n_knot
            assert not rep.success and rep.error is PlanError.GOAL_IN_COLLISION, rep.message
        else:
            assert s.n_updates == 1 and s.n_hard_voxels < n_knot
            assert rep.success, rep.message
        # a new harvest run: the knot is forgotten in both policies
        s = _publish_until(session, ks, summary, [cloud(PixelClass.BRANCH, far, 3, "run2", stamp_s=time.time())],
                           lambda s: s.cloud_seq == 3)
        assert s.run_id == "run2" and s.n_updates == 1
        rep = query(session, ks.planner_plan, PlanRequest("g2", q0, "joints", joints_rad=goal, timeout_s=5.0),
                    PlanReply, 30.0)
        assert rep.success, rep.message
    finally:
        session.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out.decode()[-2000:]


def test_planner_refuses_a_bad_memory_config():
    proc = subprocess.run([sys.executable, "-m", "pomona.services.planner.service", "--robot-id", "x",
                           "--memory-max-updates", "0"], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "max_updates must be >= 1" in proc.stderr


def test_planner_refuses_a_line_margin_above_the_main_margin():
    proc = subprocess.run([sys.executable, "-m", "pomona.services.planner.service", "--robot-id", "tbadpad",
                           "--pad-m", "0.008", "--line-pad-m", "0.01"], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "--line-pad-m must be in (0, --pad-m = 0.008]" in proc.stderr
