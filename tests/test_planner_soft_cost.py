"""Leaf cost: the compiled probe kinematics against pinocchio, and the cost counts leaf voxels as before."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from planner_scenes import oracle_scene
from pomona.common import robot as robot_lib
from pomona.common import robot_description as rd
from pomona.services.planner.soft_cost import PROBE_FRAMES, leaf_cost, leaf_costs, probe_points_base_m


def _pinocchio_points(qs: np.ndarray) -> np.ndarray:
    m = robot_lib.build_model()
    d = m.createData()
    fids = [m.getFrameId(f) for f in PROBE_FRAMES]
    out = []
    for q in qs:
        pin.framesForwardKinematics(m, d, q)
        out.append([d.oMf[f].translation.copy() for f in fids])
    return np.array(out)


def test_probe_points_match_pinocchio():
    qs = np.random.default_rng(5).uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (60, 6))
    np.testing.assert_allclose(probe_points_base_m(qs), _pinocchio_points(qs), rtol=0, atol=1e-12)


def test_leaf_cost_counts_the_leaf_voxels_the_probes_touch():
    _, _, _, ps = oracle_scene(1010)
    rng = np.random.default_rng(6)
    qs = rng.uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (400, 6))
    expected = int(np.count_nonzero(ps.soft_occupied(_pinocchio_points(qs))))
    assert expected > 0  # some probes are in leaves
    assert leaf_cost(ps, qs) == expected
    assert leaf_cost(ps, qs[:0]) == 0
    # one configuration at a time, as the planner's ranking of pre-grasps used to ask
    per = leaf_costs(ps, qs)
    assert per.shape == (400,) and per.sum() == expected
    assert per.tolist() == [leaf_cost(ps, q[None, :]) for q in qs]
    assert leaf_costs(ps, qs[:0]).shape == (0,)


def test_bad_configurations_are_refused():
    with pytest.raises(ValueError, match=r"shape \(n, 6\)"):
        probe_points_base_m(np.zeros((3, 5)))
