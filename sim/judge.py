"""Execute a timed joint trajectory in the twin and judge it: every contact, hard or soft.

The trajectory is interpolated linearly between its samples and the arm is set there
kinematically, at sub-steps no coarser than ``max_step_rad`` on any joint (so the tool moves
at most about ``0.76 m * max_step_rad`` between checks, 1.5 mm at the default, finer than a
2 mm wire) and ``max_dt_s`` in time. Each contact between a robot link and an object is one
:class:`Contact`: the time it began, the link, the object's name and class, whether it is hard
(trunk, branch, pole, wire, ground, platform, box, the arm itself) or soft (leaf, petiole,
apple), and the deepest penetration while it lasted. Simulated time runs as fast as the CPU
allows (``time_factor`` 0) or paced to ``time_factor`` x real time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pomona.common import robot_description as rd
from pomona.common.messages import ARM_JOINT_NAMES, Contact, JointTrajectory

from .world import START_TOL_RAD, World

MAX_STEP_RAD = 0.002
MAX_DT_S = 0.01


@dataclass
class Judgement:
    success: bool
    message: str
    contacts: list[Contact]
    final_joints_rad: np.ndarray
    sim_duration_s: float
    n_steps: int = 0

    @property
    def hard_contacts(self) -> list[Contact]:
        return [c for c in self.contacts if c.hard]


def check_trajectory(world: World, traj: JointTrajectory) -> str:
    """Why the twin refuses ``traj`` ("" if it accepts it)."""
    if list(traj.joint_names) != list(ARM_JOINT_NAMES):
        return f"joint_names must be {list(ARM_JOINT_NAMES)}, got {list(traj.joint_names)}"
    lo, hi = rd.lower_limits_rad() - 1e-6, rd.upper_limits_rad() + 1e-6
    bad = np.argwhere((traj.positions_rad < lo) | (traj.positions_rad > hi))
    if bad.size:
        i, j = bad[0]
        return (f"sample {i}: {ARM_JOINT_NAMES[j]} = {traj.positions_rad[i, j]:.4f} rad is outside "
                f"[{lo[j]:.3f}, {hi[j]:.3f}]")
    gap = float(np.max(np.abs(traj.positions_rad[0] - world.q_rad)))
    if gap > START_TOL_RAD:
        return f"the trajectory starts {gap:.4f} rad from the current joints (tolerance {START_TOL_RAD} rad)"
    return ""


def _classify(world: World, robot_geom: int, other_geom: int) -> tuple[str, str, str, bool]:
    g = world.built.geoms
    link = g.link[robot_geom]
    if g.kind[other_geom] == "robot":
        return link, g.link[other_geom], "self", True
    return link, g.name[other_geom], g.kind[other_geom], bool(g.hard[other_geom])


def execute(world: World, traj: JointTrajectory, *, time_factor: float = 0.0, max_step_rad: float = MAX_STEP_RAD,
            max_dt_s: float = MAX_DT_S) -> Judgement:
    """Run ``traj`` from the world's current joints; the world ends at its last sample."""
    if time_factor < 0:
        raise ValueError(f"time_factor must be >= 0, got {time_factor}")
    why = check_trajectory(world, traj)
    if why:
        return Judgement(False, why, [], world.q_rad, 0.0)
    t = traj.times_s
    P = traj.positions_rad
    active: dict[tuple[int, int], list] = {}  # (robot geom, other geom) -> [start time, min dist]
    done: list[tuple[float, tuple[int, int], float]] = []
    t0_wall = time.monotonic()
    sim_t0 = world.sim_time_s
    steps = 0
    for k in range(len(t) - 1):
        dq = P[k + 1] - P[k]
        dt = t[k + 1] - t[k]
        n = max(1, int(np.ceil(np.max(np.abs(dq)) / max_step_rad)), int(np.ceil(dt / max_dt_s)))
        for s in range(1, n + 1):
            a = s / n
            tt = t[k] + a * dt
            world.apply_wind(sim_t0 + tt)
            world.set_arm(P[k] + a * dq)
            steps += 1
            seen = set()
            for c in world.contacts():
                key = (c.robot_geom, c.other_geom)
                seen.add(key)
                if key in active:
                    active[key][1] = min(active[key][1], c.dist_m)
                else:
                    active[key] = [tt, c.dist_m]
            for key in [k_ for k_ in active if k_ not in seen]:
                start, dist = active.pop(key)
                done.append((start, key, dist))
            if time_factor > 0:
                lag = tt * time_factor - (time.monotonic() - t0_wall)
                if lag > 0:
                    time.sleep(lag)
    for key, (start, dist) in active.items():
        done.append((start, key, dist))
    done.sort(key=lambda x: x[0])
    contacts = []
    for start, (rg, og), dist in done:
        link, name, cls, hard = _classify(world, rg, og)
        contacts.append(Contact(time_s=float(start), link=link, object_name=name, object_class=cls, hard=hard,
                                depth_m=float(max(0.0, -dist))))
    world.sim_time_s = sim_t0 + float(t[-1])
    n_hard = sum(c.hard for c in contacts)
    msg = f"executed {traj.label or 'trajectory'} ({t[-1]:.3f} s, {steps} steps): {len(contacts)} contacts, {n_hard} hard"
    return Judgement(True, msg, contacts, world.q_rad, float(t[-1]), steps)
