"""The compiled inner loop of :mod:`common.ik`: one Levenberg-Marquardt run from one seed, with the
forward kinematics and the frame Jacobian of a chain of revolute-z joints written out (numba).

It is the same algorithm as ``IkSolver._solve_from`` step for step (damping schedule, joints pinned at a
limit, step clamp, stall rule, the error of each mode), so the two agree to rounding; ``tests/test_ik_kernel.py``
checks the kinematics against pinocchio and a finite difference, and whole runs against the Python loop.
That loop stays as the reference (``IkSolver(backend="python")``). Here an iteration costs about 3 us
instead of about 80 (``pomona bench ik``, docs/BENCHMARKS.md).

A chain is what :func:`chain_for_frame` returns: ``M_joint`` (n, 4, 4), the placement of each joint in
its parent joint's frame at q = 0 (joint i turns about its own z axis), the number ``n_used`` of joints
that move the frame, and ``M_frame`` (4, 4), the frame's placement in the last of them. Poses are in
``base_link`` (pinocchio's "world" in this project, ``docs/FRAMES.md``).

Nothing is compiled at import: the first call compiles (about 2 s) or loads numba's on-disk cache.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pinocchio as pin

__all__ = ["chain_for_frame", "fk_and_jacobian", "frame_positions", "joint_frames", "joint_placements", "lm_run",
           "log3", "pose_point", "track_line"]

def joint_placements(model: pin.Model) -> np.ndarray:
    """M_joint (nq, 4, 4): each joint's placement in its parent joint's frame, for a serial pinocchio model
    whose joints 1..nq are revolute about z (``JointModelRZ``); raises ValueError for any other model."""
    M = np.zeros((model.nq, 4, 4))
    for i in range(1, model.njoints):
        if model.joints[i].shortname() != "JointModelRZ" or model.parents[i] != i - 1:
            raise ValueError(f"joint_placements: expected a serial chain of revolute-z joints, joint {i} "
                             f"({model.names[i]}) is {model.joints[i].shortname()} under {model.parents[i]}")
        M[i - 1] = model.jointPlacements[i].homogeneous
    return M


def chain_for_frame(model: pin.Model, frame_id: int) -> tuple[np.ndarray, int, np.ndarray]:
    """(M_joint (nq, 4, 4) of :func:`joint_placements`, n_used, M_frame (4, 4)) for ``frame_id``."""
    f = model.frames[frame_id]
    return joint_placements(model), int(f.parentJoint), np.ascontiguousarray(f.placement.homogeneous)


@numba.njit(cache=True)
def joint_frames(q, M_joint, n_used, T_out):
    """T_out[0] <- identity (base), T_out[i] <- the pose of joint i's frame (i = 1..n_used):
    T_out[i] = T_out[i - 1] @ M_joint[i - 1] @ Rz(q[i - 1])."""
    A = np.empty((4, 4))
    for r in range(4):
        for c in range(4):
            T_out[0, r, c] = 1.0 if r == c else 0.0
    for i in range(n_used):
        cq, sq = math.cos(q[i]), math.sin(q[i])
        for r in range(4):
            for k in range(4):
                acc = 0.0
                for m in range(4):
                    acc += T_out[i, r, m] * M_joint[i, m, k]
                A[r, k] = acc
        for r in range(4):
            a0, a1 = A[r, 0], A[r, 1]
            T_out[i + 1, r, 0] = a0 * cq + a1 * sq
            T_out[i + 1, r, 1] = -a0 * sq + a1 * cq
            T_out[i + 1, r, 2] = A[r, 2]
            T_out[i + 1, r, 3] = A[r, 3]


@numba.njit(cache=True)
def pose_point(T_joint, j, c, out):
    """out (3,) <- the point ``c`` (3,) of joint ``j``'s frame (0 = base) in base axes, with ``T_joint`` as
    :func:`joint_frames` fills it."""
    for r in range(3):
        out[r] = T_joint[j, r, 0] * c[0] + T_joint[j, r, 1] * c[1] + T_joint[j, r, 2] * c[2] + T_joint[j, r, 3]


@numba.njit(cache=True)
def frame_positions(qs, M_joint, n_used, frame_joint, frame_offset, out):
    """out[s, f] <- the base-frame position of frame f at configuration qs[s]: the point
    ``frame_offset[f]`` (3,) of joint ``frame_joint[f]``'s frame (0 = base), posed by :func:`joint_frames`."""
    T = np.empty((n_used + 1, 4, 4))
    for s in range(qs.shape[0]):
        joint_frames(qs[s], M_joint, n_used, T)
        for f in range(frame_joint.shape[0]):
            pose_point(T, frame_joint[f], frame_offset[f], out[s, f])


