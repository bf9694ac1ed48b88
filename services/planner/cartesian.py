"""Straight lines of tool_frame in Cartesian space (approach and retreat), tracked by IK step by step."""

from __future__ import annotations

import itertools

import numpy as np
from pomona.services.planner.goals import IkSolver, IkTarget


def straight_line(solver: IkSolver, q_from: np.ndarray, start: IkTarget, end: IkTarget,
                  step_m: float = 0.01, max_joint_step_rad: float = 0.15,
                  max_halvings: int = 0) -> np.ndarray | None:
    """Joint waypoints that move tool_frame on the segment start -> end with a fixed approach axis.

    Waypoints are ``step_m`` apart. Where a step moves a joint by more than ``max_joint_step_rad``
    (near the edge of the workspace the joint rates grow), that step is tracked again in halves, at
    most ``max_halvings`` times (the planner's tight pass asks for 3: 1.25 mm steps; the default, 0,
    refuses the step), and its intermediate waypoints are kept.
    Returns None where IK loses track, or a joint still jumps at the finest step (a flip to another
    IK branch, a singularity, or a limit on the way).
    """
    d = end.position_base_m - start.position_base_m
    n = max(2, int(np.ceil(np.linalg.norm(d) / step_m)) + 1)
    qs = [np.asarray(q_from, float)]
    problem = solver.problem(IkTarget(end.position_base_m, end.approach_base), 1, max_iter=20)

    def track(t0: float, t1: float, depth: int) -> bool:
        """Append the waypoints from t0 (the last one in ``qs``) to t1; False if tracking fails."""
        q = solver.solve_problem(problem.moved_to(start.position_base_m + t1 * d), qs[-1])
        if q is not None and np.max(np.abs(q - qs[-1])) <= max_joint_step_rad:
            qs.append(q)
            return True
        if depth >= max_halvings:
            return False
        mid = 0.5 * (t0 + t1)
        return track(t0, mid, depth + 1) and track(mid, t1, depth + 1)

    ts = np.linspace(0.0, 1.0, n)
    for t0, t1 in itertools.pairwise(ts.tolist()):
        if not track(t0, t1, 0):
            return None
    return np.array(qs)
