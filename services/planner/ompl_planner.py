"""Joint-space planning with OMPL 2.0 (nanobind bindings): RRT-Connect by default, others by name.

Collision checks go through ``CollisionChecker``: states one by one, motions (edges) as one batched
call each, sampled by the checker's own Lipschitz bound (OMPL's default resolution is not used; it is
far too coarse for 2 mm wires). The raw path is shortened by greedy shortcutting between waypoints,
pulling waypoints taut and a few random shortcuts between points inside edges (OMPL's
``simplifySolution`` is not used: it cost more time for a similar result). Every edge added is
checked, the returned path is re-checked as a whole, and a shortened path that fails the re-check is
dropped for the raw one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou
from pomona.common import robot_description as rd
from pomona.services.planner.checker import CollisionChecker

PLANNERS = {
    "RRTConnect": og.RRTConnect, "RRT": og.RRT, "RRTstar": og.RRTstar, "PRM": og.PRM, "KPIECE1": og.KPIECE1,
    "BKPIECE1": og.BKPIECE1, "LBKPIECE1": og.LBKPIECE1, "BITstar": og.BITstar, "AORRTC": og.AORRTC,
    "InformedRRTstar": og.InformedRRTstar, "FMT": og.FMT,
}


class PlanningFailed(RuntimeError):  # noqa: N818
    def __init__(self, message: str, problem: object = None, timeout: bool = False) -> None:
        super().__init__(message)
        self.problem = problem
        self.timeout = timeout


@dataclass
class OmplResult:
    path: np.ndarray  # (n, 6) waypoints
    raw_path: np.ndarray
    simplified: bool
    simplify_rejected: bool
    solve_ms: float


class _EdgeValidator(ob.MotionValidator):
    def __init__(self, si: ob.SpaceInformation, checker: CollisionChecker) -> None:
        super().__init__(si)
        self.checker = checker

    def checkMotion(self, s1, s2, *rest):  # noqa: N802 (OMPL's name)
        return self.checker.edge_free(_to_np(s1), _to_np(s2))


def _to_np(state) -> np.ndarray:
    return np.array([state[i] for i in range(6)])


def _set(state, q: np.ndarray) -> None:
    for i in range(6):
        state[i] = float(q[i])


_LOG_SET = False
PARTIAL_SHORTCUT_TRIES = 8


def plan_joint_path(checker: CollisionChecker, q_start: np.ndarray, q_goal: np.ndarray, planner: str = "RRTConnect",
                    timeout_s: float = 1.0, simplify: bool = True, seed: int = 0, problem: object = None,
                    range_rad: float | None = None) -> OmplResult:
    """A collision-free joint path from ``q_start`` to ``q_goal`` by ``planner`` within ``timeout_s``,
    shortened when ``simplify``; ``range_rad``: the longest edge a tree extension adds (joint-space
    distance, for the planners that have one; None: OMPL's default, a fifth of the space's extent)."""
    global _LOG_SET
    if not _LOG_SET:  # OMPL's RNG can be seeded only before its first use in the process
        ou.setLogLevel(ou.LOG_ERROR)
        ou.RNG.setSeed(seed + 1)
        _LOG_SET = True
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; expected one of {sorted(PLANNERS)}")
    if range_rad is not None and not (np.isfinite(range_rad) and range_rad > 0):
        raise ValueError(f"range_rad: expected None or a positive joint-space distance (rad), got {range_rad!r}")
    space = ob.RealVectorStateSpace(6)
    bounds = ob.RealVectorBounds(6)
    for i in range(6):
        bounds.setLow(i, float(rd.lower_limits_rad()[i]))
        bounds.setHigh(i, float(rd.upper_limits_rad()[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    si = ss.getSpaceInformation()
    ss.setStateValidityChecker(lambda s: not checker.in_collision(_to_np(s)))
    mv = _EdgeValidator(si, checker)
    si.setMotionValidator(mv)
    start, goal = space.allocState(), space.allocState()
    _set(start, q_start)
    _set(goal, q_goal)
    ss.setStartAndGoalStates(start, goal)
    algo = PLANNERS[planner](si)
    if range_rad is not None and hasattr(algo, "setRange"):
        algo.setRange(float(range_rad))
    ss.setPlanner(algo)
    t0 = time.perf_counter()
    status = ss.solve(timeout_s)
    solve_ms = (time.perf_counter() - t0) * 1e3
    if not ss.haveExactSolutionPath():
        raise PlanningFailed(f"{planner} found no path in {timeout_s:.3f} s ({status})", problem, timeout=True)
    p = ss.getSolutionPath()
    raw = np.array([_to_np(p.getState(k)) for k in range(p.getStateCount())])
    if not checker.path_free(raw):
        raise PlanningFailed(f"{planner} returned a path that fails the re-check", problem)
    if not simplify:
        return OmplResult(raw, raw, False, False, solve_ms)
    # our own shortening instead of OMPL's simplifySolution: on the 31 harvest queries of seeds 1000-1014
    # that needed OMPL, simplifySolution + these took a median 1087 ms for a mean 19.58 s of motion, these
    # alone 743 ms for 19.71 s (docs/BENCHMARKS.md, Planner)
    simp = partial_shortcut(checker, pull_taut(checker, shortcut(checker, raw)), np.random.default_rng(seed),
                            PARTIAL_SHORTCUT_TRIES)
    simp = pull_taut(checker, shortcut(checker, simp))  # the corners the random shortcuts made
    if checker.path_free(simp):
        return OmplResult(simp, raw, True, False, solve_ms)
    return OmplResult(raw, raw, False, True, solve_ms)


def shortcut(checker: CollisionChecker, path: np.ndarray) -> np.ndarray:
    """Greedy: from each kept waypoint jump to the farthest later waypoint with a free edge."""
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not checker.edge_free(path[i], path[j]):
            j -= 1
        out.append(path[j])
        i = j
    return np.array(out)


def pull_taut(checker: CollisionChecker, path: np.ndarray, rounds: int = 3,
              fractions: tuple[float, ...] = (1.0, 0.5, 0.25)) -> np.ndarray:
    """Pull each interior waypoint towards the midpoint of its neighbours while both edges stay free:
    a cheap local shortening of the corners that shortcutting leaves."""
    path = np.array(path, float)
    for _ in range(rounds):
        moved = False
        for i in range(1, len(path) - 1):
            mid = 0.5 * (path[i - 1] + path[i + 1])
            for f in fractions:
                cand = path[i] + f * (mid - path[i])
                if np.max(np.abs(cand - path[i])) < 1e-3:
                    break
                if checker.path_free(np.stack([path[i - 1], cand, path[i + 1]])):
                    path[i] = cand
                    moved = True
                    break
        if not moved:
            break
    return shortcut(checker, path)


def partial_shortcut(checker: CollisionChecker, path: np.ndarray, rng: np.random.Generator, tries: int) -> np.ndarray:
    """Random shortcuts between points inside edges (not only waypoints): pick two path parameters,
    join their points by a straight edge when it is free and shorter in joint space."""
    path = np.array(path, float)
    for _ in range(tries):
        if len(path) < 3:
            break
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        u0, u1 = np.sort(rng.uniform(0.0, cum[-1], 2))
        i0, i1 = np.searchsorted(cum, u0, "right") - 1, np.searchsorted(cum, u1, "right") - 1
        if i0 == i1:
            continue
        a = path[i0] + (u0 - cum[i0]) / max(seg[i0], 1e-12) * (path[i0 + 1] - path[i0])
        b = path[i1] + (u1 - cum[i1]) / max(seg[i1], 1e-12) * (path[i1 + 1] - path[i1])
        if np.linalg.norm(b - a) >= u1 - u0 - 1e-9 or not checker.edge_free(a, b):
            continue
        path = np.concatenate([path[: i0 + 1], a[None], b[None], path[i1 + 1:]])
    return path
