"""Time parameterisation under the Gen3 Lite joint velocity and acceleration limits, scaled.

* ``time_linear``: rest-to-rest along each straight joint-space edge, time-optimal per edge (a
  synchronised trapezoid in the path parameter). Stays exactly on the checked polyline.
* ``time_toppra``: TOPP-RA on a cubic spline through the waypoints (time-optimal along that curve).
  The spline leaves the polyline between waypoints, so its samples must be re-checked (the caller does).
  Solved by ``topp`` (numpy, closed-form stage problems) or, with ``engine="toppra"``, by the toppra
  package: the same parameterisation (tests compare them), ``topp`` faster (docs/BENCHMARKS.md, Planner).
* ``time_reversed``: a trajectory played backwards (the retreat along the approach line).
* ``lower_bound_s``: the time any trajectory between two rest states needs: each joint's own
  time-optimal bang-(coast)-bang move, the slowest joint decides.

The speed scale multiplies both the velocity and the acceleration limits (MoveIt's velocity and
acceleration scaling factors, both 0.8 in the thesis).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np
import toppra as ta
import toppra.algorithm as algo
import toppra.constraint as constraint
from pomona.common import robot_description as rd
from pomona.common.messages import ARM_JOINT_NAMES, JointTrajectory
from pomona.services.planner import topp


def limits(speed_scale: float) -> tuple[np.ndarray, np.ndarray]:
    if not 0.0 < speed_scale <= 1.0:
        raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale}")
    return rd.velocity_limits_rad_s() * speed_scale, rd.acceleration_limits_rad_s2() * speed_scale


def _rest_to_rest_time(d: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    d = np.abs(d)
    tri = d < v * v / a
    return np.where(tri, 2.0 * np.sqrt(d / a), d / v + v / a)


def lower_bound_s(q0: np.ndarray, q1: np.ndarray, speed_scale: float) -> float:
    v, a = limits(speed_scale)
    return float(_rest_to_rest_time(q1 - q0, v, a).max())


def edge_duration_s(q0: np.ndarray, q1: np.ndarray, speed_scale: float) -> float:
    """Duration of the rest-to-rest straight joint-space edge q0 -> q1 as :func:`time_linear` times it
    (a synchronised trapezoid under the velocity and acceleration limits): the motion time of a direct
    edge, >= :func:`lower_bound_s`. Used to rank goal candidates by the time they cost."""
    v, a = limits(speed_scale)
    return _edge_profile(np.asarray(q1, float) - np.asarray(q0, float), v, a)[2]


def edge_durations_s(q0: np.ndarray, qs: np.ndarray, speed_scale: float) -> np.ndarray:
    """(n,): :func:`edge_duration_s` from ``q0`` to each of ``qs`` (n, 6) in one pass; each value is the
    one :func:`edge_duration_s` gives, to the bit (the same operations, elementwise), so candidates sort
    the same way (``tests/test_planner_topp.py`` checks it)."""
    v, a = limits(speed_scale)
    qs = np.asarray(qs, float).reshape(-1, 6)
    if len(qs) == 0:
        return np.zeros(0)
    ad = np.abs(qs - np.asarray(q0, float))
    nz = ad > 1e-12
    with np.errstate(divide="ignore"):
        sv = np.where(nz, v / ad, np.inf).min(axis=1)
        sa = np.where(nz, a / ad, np.inf).min(axis=1)
    moving = nz.any(axis=1)
    sv, sa = np.where(moving, sv, 1.0), np.where(moving, sa, 1.0)
    tri = sv * sv / sa >= 1.0
    out = np.where(tri, 2.0 * np.sqrt(1.0 / sa), 1.0 / sv + sv / sa)
    return np.where(moving, out, 0.0)


def _edge_profile(dq: np.ndarray, v: np.ndarray, a: np.ndarray) -> tuple[float, float, float]:
    """Path-parameter limits (sdot_max, sddot_max) and duration of a synchronised trapezoid."""
    ad = np.abs(dq)
    nz = ad > 1e-12
    if not nz.any():
        return 1.0, 1.0, 0.0
    sv = float(np.min(v[nz] / ad[nz]))
    sa = float(np.min(a[nz] / ad[nz]))
    if sv * sv / sa >= 1.0:  # triangle
        return sv, sa, 2.0 * np.sqrt(1.0 / sa)
    return sv, sa, 1.0 / sv + sv / sa


def time_linear(path: np.ndarray, speed_scale: float, label: str, dt_s: float = 0.02) -> JointTrajectory:
    """Rest at every waypoint; each edge a time-optimal synchronised trapezoid, sampled every ``dt_s``."""
    v, a = limits(speed_scale)
    path = np.asarray(path, float)
    ts, qs, vs, acs = [np.zeros(1)], [path[:1]], [np.zeros((1, 6))], [np.zeros((1, 6))]
    t_off = 0.0
    for i in range(len(path) - 1):
        dq = path[i + 1] - path[i]
        sv, sa, T = _edge_profile(dq, v, a)
        if T == 0.0:
            continue
        ta_ = min(sv / sa, T / 2.0)
        peak = sa * ta_
        n = max(2, int(np.ceil(T / dt_s)))
        t = np.linspace(0, T, n + 1)[1:]
        r = T - t
        accel, decel = t < ta_, t > T - ta_
        s = np.where(accel, 0.5 * sa * t * t,
                     np.where(decel, 1.0 - 0.5 * sa * r * r, 0.5 * sa * ta_ * ta_ + peak * (t - ta_)))
        sd = np.where(accel, sa * t, np.where(decel, sa * r, peak))
        sdd = np.where(accel, sa, np.where(decel, -sa, 0.0))
        q = path[i] + s[:, None] * dq
        qd = sd[:, None] * dq
        q[-1] = path[i + 1]
        qd[-1] = 0.0
        ts.append(t_off + t)
        qs.append(q)
        vs.append(qd)
        acs.append(sdd[:, None] * dq)
        t_off += T
    if len(ts) < 2:  # start == goal
        ts.append(np.array([dt_s]))
        qs.append(path[-1:])
        vs.append(np.zeros((1, 6)))
        acs.append(np.zeros((1, 6)))
    return JointTrajectory(label, list(ARM_JOINT_NAMES), np.concatenate(ts), np.concatenate(qs),
                           np.concatenate(vs), np.concatenate(acs))


ENGINES = ("pomona", "toppra")
MAX_DURATION_S = 600.0  # no timed segment of this arm is longer: a longer parameterisation is a failed one


def time_toppra(path: np.ndarray, speed_scale: float, label: str, dt_s: float = 0.02,
                gridpoints: int = 80, margins: tuple[float, ...] = (0.97, 0.9, 0.8),
                engine: str = "pomona", max_duration_s: float = MAX_DURATION_S) -> JointTrajectory | None:
    """TOPP-RA along a cubic spline through ``path`` (chord-length parameter); None if it fails.

    TOPP-RA enforces the limits at its grid points only; between them the spline's curvature can
    exceed them slightly, so the limits are tightened by ``margins`` in turn until the sampled
    trajectory passes :func:`check_limits` (declared values, and finite differences at ``dt_s``).
    ``engine``: ``pomona`` (:mod:`topp`) or ``toppra`` (the package). A parameterisation longer than
    ``max_duration_s`` counts as failed before it is sampled (the caller passes the duration it would take
    instead, so a near-stop of the spline never becomes millions of samples)."""
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {ENGINES}, got {engine!r}")
    once = _topp_once if engine == "pomona" else _toppra_once
    for m in margins:
        traj = once(path, speed_scale, label, dt_s, gridpoints, m, max_duration_s)
        if traj is not None and not check_limits(traj, speed_scale):
            return traj
    return None


def _distinct_waypoints(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``path`` without waypoints within 1e-9 of the one before (a spline needs an increasing
    parameter), and the chord-length parameter s of the kept ones."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    return path[keep], s[keep]


def _sampled(label: str, path: np.ndarray, duration_s: float, dt_s: float,
             evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]) -> JointTrajectory:
    """A rest-to-rest trajectory sampled about every ``dt_s`` from ``evaluate(t) -> (q, qd, qdd)``, its
    ends pinned to the path's and at rest."""
    n = max(2, int(np.ceil(duration_s / dt_s)))
    t = np.linspace(0.0, duration_s, n + 1)
    q, qd, qdd = evaluate(t)
    q[0], q[-1] = path[0], path[-1]
    qd[0] = qd[-1] = 0.0
    return JointTrajectory(label, list(ARM_JOINT_NAMES), t, q, qd, qdd)


