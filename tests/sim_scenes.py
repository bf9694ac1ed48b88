"""Shared helpers of the twin's judge tests: the small hand-written row, emptied scenes, a straight
joint-space trajectory, and a joint_1 swing with the tool positions along it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from pomona.common.messages import ARM_JOINT_NAMES, JointTrajectory
from pomona.sim.scene import Scene
from pomona.sim.world import World

SIMPLE = Path(__file__).parent / "data" / "sim_simple_row.json"


def traj(qs, duration_s: float = 1.0, label: str = "test") -> JointTrajectory:
    q = np.asarray(qs, float)
    return JointTrajectory(label, list(ARM_JOINT_NAMES), np.linspace(0.0, duration_s, len(q)), q, np.zeros_like(q),
                           np.zeros_like(q))


def empty(scene: Scene, **objects) -> Scene:
    """``scene`` without poles, wires, branches, leaves and apples, then with ``objects``."""
    base = {"poles": [], "wires": [], "branches": [], "leaves": [], "apples": []}
    return dataclasses.replace(scene, **{**base, **objects})


def joint1_sweep(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 1 rad joint_1 swing from the start pose of the emptied ``scene``: start, end, and the tool
    positions at 11 evenly spaced points along it (world, m)."""
    w = World(empty(scene))
    q0 = w.q_rad
    q1 = q0 + np.array([1.0, 0, 0, 0, 0, 0])
    tool = []
    for a in np.linspace(0, 1, 11):
        w.set_arm(q0 + a * (q1 - q0))
        tool.append(w.world_from_tool()[:3, 3].copy())
    return q0, q1, np.array(tool)