@numba.njit(cache=True)
def fk_and_jacobian(q, M_joint, n_used, M_frame, T_out, J_out):
    """T_out (4, 4) <- the frame's pose; J_out (6, nq) <- its Jacobian [v; omega] with v the velocity of
    the frame's origin and omega its angular velocity, both in base axes (pinocchio LOCAL_WORLD_ALIGNED);
    the columns of joints after ``n_used`` are zero."""
    nq = q.shape[0]
    Tj = np.empty((nq + 1, 4, 4))
    joint_frames(q, M_joint, n_used, Tj)
    for r in range(4):
        for k in range(4):
            acc = 0.0
            for m in range(4):
                acc += Tj[n_used, r, m] * M_frame[m, k]
            T_out[r, k] = acc
    px, py, pz = T_out[0, 3], T_out[1, 3], T_out[2, 3]
    for i in range(nq):
        if i < n_used:  # joint i + 1 turns about its frame's z axis, through its origin
            zx, zy, zz = Tj[i + 1, 0, 2], Tj[i + 1, 1, 2], Tj[i + 1, 2, 2]
            dx, dy, dz = px - Tj[i + 1, 0, 3], py - Tj[i + 1, 1, 3], pz - Tj[i + 1, 2, 3]
            J_out[0, i] = zy * dz - zz * dy
            J_out[1, i] = zz * dx - zx * dz
            J_out[2, i] = zx * dy - zy * dx
            J_out[3, i] = zx
            J_out[4, i] = zy
            J_out[5, i] = zz
        else:
            for r in range(6):
                J_out[r, i] = 0.0


@numba.njit(cache=True)
def log3(R):
    """The rotation vector w with exp(w^) = R (|w| <= pi)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cos_t = min(1.0, max(-1.0, 0.5 * (tr - 1.0)))
    s0, s1, s2 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]  # 2 sin(theta) axis
    # atan2 of the sine and cosine, not acos: acos loses half the digits near 0 and pi
    theta = math.atan2(0.5 * math.sqrt(s0 * s0 + s1 * s1 + s2 * s2), cos_t)
    w = np.empty(3)
    if theta < math.pi - 1e-3:
        # theta / (2 sin theta), with its series near 0
        k = 0.5 + theta * theta / 12.0 if theta < 1e-4 else 0.5 * theta / math.sin(theta)
        w[0], w[1], w[2] = k * s0, k * s1, k * s2
        return w
    # near pi: the axis from the symmetric part (R + R^T)/2 = cos I + (1 - cos) a a^T, its signs from
    # the largest component and the skew part
    d = 1.0 - cos_t
    j = 0
    if R[1, 1] > R[j, j]:
        j = 1
    if R[2, 2] > R[j, j]:
        j = 2
    a = np.empty(3)
    a[j] = math.sqrt(max(0.0, (R[j, j] - cos_t) / d))
    for i in range(3):
        if i != j:
            a[i] = 0.5 * (R[i, j] + R[j, i]) / (d * a[j])
    if a[0] * s0 + a[1] * s1 + a[2] * s2 < 0.0:
        for i in range(3):
            a[i] = -a[i]
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    for i in range(3):
        w[i] = theta * a[i] / n
    return w


@numba.njit(cache=True)
def _error(T, J6, Tt, approach, err, J):
    """err (m,) and J (m, nq) of one configuration, m = 5 (approach) or 6 (pose); returns
    (position error m, rotation error rad, squared error) — ``IkSolver._evaluate``'s definitions."""
    e0, e1, e2 = Tt[0, 3] - T[0, 3], Tt[1, 3] - T[1, 3], Tt[2, 3] - T[2, 3]
    err[0], err[1], err[2] = e0, e1, e2
    nq = J6.shape[1]
    for i in range(nq):
        J[0, i], J[1, i], J[2, i] = J6[0, i], J6[1, i], J6[2, i]
    if approach:
        r02, r12, r22 = T[0, 2], T[1, 2], T[2, 2]
        zt0, zt1, zt2 = Tt[0, 2], Tt[1, 2], Tt[2, 2]
        c0, c1, c2 = r12 * zt2 - r22 * zt1, r22 * zt0 - r02 * zt2, r02 * zt1 - r12 * zt0
        s = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        angle = math.atan2(s, r02 * zt0 + r12 * zt1 + r22 * zt2)
        if s > 1e-12:
            k = angle / s
            w0, w1, w2 = c0 * k, c1 * k, c2 * k
        elif angle > 1.0:
            w0, w1, w2 = T[0, 0] * angle, T[1, 0] * angle, T[2, 0] * angle
        else:
            w0 = w1 = w2 = 0.0
        err[3] = T[0, 0] * w0 + T[1, 0] * w1 + T[2, 0] * w2
        err[4] = T[0, 1] * w0 + T[1, 1] * w1 + T[2, 1] * w2
        for i in range(nq):
            o0, o1, o2 = J6[3, i], J6[4, i], J6[5, i]
            J[3, i] = T[0, 0] * o0 + T[1, 0] * o1 + T[2, 0] * o2
            J[4, i] = T[0, 1] * o0 + T[1, 1] * o1 + T[2, 1] * o2
        rot = angle
    else:
        Rd = np.empty((3, 3))  # R_target @ R^T
        for r in range(3):
            for k in range(3):
                Rd[r, k] = Tt[r, 0] * T[k, 0] + Tt[r, 1] * T[k, 1] + Tt[r, 2] * T[k, 2]
        w = log3(Rd)
        err[3], err[4], err[5] = w[0], w[1], w[2]
        for i in range(nq):
            J[3, i], J[4, i], J[5, i] = J6[3, i], J6[4, i], J6[5, i]
        rot = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    cost = 0.0
    for r in range(err.shape[0]):
        cost += err[r] * err[r]
    return math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), rot, cost


