"""Execute a timed joint trajectory in the twin and judge it: every contact, hard or soft.

The trajectory is interpolated linearly between its samples and the arm is set there
kinematically, at sub-steps no coarser than ``max_step_rad`` on any joint (so the tool moves
at most about ``0.76 m * max_step_rad`` between checks, 1.5 mm at the default, finer than a
2 mm wire) and ``max_dt_s`` in time. Each contact between a robot link and an object is one
:class:`Contact`: the time it began, the link, the object's name and class, whether it is hard
(trunk, branch, pole, wire, ground, platform, box, the arm itself) or soft (leaf, petiole,
apple), and the deepest penetration while it lasted. Simulated time runs as fast as the CPU
allows (``time_factor`` 0) or paced to ``time_factor`` x real time.

:func:`execute` reports exactly what :func:`execute_reference` (the plain loop: full kinematics
and a collision pass at every sub-step) reports, at a fraction of the cost: it moves only the
robot between checks and leaves out the sub-steps where the robot provably cannot touch
anything (``tests/test_sim_judge_speed.py``; figures: ``pomona bench sim_judge``).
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
SAFETY_M = 1e-4  # execute(): skipped motion stays this much short of a bounded clearance
MAX_PROBE_BACKOFF = 16  # after failed probes, probe at most every this many sub-steps
MIN_SKIP = 4  # a probe that skips fewer sub-steps counts as failed for the back-off


@dataclass
class Judgement:
    success: bool
    message: str
    contacts: list[Contact]
    final_joints_rad: np.ndarray
    sim_duration_s: float
    n_steps: int = 0
    n_checks: int = 0  # sub-steps where the robot was placed and checked (n_steps in the reference)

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


def execute_reference(world: World, traj: JointTrajectory, *, time_factor: float = 0.0,
                      max_step_rad: float = MAX_STEP_RAD, max_dt_s: float = MAX_DT_S) -> Judgement:
    """:func:`execute` the plain way: full kinematics and a collision pass at every sub-step.

    Kept as the reference the fast path is tested against (``tests/test_sim_judge_speed.py``)
    and benchmarked against (``pomona bench sim_judge``)."""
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
    world.sim_time_s = sim_t0 + float(t[-1])
    return _judgement(world, traj, done, steps, steps)


def _judgement(world: World, traj: JointTrajectory, done: list[tuple[float, tuple[int, int], float]],
               steps: int, checks: int) -> Judgement:
    done.sort(key=lambda x: x[0])
    contacts = []
    for start, (rg, og), dist in done:
        link, name, cls, hard = _classify(world, rg, og)
        contacts.append(Contact(time_s=float(start), link=link, object_name=name, object_class=cls, hard=hard,
                                depth_m=float(max(0.0, -dist))))
    t_end = float(traj.times_s[-1])
    n_hard = sum(c.hard for c in contacts)
    msg = (f"executed {traj.label or 'trajectory'} ({t_end:.3f} s, {steps} steps): {len(contacts)} contacts, "
           f"{n_hard} hard")
    return Judgement(True, msg, contacts, world.q_rad, t_end, steps, checks)


def substeps(traj: JointTrajectory, max_step_rad: float = MAX_STEP_RAD,
             max_dt_s: float = MAX_DT_S) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and joints (N, 6) of every sub-step of ``traj`` after its first sample: the
    same floats :func:`execute_reference` visits (the same operations, vectorised)."""
    t = np.asarray(traj.times_s, float)
    P = np.asarray(traj.positions_rad, float)
    if len(t) < 2:
        return np.zeros(0), np.zeros((0, P.shape[1]))
    dq = P[1:] - P[:-1]
    dt = t[1:] - t[:-1]
    n = np.maximum(np.maximum(1, np.ceil(np.max(np.abs(dq), axis=1) / max_step_rad)),
                   np.ceil(dt / max_dt_s)).astype(np.int64)
    k = np.repeat(np.arange(len(n)), n)  # the segment of each sub-step
    s = np.arange(len(k)) - np.repeat(np.cumsum(n) - n, n) + 1  # 1..n within its segment
    a = s / n[k]
    return t[:-1][k] + a * dt[k], P[:-1][k] + a[:, None] * dq[k]