def _topp_once(path: np.ndarray, speed_scale: float, label: str, dt_s: float, gridpoints: int,
               margin: float, max_duration_s: float) -> JointTrajectory | None:
    """One try of :mod:`topp` at limits tightened by ``margin``, sampled every ``dt_s`` (about)."""
    path, _ = _distinct_waypoints(path)
    if len(path) < 2:
        return None
    spline, s = topp.spline_through(path)
    v, a = limits(speed_scale)
    par = topp.parameterise(spline, np.linspace(0, s[-1], gridpoints), v * margin, a * margin)
    if par is None or not par.duration_s <= max_duration_s:  # (NaN too)
        return None
    return _sampled(label, path, par.duration_s, dt_s, par.sample)


@lru_cache(maxsize=32)
def _toppra_constraints(speed_scale: float, margin: float) -> tuple[constraint.Constraint, constraint.Constraint]:
    """The velocity and acceleration constraints at ``speed_scale`` tightened by ``margin``. Built once
    per pair: toppra's constructors format their limit arrays into messages, about 2.5 ms a call."""
    v, a = limits(speed_scale)
    v, a = v * margin, a * margin
    return (constraint.JointVelocityConstraint(np.c_[-v, v]), constraint.JointAccelerationConstraint(np.c_[-a, a]))


