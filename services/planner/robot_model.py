"""Planner-side helpers on top of ``common/robot.py``: the joint-space Lipschitz constants that bound
how far any point of the robot moves for a joint step (they size the discrete edge checks)."""

from __future__ import annotations

import numpy as np

# Upper bounds, per joint, on the distance from that joint's axis to any point of the robot
# geometry distal to it (m). Any point moves at most sum_i R_i |dq_i| for a joint step dq.
# Verified against sampled geometry in tests/test_planner_core.py (capsules and boxes; a held apple sits on the joint_6 axis).
LIPSCHITZ_M_PER_RAD = np.array([0.95, 0.92, 0.62, 0.40, 0.36, 0.13])


def displacement_bound_m(dq: np.ndarray) -> np.ndarray:
    """Bound on the Cartesian displacement of any robot point for joint steps ``dq`` (..., 6)."""
    return np.abs(dq) @ LIPSCHITZ_M_PER_RAD