def execute(world: World, traj: JointTrajectory, *, time_factor: float = 0.0, max_step_rad: float = MAX_STEP_RAD,
            max_dt_s: float = MAX_DT_S, skip: bool = True) -> Judgement:
    """Run ``traj`` from the world's current joints; the world ends at its last sample.

    Reports what :func:`execute_reference` reports (the same sub-steps, contacts, start times
    and depths), faster: only the robot is moved between checks (:class:`~pomona.sim.world.ArmProbe`:
    bitwise the same robot poses), and where the robot is provably clear of the scene and of
    itself (:meth:`ArmProbe.scene_clearance_m`, :meth:`ArmProbe.self_clearance_m`), the following
    sub-steps whose joint motion cannot close that clearance (:meth:`ArmProbe.step_travel_m`)
    are contact-free and not checked. After a probe that finds no clearance (or skips fewer than
    ``MIN_SKIP`` sub-steps), the next comes 1, 2, 4 .. ``MAX_PROBE_BACKOFF`` sub-steps later (no
    probe while a contact lasts). With wind
    on the scene moves too, so every sub-step is checked the reference way. ``skip=False``
    checks every sub-step (still with the robot-only kinematics)."""
    if time_factor < 0:
        raise ValueError(f"time_factor must be >= 0, got {time_factor}")
    if world.scene.wind.enabled:
        return execute_reference(world, traj, time_factor=time_factor, max_step_rad=max_step_rad, max_dt_s=max_dt_s)
    why = check_trajectory(world, traj)
    if why:
        return Judgement(False, why, [], world.q_rad, 0.0)
    probe = world.arm_probe()
    probe.sync()
    probe.prepare_scene()
    tt, Q = substeps(traj, max_step_rad, max_dt_s)
    n = len(tt)
    # cum_*[i]: how much a robot-scene / each robot-robot distance can have shrunk from the start to sub-step i
    dq = np.diff(np.vstack([np.asarray(traj.positions_rad[0], float)[None], Q]), axis=0)
    step_scene, step_pairs = probe.step_travel_m(dq)
    cum_scene = np.cumsum(step_scene)
    cum_pairs = np.asfortranarray(np.cumsum(step_pairs, axis=0))  # (n, self pairs), columns contiguous
    cum_self = np.cumsum(step_pairs.max(axis=1)) if step_pairs.shape[1] else np.zeros(n)  # all pairs at once
    cap_m = probe.PROBE_RANGE_M
    ngeom = world.model.ngeom

    self_probe: list = []  # [sub-step, per-pair clearance] of the last self-clearance probe

    def self_clear_until(i0: int, own: np.ndarray) -> int:
        """The first sub-step from i0 on where the arm may touch itself, from its clearance at i0."""
        if own.min(initial=cap_m) <= SAFETY_M:
            return i0
        end = int(np.searchsorted(cum_self, cum_self[i0] + cap_m - SAFETY_M, side="left"))
        for k in np.flatnonzero(own < cap_m):
            c = cum_pairs[:, k]
            end = min(end, int(np.searchsorted(c, c[i0] + own[k] - SAFETY_M, side="left")))
        return end

    def clear_until(i: int) -> int:
        """The first sub-step from i on where the robot may touch anything (i if it may at i)."""
        scene_m = probe.scene_clearance_m(float(cum_scene[i]))
        if scene_m <= SAFETY_M:
            return i
        end = int(np.searchsorted(cum_scene, cum_scene[i] + scene_m - SAFETY_M, side="left"))
        end_self = self_clear_until(*self_probe) if self_probe else i
        if end_self < end and (not self_probe or self_probe[0] != i):  # the arm's own clearance binds: re-probe
            self_probe[:] = [i, probe.self_clearance_m()]
            end_self = self_clear_until(*self_probe)
        return max(i, min(end, end_self))

    active: dict[tuple[int, int], list] = {}  # (robot geom, other geom) -> [start time, min dist]
    done: list[tuple[float, tuple[int, int], float]] = []
    t0_wall = time.monotonic()
    sim_t0 = world.sim_time_s
    checks = 0
    backoff = 1
    next_probe = 0
    i = 0
    while i < n:
        probe.place(Q[i])
        checks += 1
        if skip and not active and i >= next_probe:
            end = clear_until(i)
            if end > i:  # no contact at sub-steps i .. end-1
                # a short skip hardly pays for its probe: probe less often until skips get long again
                backoff = 1 if end - i >= MIN_SKIP else min(2 * backoff, MAX_PROBE_BACKOFF)
                next_probe = end + backoff - 1
                i = end
                _pace(float(tt[i - 1]), time_factor, t0_wall)
                continue
            backoff = min(2 * backoff, MAX_PROBE_BACKOFF)
            next_probe = i + backoff
        rob, oth, dist = probe.raw_contacts()
        if not len(rob) and not active:  # nothing touching, nothing ending
            if time_factor > 0:
                _pace(float(tt[i]), time_factor, t0_wall)
            i += 1
            continue
        if len(rob) > 4:  # several contacts per geom pair: one row per pair (in first-seen order), its least dist
            _, first, inverse = np.unique(rob * ngeom + oth, return_index=True, return_inverse=True)
            least = np.full(len(first), np.inf)
            np.minimum.at(least, inverse, dist)
            order = np.argsort(first)
            rob, oth, dist = rob[first[order]], oth[first[order]], least[order]
        seen = set()
        for rg, og, dd in zip(rob.tolist(), oth.tolist(), dist.tolist(), strict=True):
            key = (rg, og)
            seen.add(key)
            if key in active:
                if dd < active[key][1]:
                    active[key][1] = dd
            else:
                active[key] = [float(tt[i]), dd]
        if len(seen) != len(active):
            for key in [k_ for k_ in active if k_ not in seen]:
                start, dmin = active.pop(key)
                done.append((start, key, dmin))
        _pace(float(tt[i]), time_factor, t0_wall)
        i += 1
    for key, (start, dmin) in active.items():
        done.append((start, key, dmin))
    if n:
        world.set_arm(Q[-1])  # full kinematics: sites, camera and a held apple follow
    world.sim_time_s = sim_t0 + float(traj.times_s[-1])
    return _judgement(world, traj, done, n, checks)


def _pace(t_s: float, time_factor: float, t0_wall: float) -> None:
    if time_factor > 0:
        lag = t_s * time_factor - (time.monotonic() - t0_wall)
        if lag > 0:
            time.sleep(lag)
