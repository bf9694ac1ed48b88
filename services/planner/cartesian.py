"""Straight lines of tool_frame in Cartesian space (approach and retreat), tracked by IK step by step."""

from __future__ import annotations

import numpy as np
from pomona.services.planner.goals import IkSolver, IkTarget


def straight_line(solver: IkSolver, q_from: np.ndarray, start: IkTarget, end: IkTarget,
                  step_m: float = 0.01, max_joint_step_rad: float = 0.15) -> np.ndarray | None:
    """Joint waypoints that move tool_frame on the segment start -> end with a fixed approach axis.

    Returns None where IK loses track or a joint jumps (a singularity or a limit on the way).
    """
    d = end.position_base_m - start.position_base_m
    n = max(2, int(np.ceil(np.linalg.norm(d) / step_m)) + 1)
    qs = [np.asarray(q_from, float)]
    problem = solver.problem(IkTarget(end.position_base_m, end.approach_base), 1, max_iter=20)
    for t in np.linspace(0.0, 1.0, n)[1:]:
        q = solver.solve_problem(problem.moved_to(start.position_base_m + t * d), qs[-1])
        if q is None or np.max(np.abs(q - qs[-1])) > max_joint_step_rad:
            return None
        qs.append(q)
    return np.array(qs)
