"""Straight lines of tool_frame in Cartesian space (approach and retreat), tracked by IK step by step."""

from __future__ import annotations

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
    IK branch, a singularity, or a limit on the way). The whole line is tracked in one compiled call
    (``common.ik.IkSolver.track_line``).
    """
    d = end.position_base_m - start.position_base_m
    n = max(2, int(np.ceil(np.linalg.norm(d) / step_m)) + 1)
    problem = solver.problem(IkTarget(end.position_base_m, end.approach_base), 1, max_iter=20)
    return solver.solver.track_line(problem, np.asarray(q_from, float), start.position_base_m, end.position_base_m,
                                    n, max_joint_step_rad, max_halvings)
