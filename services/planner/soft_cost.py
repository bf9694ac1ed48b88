"""Leaves as a soft obstacle: a cost, never a constraint (thesis section 7.1).

The cost of a joint path is the number of leaf voxels (at the scene's soft resolution) that sample
points of the gripper and the wrist pass through, summed over the given poses. The planner uses it to
order the approach axes (``line_leaf_voxels``: fewer leaves on the approach line first) and the
pre-grasp IK solutions (``PlannerConfig.leaf_weight_s``), and reports it per plan; it never refuses
a path.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pinocchio as pin
from pomona.common import robot as robot_lib
from pomona.services.planner.scene import PlanningScene

PROBE_FRAMES = ("tool_frame", "gripper_base_link", "upper_wrist_link", "lower_wrist_link")


@lru_cache(maxsize=1)
def _model() -> tuple[pin.Model, list[int]]:
    m = robot_lib.build_model()
    return m, [m.getFrameId(f) for f in PROBE_FRAMES]


def leaf_cost(scene: PlanningScene, qs: np.ndarray) -> int:
    """Leaf voxels touched by the probe points over the configurations ``qs`` (n, 6)."""
    if scene.n_soft_voxels == 0 or len(qs) == 0:
        return 0
    m, fids = _model()
    d = m.createData()
    pts: list[np.ndarray] = []
    for q in qs:
        pin.framesForwardKinematics(m, d, q)
        pts.extend(d.oMf[f].translation for f in fids)
    return int(np.count_nonzero(scene.soft_occupied(np.array(pts))))


def line_leaf_voxels(scene: PlanningScene, grasp_base_m: np.ndarray, approach: np.ndarray, backoff_m: float,
                     step_m: float = 0.01) -> int:
    """Leaf voxels on the straight tool path from the pre-grasp to the grasp (no IK needed)."""
    t = np.arange(0.0, backoff_m + 1e-9, step_m)
    pts = grasp_base_m - t[:, None] * approach / np.linalg.norm(approach)
    return int(np.count_nonzero(scene.soft_occupied(pts)))
