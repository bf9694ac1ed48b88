"""Time-optimal path parameterisation by reachability analysis (TOPP-RA), for joint velocity and
acceleration box limits only, in plain numpy.

It solves the problem that ``toppra.algo.TOPPRA`` solves with ``JointVelocityConstraint``,
``JointAccelerationConstraint`` (its default *interpolation* discretisation) and ``ParametrizeConstAccel``,
and gives the same parameterisation (``tests/test_planner_topp.py`` compares the two), faster: with
only box limits, every stage's linear programme in (x, u) can be solved in closed form.

The problem, on a geometric path q(s) with gridpoints s_0 < ... < s_N:
* x_i = sdot^2 at s_i, u_i = sddot on [s_i, s_{i+1}], x_{i+1} = x_i + 2 d_i u_i with d_i = s_{i+1} - s_i;
* velocity: |q'_j(s_i)| sqrt(x_i) <= v_j, i.e. x_i <= (v_j / |q'_j(s_i)|)^2;
* acceleration, at both ends of each stage (the interpolation scheme):
  |q'_j(s_i) u + q''_j(s_i) x_i| <= a_j and |(q'_j(s_{i+1}) + 2 d_i q''_j(s_{i+1})) u + q''_j(s_{i+1}) x_i| <= a_j;
* rest to rest: x_0 = x_N = 0.

Each acceleration row bounds u from above and below by affine functions of x: u <= alpha + beta x and
u >= gamma + delta x. x = 0 with u = 0 satisfies every row, so each controllable set K_i is an interval
[0, k_i]. Its top k_i is the largest x for which every lower bound stays below every upper bound: the
minimum over (lower, upper) pairs whose gap closes as x grows of the x where it closes. Only the pairs
with the next set's bound x + 2 d u <= k_{i+1} depend on the stage after, so the backward pass is a
short loop over precomputed arrays. The forward pass takes the largest u at each stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.interpolate import CubicSpline

TINY = 1e-12  # a row whose u coefficient is below this bounds x alone
MAX_X = 1e16  # x where nothing bounds it (toppra's JVEL_MAXSD ** 2)


@dataclass(frozen=True)
class Parameterisation:
    """The result on the gridpoints: ``x`` = sdot^2 (N+1,), ``times_s`` at each gridpoint (N+1,),
    ``u`` = sddot per stage (N,), and the spline ``path`` q(s) it is on."""

    path: CubicSpline
    gridpoints: np.ndarray
    x: np.ndarray
    u: np.ndarray
    times_s: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, qdot, qddot at times ``t`` (constant path acceleration within each stage)."""
        t = np.asarray(t, float)
        i = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, len(self.u) - 1)
        dt = t - self.times_s[i]
        v0 = np.sqrt(self.x[i])
        sd = v0 + dt * self.u[i]
        s = self.gridpoints[i] + dt * v0 + 0.5 * dt**2 * self.u[i]
        d1 = self.path(s, 1)
        return self.path(s), d1 * sd[:, None], self.path(s, 2) * sd[:, None] ** 2 + d1 * self.u[i][:, None]


