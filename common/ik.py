"""Inverse kinematics for the Gen3 Lite: damped least squares with Levenberg-Marquardt damping,
joint limits enforced by projection (joints pinned at a limit drop out of the step), several
seeds (the caller's first, then seeded random ones).

Two modes, chosen in the :class:`IkProblem`:

* ``"pose"``: position and full orientation of ``frame``;
* ``"approach"``: position and the frame's z axis only (the approach axis); the rotation about
  z is free, which suits apples (any roll about the approach axis grasps a sphere).

Errors, in ``base_link`` axes: position ``p_target - p`` (m) and the rotation vector taking the
current orientation to the target (``log3(R_target R^T)``, rad) in ``"pose"`` mode, or the
rotation vector of the smallest rotation taking the current z axis onto the target's in
``"approach"`` mode (its two components normal to z). The Jacobian is :meth:`Gen3Lite.jacobian`'s
(LOCAL_WORLD_ALIGNED). Each seed's run goes through :mod:`common.ik_kernel` (numba, compiled on first
use; :func:`warm_up` does it ahead) by default; the same loop written with pinocchio calls from Python
(``IkSolver(backend="python")``) is its reference, and the tests hold the two to each other.

Build the problem (:class:`IkProblem`), then solve it (:meth:`IkSolver.solve`, optionally with an
``accept`` filter such as a collision check, :meth:`IkSolver.solve_all` for distinct branches, or
:func:`solve_ik`); a failed :class:`IkResult` carries the problem, the best q found and the reason
(:meth:`IkResult.raise_if_failed` raises :class:`IkFailedError` with both).

Measured with ``pomona bench ik`` (docs/BENCHMARKS.md, IK section), both backends side by side.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import types
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv as _dposv

from . import frames
from . import robot_description as rd
from .robot import TOOL_FRAME, Gen3Lite, RobotError

__all__ = ["IkBackend", "IkError", "IkFailedError", "IkProblem", "IkResult", "IkSolver", "solve_ik", "warm_up"]

IkMode = Literal["pose", "approach"]

# A quick out-of-reach verdict for tool_frame targets: joint_2's origin lies on a 0.03 m circle about
# the base z axis at the shoulder height, and tool_frame is never further from it than the sum of the
# link offsets after it (triangle inequality; 0.769 m, vs 0.7624 m stretched).
_SHOULDER_CENTRE_M = np.array([0.0, 0.0, rd.ARM_JOINTS[0].xyz[2] + rd.ARM_JOINTS[1].xyz[2]])
_TOOL_REACH_BOUND_M = (float(np.hypot(*rd.ARM_JOINTS[1].xyz[:2]))
                       + sum(float(np.linalg.norm(j.xyz)) for j in rd.ARM_JOINTS[2:])
                       + sum(float(np.linalg.norm(f.xyz)) for f in rd.FIXED_FRAMES if f.name in ("dummy_link", TOOL_FRAME)))


class IkError(ValueError):
    """A malformed IK problem or seed."""


@dataclass(frozen=True)
class IkProblem:
    """What to solve: ``frame`` (default tool_frame) at ``T_base_target`` (4x4, in base_link).

    Tolerances: a solution has position error <= ``position_tol_m`` and rotation error (full
    rotation, or the z axis's angle in ``"approach"`` mode) <= ``rotation_tol_rad``. Joints stay
    within the limits shrunk by ``limit_margin_rad``. Each seed gets at most ``max_iterations``
    iterations and at most ``max_seeds`` seeds are tried (given seeds first, then random ones).
    """

    T_base_target: np.ndarray
    mode: IkMode = "pose"
    frame: str = TOOL_FRAME
    position_tol_m: float = 1e-5
    rotation_tol_rad: float = 1e-4
    limit_margin_rad: float = 0.0
    max_iterations: int = 60
    max_seeds: int = 40

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_base_target", frames.as_transform(self.T_base_target, "T_base_target"))
        self._check_settings()

    def _check_settings(self) -> None:
        if self.mode not in ("pose", "approach"):
            raise IkError(f"mode: expected 'pose' or 'approach', got {self.mode!r}")
        for name in ("position_tol_m", "rotation_tol_rad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise IkError(f"{name}: expected a positive finite number, got {v!r}")
        if not (math.isfinite(self.limit_margin_rad) and 0.0 <= self.limit_margin_rad < 1.0):
            raise IkError(f"limit_margin_rad: expected 0 <= margin < 1 rad, got {self.limit_margin_rad!r}")
        for name in ("max_iterations", "max_seeds"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise IkError(f"{name}: expected an int >= 1, got {v!r}")

    @classmethod
    def _of_rigid_transform(cls, T_base_target: np.ndarray, **settings: object) -> IkProblem:
        """A problem whose ``T_base_target`` is a 4x4 float64 rigid transform by construction (a rotation
        from :func:`frames.frame_from_z_axis` and a checked position): the settings are checked as usual,
        the transform is not checked a second time (the planner builds tens of problems per request)."""
        out = cls.__new__(cls)
        values = {f.name: f.default for f in _SETTING_FIELDS}
        unknown = sorted(set(settings) - set(values))
        if unknown:
            raise TypeError(f"IkProblem: unexpected arguments {unknown}; expected some of {sorted(values)}")
        values.update(settings)
        object.__setattr__(out, "T_base_target", T_base_target)
        for name, v in values.items():
            object.__setattr__(out, name, v)
        out._check_settings()
        return out

    def moved_to(self, position_m: object) -> IkProblem:
        """The same problem with the target moved to ``position_m`` (base_link), orientation kept: for
        tracking a line, without re-validating the rotation (only the new position is checked)."""
        T = self.T_base_target.copy()
        T[:3, 3] = frames.as_vector3(position_m, "position_m")
        out = copy.copy(self)
        object.__setattr__(out, "T_base_target", T)
        return out

    @classmethod
    def from_world(cls, T_world_target: object, T_world_base: object, **kwargs: object) -> IkProblem:
        """The same problem for a target given in world: T_base_target = inv(T_world_base) @ T_world_target."""
        T = frames.invert(frames.as_transform(T_world_base, "T_world_base")) @ frames.as_transform(
            T_world_target, "T_world_target")
        return cls(T_base_target=T, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def from_position_and_axis(cls, position_m: object, approach_axis: object, **kwargs: object) -> IkProblem:
        """An ``"approach"`` problem: ``frame`` at ``position_m`` with its z along ``approach_axis`` (base_link)."""
        T = np.eye(4)
        T[:3, :3] = frames.frame_from_z_axis(approach_axis)
        T[:3, 3] = frames.as_vector3(position_m, "position_m")
        if "mode" in kwargs:
            raise TypeError("from_position_and_axis: mode is always 'approach'")
        return cls._of_rigid_transform(T, mode="approach", **kwargs)


_SETTING_FIELDS = tuple(f for f in dataclasses.fields(IkProblem) if f.name != "T_base_target")


@dataclass(frozen=True)
class IkResult:
    """The outcome. ``q`` is the solution, or on failure the best configuration found.
    ``reason``: ``""`` on success, ``"out_of_reach"`` (the target lies beyond the arm's reach,
    no iteration run), ``"not_converged"`` (no seed met the tolerances) or ``"rejected"``
    (solutions converged but ``accept`` refused every one)."""

    success: bool
    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    seeds_tried: int
    problem: IkProblem
    reason: str = ""
    seed_index: int = -1
    """Which seed converged (index into the given seeds, then the random ones); -1 on failure."""

    def raise_if_failed(self) -> IkResult:
        if not self.success:
            raise IkFailedError(self)
        return self


class IkFailedError(RuntimeError):
    """Raised by :meth:`IkResult.raise_if_failed`; carries ``result`` and ``problem``."""

    def __init__(self, result: IkResult) -> None:
        self.result = result
        self.problem = result.problem
        p = result.problem
        super().__init__(
            f"IK failed ({result.reason}) for {p.frame} at {np.round(p.T_base_target[:3, 3], 4).tolist()} "
            f"(mode {p.mode}): best error {result.position_error_m:.3g} m / {result.rotation_error_rad:.3g} rad "
            f"after {result.seeds_tried} seeds, {result.iterations} iterations")


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b for a small symmetric positive definite A (LAPACK's Cholesky solve, a quarter
    of ``np.linalg.solve``'s overhead on 6x6; that LU solve if A is not positive definite)."""
    _, x, info = _dposv(A, b)
    return x if info == 0 else np.linalg.solve(A, b)


@dataclass
class _Eval:
    q: np.ndarray
    err: np.ndarray
    J: np.ndarray
    pos_err: float
    rot_err: float
    cost: float = field(init=False)

    def __post_init__(self) -> None:
        self.cost = float(self.err @ self.err)


def _kernel() -> types.ModuleType:
    """The compiled loop's module, imported on first use (numba takes about 0.6 s to import)."""
    from . import ik_kernel

    return ik_kernel


def warm_up() -> float:
    """Import numba and compile (or load from its disk cache) the compiled loop now, so that the first
    real solve does not pay for it (about 1-3 s once per process); returns the seconds it took. For
    services to call at start-up."""
    import time

    t0 = time.perf_counter()
    robot = Gen3Lite()
    solver, home = IkSolver(robot), robot.named_pose("home")
    problem = IkProblem(robot.fk(home), mode="approach", max_seeds=1)
    solver.solve(problem, seeds=[home])
    p = problem.T_base_target[:3, 3]
    solver.track_line(problem, home, p, p + 0.001, 2, 0.15)
    solver.solve_all(problem, seeds=[home, home])
    return time.perf_counter() - t0


class _Outcome(NamedTuple):
    """The end of one seed's run."""

    q: np.ndarray
    pos_err: float
    rot_err: float
    cost: float


IkBackend = Literal["compiled", "python"]


class IkSolver:
    """Reusable solver bound to one :class:`Gen3Lite` (not thread-safe: one per thread).

    ``initial_damping``: the LM damping to start each seed with (adapted: x0.3 on an accepted
    step, x10 on a rejected one; a seed ends when it exceeds 1e4). ``max_step_rad``: the largest
    joint change per iteration. A seed is abandoned early when a joint sits at a limit and the
    squared error has not dropped below ``stall_ratio`` times its value ``stall_window``
    iterations ago (0 disables): most failing seeds end that way.

    ``backend``: ``"compiled"`` runs each seed in :func:`ik_kernel.lm_run` (numba; the same steps,
    about 3 us per iteration), ``"python"`` in :meth:`_solve_python` (pinocchio calls from Python,
    about 80 us per iteration): the reference the compiled loop is tested against.
    """

    def __init__(self, robot: Gen3Lite | None = None, *, initial_damping: float = 1e-3,
                 max_step_rad: float = 0.6, stall_window: int = 6, stall_ratio: float = 0.8,
                 backend: IkBackend = "compiled") -> None:
        if backend not in ("compiled", "python"):
            raise IkError(f"backend: expected 'compiled' or 'python', got {backend!r}")
        self.robot = robot if robot is not None else Gen3Lite()
        self.initial_damping = initial_damping
        self.max_step_rad = max_step_rad
        self.stall_window = stall_window
        self.stall_ratio = stall_ratio
        self.backend: IkBackend = backend
        self._chains: dict[int, tuple[np.ndarray, int, np.ndarray]] = {}

    # ---------------------------------------------------------------- error and Jacobian
    def _evaluate(self, q: np.ndarray, problem: IkProblem, fid: int) -> _Eval:
        model, data = self.robot.model, self.robot.data
        pin.computeJointJacobians(model, data, q)  # forward kinematics + joint Jacobians
        M = pin.updateFramePlacement(model, data, fid)
        J6 = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        R, p = M.rotation, M.translation
        Tt = problem.T_base_target
        e_p = Tt[:3, 3] - p
        if problem.mode == "pose":
            e_r = pin.log3(Tt[:3, :3] @ R.T)
            err = np.concatenate((e_p, e_r))
            J = J6
            rot_err = math.sqrt(float(e_r @ e_r))
        else:  # in Python floats: these 3-vectors cost more as numpy arrays than their arithmetic
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
            zt0, zt1, zt2 = Tt[:3, 2].tolist()
            c0, c1, c2 = r12 * zt2 - r22 * zt1, r22 * zt0 - r02 * zt2, r02 * zt1 - r12 * zt0  # z x z_target
            s = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
            angle = math.atan2(s, r02 * zt0 + r12 * zt1 + r22 * zt2)
            if s > 1e-12:
                k = angle / s
                w0, w1, w2 = c0 * k, c1 * k, c2 * k
            elif angle > 1.0:  # anti-parallel: turn about the current x axis
                w0, w1, w2 = r00 * angle, r10 * angle, r20 * angle
            else:
                w0 = w1 = w2 = 0.0
            # the rotation's components normal to the current z axis (along its x and y)
            err = np.array((e_p[0], e_p[1], e_p[2], r00 * w0 + r10 * w1 + r20 * w2, r01 * w0 + r11 * w1 + r21 * w2))
            J = np.empty((5, 6))
            J[:3] = J6[:3]
            J[3:] = R[:, :2].T @ J6[3:]
            rot_err = angle
        return _Eval(q, err, J, math.sqrt(float(e_p @ e_p)), rot_err)

    def _converged(self, ev: _Eval | _Outcome, problem: IkProblem) -> bool:
        return ev.pos_err <= problem.position_tol_m and ev.rot_err <= problem.rotation_tol_rad

    def _chain(self, fid: int) -> tuple[np.ndarray, int, np.ndarray]:
        """The compiled loop's chain for frame ``fid`` (:func:`ik_kernel.chain_for_frame`), built once."""
        chain = self._chains.get(fid)
        if chain is None:
            chain = self._chains[fid] = _kernel().chain_for_frame(self.robot.model, fid)
        return chain

    def _solve_from(self, q0: np.ndarray, problem: IkProblem, fid: int, lo: np.ndarray, hi: np.ndarray
                    ) -> tuple[_Outcome, int]:
        """One seed's run: the final configuration and its errors, and the iterations taken."""
        if self.backend == "python":
            ev, it = self._solve_python(q0, problem, fid, lo, hi)
            return _Outcome(ev.q, ev.pos_err, ev.rot_err, ev.cost), it
        kernel = _kernel()
        chain = self._chain(fid)
        q = np.empty(6)
        pos, rot, cost, it = kernel.lm_run(
            np.asarray(q0, dtype=np.float64), lo, hi, problem.T_base_target, problem.mode == "approach",
            problem.position_tol_m, problem.rotation_tol_rad, problem.max_iterations, chain[0], chain[1], chain[2],
            self.initial_damping, self.max_step_rad, self.stall_window, self.stall_ratio, q)
        return _Outcome(q, pos, rot, cost), it

    def _solve_python(self, q0: np.ndarray, problem: IkProblem, fid: int, lo: np.ndarray, hi: np.ndarray
                      ) -> tuple[_Eval, int]:
        ev = self._evaluate(np.minimum(np.maximum(q0, lo), hi), problem, fid)
        lam = self.initial_damping
        eye = np.eye(ev.err.shape[0])
        lo_in, hi_in = lo + 1e-12, hi - 1e-12
        it = 0
        history = [ev.cost]
        while it < problem.max_iterations and not self._converged(ev, problem):
            it += 1
            at_lo, at_hi = ev.q <= lo_in, ev.q >= hi_in
            at_limit = bool(at_lo.any() or at_hi.any())
            # stalled against a joint limit (how most failing seeds end): give up this seed early
            if (at_limit and self.stall_window and it > self.stall_window
                    and ev.cost > self.stall_ratio * history[-self.stall_window]):
                break
            J = ev.J
            dq = J.T @ _spd_solve(J @ J.T + lam * eye, ev.err)
            if at_limit:  # joints at a limit that the step pushes further out are pinned, and it is redone
                pinned = (at_lo & (dq < 0)) | (at_hi & (dq > 0))
                if pinned.any():
                    Jf = J * ~pinned
                    dq = Jf.T @ _spd_solve(Jf @ Jf.T + lam * eye, ev.err)
            n = float(np.abs(dq).max())
            if n > self.max_step_rad:
                dq *= self.max_step_rad / n
            trial = self._evaluate(np.minimum(np.maximum(ev.q + dq, lo), hi), problem, fid)
            if trial.cost < ev.cost:
                ev = trial
                lam = max(lam * 0.3, 1e-9)
            else:
                lam *= 10.0
                if lam > 1e4:  # stuck at a local minimum (or a limit): give up this seed
                    break
            history.append(ev.cost)
        return ev, it

    # ---------------------------------------------------------------- public
    def _prepare(self, problem: IkProblem, seeds: Iterable[object]
                 ) -> tuple[int, list[np.ndarray], np.ndarray, np.ndarray]:
        if not isinstance(problem, IkProblem):
            raise IkError(f"problem: expected an IkProblem, got {type(problem).__name__}")
        try:
            fid = self.robot.frame_id(problem.frame)
            given = [self.robot.check_q(s, f"seeds[{i}]") for i, s in enumerate(seeds)]
        except RobotError as e:
            raise IkError(str(e)) from None
        lo = self.robot.lower_limits_rad + problem.limit_margin_rad
        hi = self.robot.upper_limits_rad - problem.limit_margin_rad
        return fid, given, lo, hi

    def _out_of_reach(self, problem: IkProblem, fid: int, given: list[np.ndarray], lo: np.ndarray,
                      hi: np.ndarray) -> IkResult | None:
        if problem.frame != TOOL_FRAME:
            return None
        d = float(np.linalg.norm(problem.T_base_target[:3, 3] - _SHOULDER_CENTRE_M))
        if d <= _TOOL_REACH_BOUND_M:
            return None
        q = np.clip(given[0] if given else np.zeros(6), lo, hi)
        ev = self._evaluate(q, problem, fid)
        return IkResult(False, q, ev.pos_err, ev.rot_err, 0, 0, problem, "out_of_reach")

    def _runs(self, problem: IkProblem, fid: int, given: list[np.ndarray], lo: np.ndarray, hi: np.ndarray,
              rng: np.random.Generator | int | None, batch_given: bool = False) -> Iterator[tuple[_Outcome, int]]:
        """(final evaluation, iterations) for each seed in turn: the given ones, then random ones.

        ``batch_given``: with the compiled backend, run every given seed first in one call (for a caller
        that uses most of them, as ``solve_all`` does); each outcome is the one its own run gives."""
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        start = 0
        if batch_given and self.backend != "python" and len(given) > 1:
            yield from self._solve_from_each(given, problem, fid, lo, hi)
            start = len(given)
        for k in range(start, max(problem.max_seeds, len(given))):
            q0 = given[k] if k < len(given) else gen.uniform(lo, hi)
            yield self._solve_from(q0, problem, fid, lo, hi)

    def _solve_from_each(self, seeds: list[np.ndarray], problem: IkProblem, fid: int, lo: np.ndarray,
                         hi: np.ndarray) -> list[tuple[_Outcome, int]]:
        """:meth:`_solve_from` for each seed, in one compiled call (:func:`ik_kernel.lm_run_many`)."""
        chain = self._chain(fid)
        Q0 = np.ascontiguousarray(np.stack(seeds), dtype=np.float64)
        Q, errors, its = np.empty_like(Q0), np.empty((len(seeds), 3)), np.empty(len(seeds), dtype=np.int64)
        _kernel().lm_run_many(
            Q0, lo, hi, problem.T_base_target, problem.mode == "approach", problem.position_tol_m,
            problem.rotation_tol_rad, problem.max_iterations, chain[0], chain[1], chain[2], self.initial_damping,
            self.max_step_rad, self.stall_window, self.stall_ratio, Q, errors, its)
        return [(_Outcome(Q[k], *errors[k].tolist()), int(its[k])) for k in range(len(seeds))]

    def solve(self, problem: IkProblem, seeds: Iterable[object] = (),
              rng: np.random.Generator | int | None = 0,
              accept: Callable[[np.ndarray], bool] | None = None) -> IkResult:
        """Solve ``problem`` from ``seeds`` (tried first, in order), then from random configurations
        drawn from ``rng`` (a Generator or a seed; default seed 0, so results are reproducible).

        ``accept`` (optional, e.g. a collision check) is asked about every converged q; a refused
        one does not end the search. When solutions converged but none was accepted, the result
        fails with reason ``"rejected"`` and carries the first of them.
        """
        fid, given, lo, hi = self._prepare(problem, seeds)
        early = self._out_of_reach(problem, fid, given, lo, hi)
        if early is not None:
            return early
        best: _Outcome | None = None
        rejected: _Outcome | None = None
        total_it = tried = 0
        for tried, (ev, it) in enumerate(self._runs(problem, fid, given, lo, hi, rng), start=1):
            total_it += it
            if self._converged(ev, problem):
                if accept is None or accept(ev.q.copy()):
                    return IkResult(True, ev.q.copy(), ev.pos_err, ev.rot_err, total_it, tried, problem, "",
                                    tried - 1)
                rejected = rejected or ev
            elif best is None or ev.cost < best.cost:
                best = ev
        out = rejected or best
        if out is None:  # unreachable: max_seeds >= 1 is validated
            raise IkError("no seed was tried")
        return IkResult(False, out.q.copy(), out.pos_err, out.rot_err, total_it, tried, problem,
                        "rejected" if rejected is not None else "not_converged")

    def solve_all(self, problem: IkProblem, seeds: Iterable[object] = (),
                  rng: np.random.Generator | int | None = 0, max_solutions: int = 8,
                  min_separation_rad: float = 0.1) -> list[IkResult]:
        """Distinct solutions (max joint difference > ``min_separation_rad`` from each other), from
        all ``problem.max_seeds`` seeds, at most ``max_solutions``, in the order found (so a solution
        from the first given seed comes first). Empty when none converged; for choosing among IK
        branches (say, the first one that is collision-free and closest to the current joints)."""
        fid, given, lo, hi = self._prepare(problem, seeds)
        if self._out_of_reach(problem, fid, given, lo, hi) is not None:
            return []
        out: list[IkResult] = []
        total_it = 0
        for tried, (ev, it) in enumerate(self._runs(problem, fid, given, lo, hi, rng, batch_given=True), start=1):
            total_it += it
            if self._converged(ev, problem) and all(
                    float(np.abs(ev.q - r.q).max()) > min_separation_rad for r in out):
                out.append(IkResult(True, ev.q.copy(), ev.pos_err, ev.rot_err, total_it, tried, problem, "",
                                    tried - 1))
                if len(out) >= max_solutions:
                    break
        return out


    def track_line(self, problem: IkProblem, q_from: object, start_m: object, end_m: object, n_points: int,
                   max_joint_step_rad: float, max_halvings: int = 0) -> np.ndarray | None:
        """Joint waypoints that move ``problem.frame`` along the segment ``start_m`` -> ``end_m`` (base_link)
        with ``problem``'s orientation (its translation is ignored): ``n_points`` evenly spaced points,
        each solved from the last waypoint (one seed, the problem's tolerances), the first waypoint being
        ``q_from``. A step that does not converge, or moves a joint by more than ``max_joint_step_rad``,
        is tracked again as two half steps, first half first, at most ``max_halvings`` times; their
        waypoints are kept. None where tracking fails.

        Each point is exactly what ``solve(problem.moved_to(point), seeds=[last], rng=None)`` gives; the
        compiled backend runs the whole line in one call (:func:`ik_kernel.track_line`)."""
        if not (isinstance(n_points, int) and n_points >= 2):
            raise IkError(f"n_points: expected an int >= 2, got {n_points!r}")
        if not (isinstance(max_halvings, int) and 0 <= max_halvings <= 8):
            raise IkError(f"max_halvings: expected an int in [0, 8], got {max_halvings!r}")
        fid, given, lo, hi = self._prepare(problem, [q_from])
        start = frames.as_vector3(start_m, "start_m")
        d = frames.as_vector3(end_m, "end_m") - start
        ts = np.linspace(0.0, 1.0, n_points)
        if self.backend == "python" or problem.frame != TOOL_FRAME:
            one_seed = dataclasses.replace(problem, max_seeds=1)
            return self._track_line_python(one_seed, given[0], start, d, ts, max_joint_step_rad, max_halvings)
        kernel = _kernel()
        chain = self._chain(fid)
        out = np.empty(((n_points - 1) * 2 ** max_halvings + 1, 6))
        n = kernel.track_line(
            given[0], lo, hi, problem.T_base_target, problem.mode == "approach", problem.position_tol_m,
            problem.rotation_tol_rad, problem.max_iterations, chain[0], chain[1], chain[2], self.initial_damping,
            self.max_step_rad, self.stall_window, self.stall_ratio, start, d, ts, float(max_joint_step_rad),
            max_halvings, _SHOULDER_CENTRE_M, _TOOL_REACH_BOUND_M, out)
        return out[:n].copy() if n > 0 else None

    def _track_line_python(self, problem: IkProblem, q_from: np.ndarray, start: np.ndarray, d: np.ndarray,
                           ts: np.ndarray, max_joint_step_rad: float, max_halvings: int) -> np.ndarray | None:
        """:meth:`track_line` one solve at a time (the reference of the compiled loop)."""
        qs = [q_from]

        def track(t0: float, t1: float, depth: int) -> bool:
            r = self.solve(problem.moved_to(start + t1 * d), [qs[-1]], rng=None)
            if r.success and float(np.max(np.abs(r.q - qs[-1]))) <= max_joint_step_rad:
                qs.append(r.q)
                return True
            if depth >= max_halvings:
                return False
            mid = 0.5 * (t0 + t1)
            return track(t0, mid, depth + 1) and track(mid, t1, depth + 1)

        for t0, t1 in itertools.pairwise(ts.tolist()):
            if not track(t0, t1, 0):
                return None
        return np.array(qs)


def solve_ik(problem: IkProblem, robot: Gen3Lite | None = None, seeds: Iterable[object] = (),
             rng: np.random.Generator | int | None = 0,
             accept: Callable[[np.ndarray], bool] | None = None) -> IkResult:
    """One-shot :meth:`IkSolver.solve` (builds a solver; keep an :class:`IkSolver` for repeated calls)."""
    return IkSolver(robot).solve(problem, seeds, rng, accept)
