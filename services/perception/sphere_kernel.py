"""The compiled inner loops of the robust sphere fit (numba): the Gauss-Newton step
(``apples._gauss_newton_reference`` step for step) and the count of each RANSAC hypothesis's inliers.

It minimises ``sum (|p - c| - r)^2`` over the centre (and the radius unless it is fixed) with the normal
equations, 4x4 or 3x3, solved by Gaussian elimination with partial pivoting; it stops when a step's largest
component is below 1e-7 or the system is singular, as the reference does. The two agree to rounding
(``tests/test_perception_apples.py``). A fit of 500 points takes about 8 us per iteration here against
about 60 in numpy, and the scene update runs a few hundred fits per second (the apples and the depth grouping).

Nothing is compiled at import: the first call compiles (about 1 s) or loads numba's on-disk cache;
:func:`warm_up` does that ahead of the first frame.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["gauss_newton_sphere", "inlier_counts", "warm_up"]


@numba.njit(cache=True)
def inlier_counts(p: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                  tau: float) -> np.ndarray:  # pragma: no cover - compiled
    """For each sphere k (``centres`` (K, 3), ``radii`` (K,)): how many points of ``p`` (n, 3) lie within
    ``tau`` of its surface (strictly), as ``apples`` counted them in numpy."""
    out = np.zeros(centres.shape[0], np.int64)
    for k in range(centres.shape[0]):
        cx, cy, cz, r = centres[k, 0], centres[k, 1], centres[k, 2], radii[k]
        c = 0
        for i in range(p.shape[0]):
            dx, dy, dz = p[i, 0] - cx, p[i, 1] - cy, p[i, 2] - cz
            if abs(math.sqrt(dx * dx + dy * dy + dz * dz) - r) < tau:
                c += 1
        out[k] = c
    return out


@numba.njit(cache=True)
def _solve_small(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:  # pragma: no cover - compiled
    """x with a x = b (a: k x k, k <= 4), partial pivoting; ok False when a pivot is exactly 0."""
    k = b.shape[0]
    m = a.copy()
    x = b.copy()
    for col in range(k):
        piv = col
        for row in range(col + 1, k):
            if abs(m[row, col]) > abs(m[piv, col]):
                piv = row
        if m[piv, col] == 0.0:
            return x, False
        if piv != col:
            for j in range(k):
                t = m[col, j]
                m[col, j] = m[piv, j]
                m[piv, j] = t
            t = x[col]
            x[col] = x[piv]
            x[piv] = t
        for row in range(col + 1, k):
            f = m[row, col] / m[col, col]
            for j in range(col, k):
                m[row, j] -= f * m[col, j]
            x[row] -= f * x[col]
    for col in range(k - 1, -1, -1):
        s = x[col]
        for j in range(col + 1, k):
            s -= m[col, j] * x[j]
        x[col] = s / m[col, col]
    return x, True


@numba.njit(cache=True)
def gauss_newton_sphere(p: np.ndarray, c0: np.ndarray, r0: float, fixed_r: bool,
                        iters: int) -> tuple[np.ndarray, float]:  # pragma: no cover - compiled
    """(centre, radius) after at most ``iters`` Gauss-Newton steps from ``c0`` (and ``r0`` when ``fixed_r``;
    otherwise the start radius is the mean distance to ``c0``). ``p``: float64 (n, 3)."""
    n = p.shape[0]
    c = c0.copy()
    rr = r0
    if not fixed_r:
        s = 0.0
        for i in range(n):
            dx, dy, dz = p[i, 0] - c[0], p[i, 1] - c[1], p[i, 2] - c[2]
            s += math.sqrt(dx * dx + dy * dy + dz * dz)
        rr = s / n
    k = 3 if fixed_r else 4
    for _ in range(iters):
        jtj = np.zeros((k, k))
        jtr = np.zeros(k)
        row = np.empty(4)
        for i in range(n):
            dx, dy, dz = p[i, 0] - c[0], p[i, 1] - c[1], p[i, 2] - c[2]
            dist = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
            res = dist - rr
            row[0], row[1], row[2], row[3] = -dx / dist, -dy / dist, -dz / dist, -1.0
            for a in range(k):
                jtr[a] += row[a] * res
                for b in range(a, k):
                    jtj[a, b] += row[a] * row[b]
        for a in range(k):
            for b in range(a):
                jtj[a, b] = jtj[b, a]
            jtj[a, a] += 1e-12
        step, ok = _solve_small(jtj, -jtr)
        if not ok:
            break
        c[0] += step[0]
        c[1] += step[1]
        c[2] += step[2]
        if not fixed_r:
            rr += step[3]
        big = 0.0
        for a in range(k):
            big = max(big, abs(step[a]))
        if big < 1e-7:
            break
    return c, rr


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel now, not on the first frame."""
    p = np.array([[0.0, 0.0, 1.0], [0.01, 0.0, 1.0], [0.0, 0.01, 1.0], [0.0, 0.0, 0.99]])
    gauss_newton_sphere(p, np.zeros(3), 0.05, True, 1)
    gauss_newton_sphere(p, np.zeros(3), 0.0, False, 1)
    inlier_counts(p, np.zeros((1, 3)), np.ones(1), 0.01)
