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
from pomona.common import robot as robot_lib
from pomona.common.ik_kernel import frame_positions, joint_placements
from pomona.services.planner.scene import PlanningScene

PROBE_FRAMES = ("tool_frame", "gripper_base_link", "upper_wrist_link", "lower_wrist_link")


@lru_cache(maxsize=1)
def _probe_chain() -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """(joint placements, nq, each probe frame's parent joint, its origin in that joint's frame)."""
    m = robot_lib.build_model()
    frames = [m.frames[m.getFrameId(f)] for f in PROBE_FRAMES]
    return (joint_placements(m), int(m.nq), np.array([f.parentJoint for f in frames], np.int64),
            np.array([f.placement.translation for f in frames], np.float64))


def probe_points_base_m(qs: np.ndarray) -> np.ndarray:
    """(n, len(PROBE_FRAMES), 3): the probe frames' origins in base_link over the configurations ``qs``
    (n, 6), by the compiled forward kinematics (``ik_kernel.frame_positions``)."""
    qs = np.ascontiguousarray(qs, np.float64)
    if qs.ndim != 2 or qs.shape[1] != 6:
        raise ValueError(f"probe_points_base_m: expected configurations of shape (n, 6), got {qs.shape}")
    M_joint, nq, frame_joint, frame_offset = _probe_chain()
    out = np.empty((len(qs), len(PROBE_FRAMES), 3))
    frame_positions(qs, M_joint, nq, frame_joint, frame_offset, out)
    return out


def leaf_cost(scene: PlanningScene, qs: np.ndarray) -> int:
    """Leaf voxels touched by the probe points over the configurations ``qs`` (n, 6)."""
    if scene.n_soft_voxels == 0 or len(qs) == 0:
        return 0
    return int(np.count_nonzero(scene.soft_occupied(probe_points_base_m(np.asarray(qs)))))


def leaf_costs(scene: PlanningScene, qs: np.ndarray) -> np.ndarray:
    """(n,) int: :func:`leaf_cost` of each configuration of ``qs`` (n, 6) alone, in one pass."""
    qs = np.asarray(qs, np.float64).reshape(-1, 6)
    if scene.n_soft_voxels == 0 or len(qs) == 0:
        return np.zeros(len(qs), dtype=np.int64)
    return np.count_nonzero(scene.soft_occupied(probe_points_base_m(qs)), axis=1).astype(np.int64)


def line_leaf_voxels(scene: PlanningScene, grasp_base_m: np.ndarray, approach: np.ndarray, backoff_m: float,
                     step_m: float = 0.01) -> int:
    """Leaf voxels on the straight tool path from the pre-grasp to the grasp (no IK needed)."""
    t = np.arange(0.0, backoff_m + 1e-9, step_m)
    pts = grasp_base_m - t[:, None] * approach / np.linalg.norm(approach)
    return int(np.count_nonzero(scene.soft_occupied(pts)))
