"""Limit-respecting test trajectories (a cosine blend between two joint vectors)."""

from __future__ import annotations

import math

import numpy as np
from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory


def cosine_trajectory(q0, q1, n: int = 50, duration_s: float | None = None, label: str = "test",
                      slack: float = 0.9) -> JointTrajectory:
    """q(t) = q0 + (q1 - q0) (1 - cos(pi t / T)) / 2, with T the smallest duration within ``slack``
    of the Gen3 Lite velocity and acceleration limits (or ``duration_s``)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = np.abs(q1 - q0)
    vmax, amax = rd.velocity_limits_rad_s() * slack, rd.acceleration_limits_rad_s2() * slack
    t_v = (d * math.pi / (2 * vmax)).max()
    t_a = np.sqrt(d * math.pi**2 / (2 * amax)).max()
    T = duration_s if duration_s is not None else max(t_v, t_a, 0.05)
    t = np.linspace(0.0, T, n)
    s = (1 - np.cos(math.pi * t / T)) / 2
    ds = math.pi / (2 * T) * np.sin(math.pi * t / T)
    dds = (math.pi / T) ** 2 / 2 * np.cos(math.pi * t / T)
    dq = q1 - q0
    return JointTrajectory(label=label, joint_names=list(rd.ARM_JOINT_NAMES), times_s=t,
                           positions_rad=q0 + s[:, None] * dq, velocities_rad_s=ds[:, None] * dq,
                           accelerations_rad_s2=dds[:, None] * dq)
