"""OMPL's tree step (``PlannerConfig.ompl_range_rad``) reaches the planner."""

from __future__ import annotations

import numpy as np
import pytest
from pomona.common import robot_description as rd
from pomona.services.planner.core import Planner, PlannerConfig
from pomona.services.planner.ompl_planner import plan_joint_path
from pomona.services.planner.scene import SceneConfig, build_scene


@pytest.fixture(scope="module")
def free_checker():
    return Planner(build_scene(SceneConfig(), [], None)).checker(None)


@pytest.mark.parametrize("range_rad", [0.3, 0.8])
def test_every_raw_edge_is_at_most_the_range(free_checker, range_rad):
    q0 = np.array(rd.NAMED_POSES["home"])
    q1 = q0 + np.array([1.2, 0.3, -0.4, 1.0, 0.5, -1.1])
    assert not free_checker.in_collision(q1) and free_checker.edge_free(q0, q1)
    res = plan_joint_path(free_checker, q0, q1, "RRTConnect", 5.0, simplify=False, range_rad=range_rad)
    steps = np.linalg.norm(np.diff(res.raw_path, axis=0), axis=1)
    assert np.max(steps) <= range_rad + 1e-9
    assert len(res.raw_path) - 1 >= np.ceil(np.linalg.norm(q1 - q0) / range_rad) - 1e-9
    np.testing.assert_allclose(res.raw_path[0], q0)
    np.testing.assert_allclose(res.raw_path[-1], q1)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_range_is_checked(free_checker, bad):
    with pytest.raises(ValueError, match="ompl_range_rad"):
        PlannerConfig(ompl_range_rad=bad)
    q0 = np.array(rd.NAMED_POSES["home"])
    with pytest.raises(ValueError, match="range_rad"):
        plan_joint_path(free_checker, q0, q0 + 0.1, "RRTConnect", 1.0, range_rad=bad)