@numba.njit(cache=True)
def _damped_step(J, err, lam, pinned, dq):
    """dq <- Jf^T (Jf Jf^T + lam I)^-1 err, Jf = J with the pinned joints' columns zeroed (Cholesky;
    LU if the matrix is not positive definite)."""
    m, nq = J.shape
    A = np.empty((m, m))
    for r in range(m):
        for k in range(r + 1):
            acc = 0.0
            for i in range(nq):
                if not pinned[i]:
                    acc += J[r, i] * J[k, i]
            A[r, k] = acc
            A[k, r] = acc
        A[r, r] += lam
    L = np.zeros((m, m))
    ok = True
    for r in range(m):
        for k in range(r + 1):
            acc = A[r, k]
            for i in range(k):
                acc -= L[r, i] * L[k, i]
            if r == k:
                if acc <= 0.0:
                    ok = False
                    break
                L[r, r] = math.sqrt(acc)
            else:
                L[r, k] = acc / L[k, k]
        if not ok:
            break
    if ok:
        y = np.empty(m)
        for r in range(m):
            acc = err[r]
            for i in range(r):
                acc -= L[r, i] * y[i]
            y[r] = acc / L[r, r]
        x = np.empty(m)
        for r in range(m - 1, -1, -1):
            acc = y[r]
            for i in range(r + 1, m):
                acc -= L[i, r] * x[i]
            x[r] = acc / L[r, r]
    else:
        x = np.linalg.solve(A, err)
    for i in range(nq):
        if pinned[i]:
            dq[i] = 0.0
        else:
            acc = 0.0
            for r in range(m):
                acc += J[r, i] * x[r]
            dq[i] = acc


@numba.njit(cache=True)
def lm_run(q0, lo, hi, Tt, approach, pos_tol, rot_tol, max_iter, M_joint, n_used, M_frame,
           initial_damping, max_step, stall_window, stall_ratio, q_out):
    """One seed's run (``IkSolver._solve_from``): q_out <- the final configuration; returns (position
    error m, rotation error rad, squared error, iterations)."""
    nq = q0.shape[0]
    m = 5 if approach else 6
    T = np.empty((4, 4))
    J6 = np.empty((6, nq))
    q = np.empty(nq)
    for i in range(nq):
        q[i] = min(max(q0[i], lo[i]), hi[i])
    err = np.empty(m)
    J = np.empty((m, nq))
    fk_and_jacobian(q, M_joint, n_used, M_frame, T, J6)
    pos, rot, cost = _error(T, J6, Tt, approach, err, J)
    t_err = np.empty(m)
    t_J = np.empty((m, nq))
    q_try = np.empty(nq)
    dq = np.empty(nq)
    none = np.zeros(nq, dtype=np.bool_)
    pinned = np.zeros(nq, dtype=np.bool_)
    history = np.empty(max_iter + 1)
    history[0] = cost
    lam = initial_damping
    it = 0
    while it < max_iter and not (pos <= pos_tol and rot <= rot_tol):
        it += 1
        at_limit = False
        for i in range(nq):
            if q[i] <= lo[i] + 1e-12 or q[i] >= hi[i] - 1e-12:
                at_limit = True
        if at_limit and stall_window > 0 and it > stall_window and cost > stall_ratio * history[it - stall_window]:
            break
        _damped_step(J, err, lam, none, dq)
        if at_limit:  # joints at a limit that the step pushes further out are pinned, and the step redone
            any_pinned = False
            for i in range(nq):
                pinned[i] = (q[i] <= lo[i] + 1e-12 and dq[i] < 0.0) or (q[i] >= hi[i] - 1e-12 and dq[i] > 0.0)
                any_pinned = any_pinned or pinned[i]
            if any_pinned:
                _damped_step(J, err, lam, pinned, dq)
        n = 0.0
        for i in range(nq):
            n = max(n, abs(dq[i]))
        scale = max_step / n if n > max_step else 1.0
        for i in range(nq):
            q_try[i] = min(max(q[i] + dq[i] * scale, lo[i]), hi[i])
        fk_and_jacobian(q_try, M_joint, n_used, M_frame, T, J6)
        t_pos, t_rot, t_cost = _error(T, J6, Tt, approach, t_err, t_J)
        if t_cost < cost:
            q[:] = q_try
            err[:] = t_err
            J[:, :] = t_J
            pos, rot, cost = t_pos, t_rot, t_cost
            lam = max(lam * 0.3, 1e-9)
        else:
            lam *= 10.0
            if lam > 1e4:
                break
        history[it] = cost
    q_out[:] = q
    return pos, rot, cost, it


