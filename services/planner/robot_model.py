"""Planner-side helpers on top of ``common/robot.py``: the joint-space Lipschitz constants that bound
how far any point of the robot moves for a joint step (they size the discrete edge checks)."""

from __future__ import annotations

import numpy as np


def _rot_z_to(v: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is along ``v``."""
    z = v / np.linalg.norm(v)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


# Upper bounds, per joint, on the distance from that joint's axis to any point of the robot
# geometry distal to it (m). Any point moves at most sum_i R_i |dq_i| for a joint step dq.
# Verified against sampled geometry in tests/test_planner_checker.py.
LIPSCHITZ_M_PER_RAD = np.array([0.95, 0.92, 0.62, 0.40, 0.36, 0.13])


def displacement_bound_m(dq: np.ndarray) -> np.ndarray:
    """Bound on the Cartesian displacement of any robot point for joint steps ``dq`` (..., 6)."""
    return np.abs(dq) @ LIPSCHITZ_M_PER_RAD
