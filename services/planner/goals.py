"""Goals from an apple pose: IK for tool_frame at the grasp and at a pre-grasp backed off along the
approach axis (tool z). The rotation about the approach axis is left free (a 5-D task), several
seeds are tried, and every solution respects the joint limits.

The solver is ``common/ik.py`` (Levenberg-Marquardt damped least squares, approach mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pomona.common import frames
from pomona.common import ik as ik_lib
from pomona.common import robot as robot_lib
from pomona.common import robot_description as rd
from pomona.services.planner import timing

LOWER = rd.lower_limits_rad()
UPPER = rd.upper_limits_rad()


@dataclass(frozen=True)
class IkTarget:
    """tool_frame position and approach axis (tool z), in base_link."""

    position_base_m: np.ndarray
    approach_base: np.ndarray  # unit vector


class IkSolver:
    """Thin adapter over ``common/ik.py`` (approach mode: tool_frame position and z axis, roll free).

    Not thread-safe (one pinocchio Data)."""

    def __init__(self, tol_m: float = 5e-4, tol_rad: float = 5e-3, max_iter: int = 60) -> None:
        self.solver = ik_lib.IkSolver(robot_lib.Gen3Lite())
        self.tol_m, self.tol_rad, self.max_iter = tol_m, tol_rad, max_iter

    def problem(self, target: IkTarget, max_seeds: int = 1, max_iter: int | None = None) -> ik_lib.IkProblem:
        return ik_lib.IkProblem.from_position_and_axis(
            target.position_base_m, target.approach_base, position_tol_m=self.tol_m, rotation_tol_rad=self.tol_rad,
            max_iterations=max_iter or self.max_iter, max_seeds=max_seeds)

    def solve(self, target: IkTarget, seed: np.ndarray, max_iter: int | None = None) -> np.ndarray | None:
        """From one seed only; None if it does not converge."""
        return self.solve_problem(self.problem(target, 1, max_iter), seed)

    def solve_problem(self, problem: ik_lib.IkProblem, seed: np.ndarray) -> np.ndarray | None:
        """A built problem (see ``problem``) from one seed only; None if it does not converge."""
        r = self.solver.solve(problem, [np.asarray(seed, float)], rng=None)
        return r.q if r.success else None


SHOULDER_BASE_M = np.array([0.0, -0.03, 0.24325])  # joint_2 at q = 0 (joint_1 turns it about z)


def out_of_reach(target: IkTarget, margin_m: float = 0.02) -> bool:
    """True when tool_frame cannot get there at all (farther than the reach from the shoulder axis)."""
    p = target.position_base_m
    horizontal = max(0.0, float(np.hypot(p[0], p[1])) - 0.03)
    return float(np.hypot(horizontal, p[2] - SHOULDER_BASE_M[2])) > rd.REACH_M + margin_m


def pregrasp_target(grasp: IkTarget, backoff_m: float) -> IkTarget:
    return IkTarget(grasp.position_base_m - backoff_m * grasp.approach_base, grasp.approach_base)


def solve_many(solver: IkSolver, target: IkTarget, seeds: list[np.ndarray], dedupe_rad: float = 0.05,
               max_solutions: int = 8) -> list[np.ndarray]:
    """Distinct IK solutions from the given seeds (one pass, in order)."""
    rs = solver.solver.solve_all(solver.problem(target, max_seeds=len(seeds)), seeds, rng=None,
                                 max_solutions=max_solutions, min_separation_rad=dedupe_rad)
    return [r.q for r in rs]


def _level_side(target: IkTarget) -> tuple[np.ndarray, np.ndarray] | None:
    """The unit approach axis z and the level direction h = world z x z (both in base_link) along
    which tool x lies when the fingers close horizontally; None for a vertical approach."""
    z = target.approach_base / np.linalg.norm(target.approach_base)
    h = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(h) < 1e-3:
        return None
    return z, h / np.linalg.norm(h)


def solve_horizontal_closing(solver: IkSolver, target: IkTarget, seeds: list[np.ndarray],
                             max_solutions: int = 4) -> list[np.ndarray]:
    """IK with the fingers closing horizontally (tool x level, both signs): the gripper's narrow side
    then faces the twig the apple hangs from. Empty for a vertical approach.

    Full-pose IK from every seed, for each sign. The planner uses :func:`level_rolls` instead, which
    gets the same poses from approach-mode solutions without iterating; this stays as its reference."""
    zh = _level_side(target)
    if zh is None:
        return []
    z, h = zh
    out: list[np.ndarray] = []
    for x_hint in (h, -h):
        T = frames.make_transform(frames.frame_from_z_axis(z, x_hint), target.position_base_m)
        prob = ik_lib.IkProblem(T, mode="pose", position_tol_m=solver.tol_m, rotation_tol_rad=solver.tol_rad,
                                max_iterations=solver.max_iter, max_seeds=len(seeds))
        for r in solver.solver.solve_all(prob, seeds, rng=None, max_solutions=max_solutions // 2,
                                         min_separation_rad=0.05):
            out.append(r.q)
    return out


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, with the same products and differences (so the same bits), without
    its general-shape overhead (about 20 us a call, in a loop over every IK solution)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def level_rolls(solver: IkSolver, target: IkTarget, sols: list[np.ndarray], q_from: np.ndarray,
                speed_scale: float, max_per_side: int = 2) -> list[np.ndarray]:
    """The fingers closing horizontally (tool x level, both signs, as :func:`solve_horizontal_closing`),
    made from approach-mode solutions ``sols`` by turning joint_6 alone.

    joint_6 turns about tool_frame's z axis, and tool_frame lies on that axis (``robot_description``:
    tool_frame is 0.13 m along end_effector_link's z), so turning it keeps the tool's position and
    approach axis and rolls tool x about z. Every pose with the approach axis and a level x is therefore
    one of these, for some approach-mode branch. Each solution gives the joint_6 values within the limit
    that put tool x on +h and on -h (h = world z x approach, in base_link); per side, the ``max_per_side``
    distinct ones fastest to reach from ``q_from`` (``timing.edge_duration_s``) are kept, +h first.
    Empty for a vertical approach."""
    zh = _level_side(target)
    if zh is None:
        return []
    z, h = zh
    robot = solver.solver.robot
    xs = [robot.fk(q)[:3, 0] for q in sols]  # tool x of each solution (both sides use it)
    out: list[np.ndarray] = []
    for side in (h, -h):
        cands: list[np.ndarray] = []
        for q, x in zip(sols, xs, strict=True):
            turn = float(np.arctan2(cross3(x, side) @ z, x @ side))
            for q6 in (q[5] + turn, q[5] + turn - 2 * np.pi, q[5] + turn + 2 * np.pi):
                if LOWER[5] <= q6 <= UPPER[5]:
                    qq = q.copy()
                    qq[5] = q6
                    if all(np.abs(qq - o).max() > 0.05 for o in cands):
                        cands.append(qq)
        if cands:
            order = np.argsort(timing.edge_durations_s(q_from, np.stack(cands), speed_scale), kind="stable")
            out += [cands[i] for i in order[:max_per_side]]
    return out


def roll_variants(sols: list[np.ndarray], n_rolls: int) -> list[np.ndarray]:
    """More rolls of the approach-mode solutions ``sols``: for each distinct arm branch (joints 1-5 more than
    0.05 rad apart), joint_6 turned by multiples of 2 pi / ``n_rolls`` within its limit (the same tool
    position and approach axis, see :func:`level_rolls`), leaving out those within 0.05 rad of one in
    ``sols`` or already kept. The planner's tight pass tries them when every level and free roll collides:
    a finger that meets a twig at one roll may pass it at another."""
    if not (isinstance(n_rolls, int) and 2 <= n_rolls <= 64):
        raise ValueError(f"n_rolls: expected an int in [2, 64], got {n_rolls!r}")
    if not sols:
        return []
    S = np.stack(sols)
    arm = S[:, :5]
    branches: list[int] = []
    for i in range(len(S)):
        if not branches or np.abs(arm[branches] - arm[i]).max(axis=1).min() > 0.05:
            branches.append(i)
    kept: list[np.ndarray] = []
    step = 2.0 * np.pi / n_rolls
    for i in branches:
        b = S[i]
        # only solutions within 0.05 rad of this branch's joints 1-5 can be within 0.05 rad of a variant
        # (the other branches' variants are more than 0.05 apart there, and one branch's own differ by a step)
        near_q6 = S[np.abs(arm - b[:5]).max(axis=1) <= 0.05, 5]
        for k in range(1, n_rolls):
            for q6 in (b[5] + k * step, b[5] + k * step - 2 * np.pi):
                if LOWER[5] <= q6 <= UPPER[5] and np.abs(near_q6 - q6).min() > 0.05:
                    qq = b.copy()
                    qq[5] = q6
                    kept.append(qq)
    return kept


def approach_axes(axis: np.ndarray, cone_deg: float, steps: int = 2) -> list[np.ndarray]:
    """``axis`` first, then axes tilted from it by up to ``cone_deg`` (up/down, left/right, diagonals),
    nearest first."""
    a = axis / np.linalg.norm(axis)
    side = np.cross(a, [0.0, 0.0, 1.0])
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.cross(side, a)
    out = [a]
    for k in range(1, steps + 1):
        ang = np.radians(cone_deg) * k / steps
        for dx, dy in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
            d = np.array([dx, dy], float)
            d /= np.linalg.norm(d)
            v = np.cos(ang) * a + np.sin(ang) * (d[0] * side + d[1] * up)
            out.append(v / np.linalg.norm(v))
    return out


_SEED_LOWER, _SEED_UPPER = LOWER * 0.9, UPPER * 0.9


def default_seeds(start: np.ndarray, rng: np.random.Generator, n_random: int) -> list[np.ndarray]:
    seeds = [np.asarray(start, float), np.array(rd.NAMED_POSES["home"])]
    # one draw of (n_random, 6): the same numbers as n_random draws of 6, in the same order
    seeds += list(rng.uniform(_SEED_LOWER, _SEED_UPPER, size=(n_random, 6))) if n_random > 0 else []
    return seeds