def _toppra_once(path: np.ndarray, speed_scale: float, label: str, dt_s: float, gridpoints: int,
                 margin: float, max_duration_s: float) -> JointTrajectory | None:
    ta.setup_logging("ERROR")
    path, s = _distinct_waypoints(path)
    if len(path) < 2:
        return None
    spline = ta.SplineInterpolator(s, path, bc_type="clamped")
    inst = algo.TOPPRA(list(_toppra_constraints(float(speed_scale), float(margin))), spline,
                       gridpoints=np.linspace(0, s[-1], gridpoints), parametrizer="ParametrizeConstAccel")
    jt = inst.compute_trajectory(0.0, 0.0)
    if jt is None or not float(jt.duration) <= max_duration_s:
        return None
    return _sampled(label, path, float(jt.duration), dt_s, lambda t: (jt(t), jt(t, 1), jt(t, 2)))


def time_reversed(traj: JointTrajectory, label: str) -> JointTrajectory:
    """The same motion played backwards: q'(t) = q(T - t). A rest-to-rest trajectory stays within the
    same (symmetric) velocity and acceleration limits, and passes through the same positions."""
    T = traj.duration_s
    return JointTrajectory(label, list(traj.joint_names), (T - traj.times_s[::-1]).copy(),
                           traj.positions_rad[::-1].copy(), -traj.velocities_rad_s[::-1],
                           traj.accelerations_rad_s2[::-1].copy())


def check_limits(traj: JointTrajectory, speed_scale: float, tol: float = 1e-6) -> list[str]:
    """The scaled limits against the declared velocities and accelerations (what the arm service checks
    too: a TOPP-RA spline once declared 1.5x the scaled acceleration limit of joint_3 between samples
    whose finite differences passed, and the arm refused it) and against the finite differences of the
    positions."""
    v, a = limits(speed_scale)
    problems = []
    if np.any(np.abs(traj.velocities_rad_s) > v * (1 + 1e-3) + tol):
        problems.append(f"declared velocity {np.max(np.abs(traj.velocities_rad_s) / v):.3f} x limit")
    if np.any(np.abs(traj.accelerations_rad_s2) > a * 1.05 + tol):
        problems.append(f"declared acceleration {np.max(np.abs(traj.accelerations_rad_s2) / a):.3f} x limit")
    dt = np.diff(traj.times_s)
    vel = np.diff(traj.positions_rad, axis=0) / dt[:, None]
    if np.any(np.abs(vel) > v * (1 + 1e-3) + tol):
        problems.append(f"velocity {np.max(np.abs(vel) / v):.3f} x limit")
    acc = np.diff(vel, axis=0) / ((dt[1:] + dt[:-1]) / 2.0)[:, None]
    if np.any(np.abs(acc) > a * 1.05 + tol):
        problems.append(f"acceleration {np.max(np.abs(acc) / a):.3f} x limit")
    return problems
