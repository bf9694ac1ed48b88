"""``pomona bench views``: candidate camera poses, their IK offsets, and the greedy choice."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pomona.bench import views
from pomona.common import frames


def test_camera_target_axis_and_level_image_rows():
    t = views.CameraTarget("t", (0.1, -0.05, 1.35), elevation_deg=-35.0, yaw_deg=30.0)
    T = t.matrix_world()
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.05, 1.35])
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    z = R[:, 2]
    assert math.degrees(math.asin(z[2])) == pytest.approx(-35.0)
    assert math.degrees(math.atan2(z[0], z[1])) == pytest.approx(30.0)  # from +y towards +x
    assert R[2, 0] == pytest.approx(0.0, abs=1e-12), "image x (columns) stays level"
    assert R[2, 1] < 0, "image y (rows) points down"


def test_offsets_put_the_camera_at_its_target():
    from pomona.common.robot import Gen3Lite
    from pomona.services.camera.pose import camera_pose_world
    from pomona.services.planner.scene import base_pose
    from pomona.sim.generate import START_JOINTS_RAD, generate_scene

    st = generate_scene(1090).station
    T_wb = base_pose(st.base_m, st.base_yaw_rad)
    q0 = np.asarray(START_JOINTS_RAD)
    target = views.CameraTarget("down", (0.0, -0.05, 1.35), -35.0)
    offsets = views.offsets_for_targets((target, views.CameraTarget("far", (0.0, 3.0, 1.3), 0.0)), T_wb, q0)
    assert set(offsets) == {"down"}, "a target out of reach is left out"
    T = frames.pose_to_matrix(camera_pose_world(Gen3Lite(), q0 + offsets["down"], T_wb))
    # offsets are rounded to 0.01 rad, so the camera lands within a few mm / a degree of the target
    np.testing.assert_allclose(T[:3, 3], target.position_m, atol=0.02)
    assert math.degrees(math.acos(np.clip(T[:3, 2] @ target.matrix_world()[:3, 2], -1, 1))) < 2.0


def test_greedy_and_cumulative_counts():
    scenes = [{"a": {1, 2}, "b": {3}, "c": {2, 3, 4}}, {"a": set(), "b": {7}, "c": set()}]
    assert views.cumulative(scenes, ["a", "b", "c"]) == [("a", 2), ("b", 4), ("c", 5)]
    # after "a", "c" adds 2 (3, 4) and "b" adds 2 (3, 7): a tie goes to the first listed
    assert views.greedy(scenes, "a", 3) == [("a", 2), ("b", 4), ("c", 5)]
    assert views.greedy(scenes, "c", 2) == [("c", 3), ("a", 4)]


@pytest.mark.slow
def test_seen_apples_counts_only_reachable_apples_showing_enough():
    from pomona.services.orchestrator.service import DEFAULT_VIEW_OFFSETS_RAD

    offs = {"start": np.zeros(6), "down": np.asarray(DEFAULT_VIEW_OFFSETS_RAD[1])}
    seen, n_reachable = views.seen_apples(1090, offs, min_pixels=200)
    assert seen["down"] - seen["start"], "looking down at the canopy front shows apples the start pose does not"
    assert len(seen["start"] | seen["down"]) <= n_reachable
    loose, _ = views.seen_apples(1090, {"start": np.zeros(6)}, min_pixels=1)
    assert seen["start"] <= loose["start"]


@pytest.mark.slow
def test_every_default_view_is_a_pose_the_arm_can_hold():
    """Each built-in observation pose is within the joint limits and touches nothing hard in the twin
    (held-out seeds, the station and trees of generated scenes)."""
    from pomona.common import robot_description as rd
    from pomona.services.orchestrator.service import DEFAULT_VIEW_OFFSETS_RAD
    from pomona.sim.generate import START_JOINTS_RAD, generate_scene
    from pomona.sim.world import World

    lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
    for seed in (1090, 1100):
        w = World(generate_scene(seed))
        for k, offset in enumerate(DEFAULT_VIEW_OFFSETS_RAD):
            q = np.asarray(START_JOINTS_RAD) + np.asarray(offset)
            assert np.all(q >= lo) and np.all(q <= hi), f"view {k}: {q} outside the joint limits"
            w.set_arm(q)
            hard = [c for c in w.contacts() if w.built.geoms.hard[c.other_geom]]
            assert not hard, f"seed {seed}, view {k} touches something hard: {hard[:3]}"
