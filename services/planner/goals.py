"""Goals from an apple pose: IK for tool_frame at the grasp and at a pre-grasp backed off along the
approach axis (tool z). The rotation about the approach axis is left free (a 5-D task), several
seeds are tried, and every solution respects the joint limits.

``common/ik.py`` was not there when this was written; this is a damped least-squares solver on the
shared pinocchio model (``common/robot.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin
from pomona.common import robot as robot_lib
from pomona.common import robot_description as rd

LOWER = rd.lower_limits_rad()
UPPER = rd.upper_limits_rad()


@dataclass(frozen=True)
class IkTarget:
    """tool_frame position and approach axis (tool z), in base_link."""

    position_base_m: np.ndarray
    approach_base: np.ndarray  # unit vector


@lru_cache(maxsize=1)
def _model() -> tuple[pin.Model, int]:
    m = robot_lib.build_model()
    return m, m.getFrameId(robot_lib.TOOL_FRAME)


class IkSolver:
    """Not thread-safe (one pinocchio Data)."""

    def __init__(self, tol_m: float = 5e-4, tol_rad: float = 5e-3, max_iter: int = 60) -> None:
        self.model, self.fid = _model()
        self.data = self.model.createData()
        self.tol_m, self.tol_rad, self.max_iter = tol_m, tol_rad, max_iter

    def tool_pose(self, q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.fid]

    def solve(self, target: IkTarget, seed: np.ndarray, max_iter: int | None = None) -> np.ndarray | None:
        q = np.clip(np.asarray(seed, float).copy(), LOWER, UPPER)
        z_des = target.approach_base / np.linalg.norm(target.approach_base)
        lam2 = 1e-4
        for it in range(max_iter or self.max_iter):
            pin.computeJointJacobians(self.model, self.data, q)
            pin.updateFramePlacements(self.model, self.data)
            oMf = self.data.oMf[self.fid]
            z = oMf.rotation[:, 2]
            e_pos = target.position_base_m - oMf.translation
            e_rot = np.cross(z, z_des)
            err = float(np.linalg.norm(e_pos))
            if err < self.tol_m and np.linalg.norm(e_rot) < self.tol_rad and z @ z_des > 0:
                return q
            if it == 25 and err > 0.05:  # not converging from this seed (stuck at a limit or out of reach)
                return None
            if z @ z_des < 0:  # pointing away: push hard on an arbitrary perpendicular axis
                e_rot = np.cross(z, z_des) + np.cross(z, np.cross(z, np.array([1.0, 0.3, 0.1])))
            J = pin.getFrameJacobian(self.model, self.data, self.fid, pin.LOCAL_WORLD_ALIGNED)
            P = np.eye(3) - np.outer(z, z)
            A = np.vstack([J[:3], P @ J[3:]])
            e = np.concatenate([e_pos, e_rot])
            dq = A.T @ np.linalg.solve(A @ A.T + lam2 * np.eye(6), e)
            n = np.linalg.norm(dq)
            if n > 0.5:
                dq *= 0.5 / n
            q = np.clip(q + dq, LOWER, UPPER)
        return None


SHOULDER_BASE_M = np.array([0.0, -0.03, 0.24325])  # joint_2 at q = 0 (joint_1 turns it about z)


def out_of_reach(target: IkTarget, margin_m: float = 0.02) -> bool:
    """True when tool_frame cannot get there at all (farther than the reach from the shoulder axis)."""
    p = target.position_base_m
    horizontal = max(0.0, float(np.hypot(p[0], p[1])) - 0.03)
    return float(np.hypot(horizontal, p[2] - SHOULDER_BASE_M[2])) > rd.REACH_M + margin_m


def pregrasp_target(grasp: IkTarget, backoff_m: float) -> IkTarget:
    return IkTarget(grasp.position_base_m - backoff_m * grasp.approach_base, grasp.approach_base)


def solve_many(solver: IkSolver, target: IkTarget, seeds: list[np.ndarray], dedupe_rad: float = 0.05
               ) -> list[np.ndarray]:
    """Distinct IK solutions from every seed."""
    out: list[np.ndarray] = []
    for s in seeds:
        q = solver.solve(target, s)
        if q is not None and all(np.max(np.abs(q - o)) > dedupe_rad for o in out):
            out.append(q)
    return out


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


def default_seeds(start: np.ndarray, rng: np.random.Generator, n_random: int) -> list[np.ndarray]:
    seeds = [np.asarray(start, float), np.array(rd.NAMED_POSES["home"])]
    seeds += [rng.uniform(LOWER * 0.9, UPPER * 0.9) for _ in range(n_random)]
    return seeds