@numba.njit(cache=True)
def lm_run_many(Q0, lo, hi, Tt, approach, pos_tol, rot_tol, max_iter, M_joint, n_used, M_frame,
                initial_damping, max_step, stall_window, stall_ratio, Q_out, errors_out, iterations_out):
    """:func:`lm_run` from each seed ``Q0[k]`` in turn, in one call (``IkSolver.solve_all``): ``Q_out[k]``
    <- its final configuration, ``errors_out[k]`` <- (position error, rotation error, squared error),
    ``iterations_out[k]`` <- its iterations. Each run is exactly the one :func:`lm_run` makes alone."""
    q = np.empty(Q0.shape[1])
    for k in range(Q0.shape[0]):
        pos, rot, cost, it = lm_run(Q0[k], lo, hi, Tt, approach, pos_tol, rot_tol, max_iter, M_joint, n_used,
                                    M_frame, initial_damping, max_step, stall_window, stall_ratio, q)
        Q_out[k, :] = q
        errors_out[k, 0], errors_out[k, 1], errors_out[k, 2] = pos, rot, cost
        iterations_out[k] = it


@numba.njit(cache=True)
def track_line(q_from, lo, hi, Tt, approach, pos_tol, rot_tol, max_iter, M_joint, n_used, M_frame,
               initial_damping, max_step, stall_window, stall_ratio, start, d, ts, max_joint_step, max_halvings,
               reach_centre, reach_bound, q_out):
    """Track the frame along ``start + t d`` for t in ``ts`` (increasing, from 0): each point solved by
    :func:`lm_run` from the last waypoint, kept if it converged and no joint moved more than
    ``max_joint_step``; a step that fails is tracked again in halves, at most ``max_halvings`` times.
    Points farther than ``reach_bound`` from ``reach_centre`` fail without a run (``IkSolver.solve``'s
    out-of-reach test). ``Tt``'s rotation is the target's; its translation is overwritten.
    q_out (capacity, nq) <- the waypoints, q_from first; returns their number, or -1 where tracking fails
    (``IkSolver.track_line``, which documents the order of the halved steps)."""
    nq = q_from.shape[0]
    q_out[0, :] = q_from
    count = 1
    T = Tt.copy()
    q = np.empty(nq)
    stack_t0 = np.empty(64)
    stack_t1 = np.empty(64)
    stack_depth = np.empty(64, dtype=np.int64)
    for k in range(ts.shape[0] - 1):
        stack_t0[0], stack_t1[0], stack_depth[0] = ts[k], ts[k + 1], 0
        top = 1
        while top > 0:
            top -= 1
            t0, t1, depth = stack_t0[top], stack_t1[top], stack_depth[top]
            ok = False
            r2 = 0.0
            for c in range(3):
                T[c, 3] = start[c] + t1 * d[c]
                r2 += (T[c, 3] - reach_centre[c]) ** 2
            if math.sqrt(r2) <= reach_bound:
                pos, rot, _cost, _it = lm_run(q_out[count - 1], lo, hi, T, approach, pos_tol, rot_tol, max_iter,
                                            M_joint, n_used, M_frame, initial_damping, max_step, stall_window,
                                            stall_ratio, q)
                if pos <= pos_tol and rot <= rot_tol:
                    jump = 0.0
                    for i in range(nq):
                        jump = max(jump, abs(q[i] - q_out[count - 1, i]))
                    ok = jump <= max_joint_step
            if ok:
                if count >= q_out.shape[0]:
                    return -1
                q_out[count, :] = q
                count += 1
                continue
            if depth >= max_halvings or top + 2 > stack_t0.shape[0]:
                return -1
            mid = 0.5 * (t0 + t1)
            stack_t0[top], stack_t1[top], stack_depth[top] = mid, t1, depth + 1  # the second half, after
            stack_t0[top + 1], stack_t1[top + 1], stack_depth[top + 1] = t0, mid, depth + 1
            top += 2
    return count