def spline_through(waypoints: np.ndarray) -> tuple[CubicSpline, np.ndarray]:
    """The cubic spline through ``waypoints`` (n, dof) on their chord-length parameter, with zero end
    derivatives (clamped), as ``toppra.SplineInterpolator(s, waypoints, bc_type="clamped")``; and s."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    return CubicSpline(s, waypoints, bc_type="clamped"), s


def _row_bounds(c: np.ndarray, b: np.ndarray, a_max: np.ndarray) -> tuple[np.ndarray, ...]:
    """For rows |c u + b x| <= a_max (stages x rows): u <= alpha + beta x, u >= gamma + delta x, and
    the bound on x of the rows with no u (inf elsewhere)."""
    pos, neg = c > TINY, c < -TINY
    safe = np.where(pos | neg, c, 1.0)
    alpha = np.where(pos, a_max / safe, np.where(neg, -a_max / safe, np.inf))
    gamma = np.where(pos, -a_max / safe, np.where(neg, a_max / safe, -np.inf))
    slope = np.where(pos | neg, -b / safe, 0.0)
    with np.errstate(divide="ignore"):
        x_only = np.where(pos | neg, np.inf, a_max / np.abs(b))
    return alpha, slope, gamma, slope.copy(), x_only


@numba.njit(cache=True)
def _sweep(k_static: np.ndarray, P: np.ndarray, Q: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
           d: np.ndarray) -> np.ndarray:  # pragma: no cover (compiled)
    """The backward pass (the tops of the controllable sets, from K_N = {0}) and the forward pass (the
    largest u at each stage); returns x at the gridpoints. Rows that do not apply carry Q = inf (backward)
    and alpha = inf (forward)."""
    n, m = P.shape
    top = np.zeros(n + 1)
    for i in range(n - 1, -1, -1):
        k = k_static[i]
        for r in range(m):
            k = min(k, top[i + 1] * P[i, r] + Q[i, r])
        top[i] = max(0.0, k)
    x = np.zeros(n + 1)
    for i in range(n):
        ui = (top[i + 1] - x[i]) / (2.0 * d[i])
        for r in range(alpha.shape[1]):
            ui = min(ui, alpha[i, r] + beta[i, r] * x[i])
        x[i + 1] = min(max(x[i] + 2.0 * d[i] * ui, 0.0), top[i + 1])
    return x


def warm_up() -> None:
    """Compile (or load) the sweep now, not in the first plan request."""
    one = np.ones((1, 1))
    _sweep(np.ones(1), one, one, one, one, np.ones(1))


def parameterise(path: CubicSpline, gridpoints: np.ndarray, v_max: np.ndarray, a_max: np.ndarray
                 ) -> Parameterisation | None:
    """The time-optimal rest-to-rest parameterisation of ``path`` on ``gridpoints`` under |qdot_j| <=
    ``v_max[j]`` and |qddot_j| <= ``a_max[j]`` (at the gridpoints, as TOPP-RA); None if no stage can move."""
    g = np.asarray(gridpoints, float)
    if g.ndim != 1 or len(g) < 2 or np.any(np.diff(g) <= 0):
        raise ValueError(f"gridpoints: expected an increasing 1-D array of at least 2, got shape {g.shape}")
    d = np.diff(g)
    n = len(d)
    dq, ddq = path(g, 1), path(g, 2)
    with np.errstate(divide="ignore"):
        x_vel = np.min(np.where(np.abs(dq) > 0, (v_max / np.abs(dq)) ** 2, MAX_X), axis=1)
    # acceleration rows of stage i: at s_i, and at s_{i+1} with x_{i+1} = x + 2 d u
    c = np.concatenate([dq[:-1], dq[1:] + 2 * d[:, None] * ddq[1:]], axis=1)
    b = np.concatenate([ddq[:-1], ddq[1:]], axis=1)
    am = np.concatenate([a_max, a_max])
    alpha, beta, gamma, delta, x_only = _row_bounds(c, b, am)
    # static top of each stage's set: the velocity bound, rows without u, and every (lower, upper) pair
    # of rows, and the next set's floor x + 2 d u >= 0 (u >= -x / 2d) against every upper row
    k_static = np.minimum(np.minimum(x_vel[:-1], np.min(x_only, axis=1)), MAX_X)
    lo_s = np.concatenate([delta, -1.0 / (2 * d[:, None])], axis=1)  # slopes and intercepts of the lowers
    lo_i = np.concatenate([gamma, np.zeros((n, 1))], axis=1)
    close = lo_s[:, None, :] - beta[:, :, None]  # (stage, upper, lower): the gap closes as x grows where > 0
    both = (close > TINY) & np.isfinite(alpha)[:, :, None] & np.isfinite(lo_i)[:, None, :]
    gap = np.where(both, alpha[:, :, None] - np.where(np.isfinite(lo_i), lo_i, 0.0)[:, None, :], 0.0)
    x_pair = np.where(both, gap / np.where(both, close, 1.0), np.inf)
    k_static = np.minimum(k_static, x_pair.min(axis=(1, 2)))
    # the pairs with the next set's top, u <= (k_next - x) / 2d: lower r gives x <= (k_next - 2 d gamma_r) P_r
    # (the next set's floor, u >= -x / 2d, never meets that top: their gap stays k_next / 2d)
    den = 2 * d[:, None] * delta + 1.0
    ok = (den > TINY) & np.isfinite(gamma)
    P = np.where(ok, 1.0 / np.where(ok, den, 1.0), 0.0)
    Q = np.where(ok, -2 * d[:, None] * np.where(ok, gamma, 0.0) * P, np.inf)  # P = 0 there: no bound
    x = _sweep(k_static, P, Q, alpha, beta, d)  # (rows with no u: alpha = inf, beta = 0, from _row_bounds)
    speed = np.sqrt(x)
    pair = speed[:-1] + speed[1:]
    if np.any(pair <= 0):
        return None
    times = np.concatenate([[0.0], np.cumsum(2 * d / pair)])
    return Parameterisation(path, g, x, 0.5 * np.diff(x) / d, times)
