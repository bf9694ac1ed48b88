"""Ground truth "is this apple reachable?" (the rule of docs/SCENES.md).

An apple is reachable when, for at least one approach direction ``d`` of
:func:`approach_directions` (the direction from the start pose's ``tool_frame`` to the apple
centre, and that direction tilted by +-20 degrees in elevation and azimuth):

1. IK (``common/ik.py``, mode ``approach``: tool_frame at the apple centre, its z along ``d``,
   roll free) converges within the joint limits, and so does IK for the pre-grasp, backed off
   ``PREGRASP_M`` along ``-d`` (seeded from the grasp solution);
2. with the gripper open, the arm at the grasp, at the pre-grasp and at ``N_APPROACH_SAMPLES``
   configurations interpolated (in joint space) between them touches no hard obstacle in the
   twin (branch, trunk, pole, wire, ground, platform, box, or itself). Leaves, petioles and
   other apples are soft and do not count; the target apple itself is ignored.

With ``clearance_m > 0`` the same test asks for that much room: a hard obstacle nearer than
``clearance_m`` to the arm (MuJoCo's contact margin on the robot's geoms) counts as touching. The
reachable apples of the ground truth are those of clearance 0; the clearance is for measuring how
much of a planner's refusals lie in apples that can be picked only by grazing a branch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.ik import IkProblem, IkSolver
from pomona.common.robot import Gen3Lite

from .world import World

PREGRASP_M = 0.10
N_APPROACH_SAMPLES = 4
TILT_RAD = math.radians(20.0)


@dataclass(frozen=True)
class Reach:
    apple_id: int
    reachable: bool
    reason: str  # "" | no_ik | collision
    q_grasp_rad: np.ndarray | None = None
    approach_world: np.ndarray | None = None
    q_pregrasp_rad: np.ndarray | None = None


def approach_directions(tool_start_world: np.ndarray, apple_world: np.ndarray,
                        shoulder_world: np.ndarray | None = None) -> list[np.ndarray]:
    d0 = apple_world - tool_start_world
    d0 = d0 / np.linalg.norm(d0)
    horiz = np.cross(d0, [0.0, 0.0, 1.0])
    if np.linalg.norm(horiz) < 1e-6:
        horiz = np.array([1.0, 0.0, 0.0])
    horiz /= np.linalg.norm(horiz)
    up = np.cross(horiz, d0)
    out = [d0]
    for axis in (horiz, up):
        for s in (1.0, -1.0):
            out.append(frames.axis_angle_to_matrix(axis, s * TILT_RAD) @ d0)
    if shoulder_world is not None:  # radially out from the shoulder, and that direction levelled
        r = apple_world - shoulder_world
        out.append(r / np.linalg.norm(r))
        r[2] = 0.0
        if np.linalg.norm(r) > 1e-6:
            out.append(r / np.linalg.norm(r))
    return out


class ReachabilityChecker:
    def __init__(self, world: World, solver: IkSolver | None = None, clearance_m: float = 0.0) -> None:
        if not (math.isfinite(clearance_m) and 0.0 <= clearance_m <= 0.05):
            raise ValueError(f"clearance_m must be in [0, 0.05] m, got {clearance_m!r}")
        self.clearance_m = float(clearance_m)
        self.world = world
        self.solver = solver or IkSolver(Gen3Lite())
        self.T_world_base = world.world_from_base()
        self.T_base_world = frames.invert(self.T_world_base)
        self.q_start = np.asarray(world.scene.station.start_joints_rad, float)
        robot = self.solver.robot
        self.tool_start_world = (self.T_world_base @ robot.fk(self.q_start))[:3, 3]
        shoulder_b = np.array([0.0, 0.0, rd.ARM_JOINTS[0].xyz[2] + rd.ARM_JOINTS[1].xyz[2]])
        self.shoulder_world = frames.transform_points(self.T_world_base, shoulder_b[None])[0]
        self.hard = world.built.geoms.hard

    def _ik(self, pos_world: np.ndarray, d_world: np.ndarray, seeds: list[np.ndarray],
            closing_world: np.ndarray | None = None):
        """IK for tool_frame at ``pos_world`` approaching along ``d_world``; with ``closing_world``
        the fingers close along it (tool x = gripper y), otherwise the roll is free."""
        kw = {"position_tol_m": 5e-4, "rotation_tol_rad": 5e-3, "max_iterations": 60, "max_seeds": 6}
        if closing_world is None:
            p_b = frames.transform_points(self.T_base_world, pos_world[None])[0]
            d_b = self.T_base_world[:3, :3] @ d_world
            prob = IkProblem.from_position_and_axis(p_b, d_b, **kw)
        else:
            T = frames.make_transform(frames.frame_from_z_axis(d_world, closing_world), pos_world)
            prob = IkProblem.from_world(T, self.T_world_base, **kw)
        return self.solver.solve(prob, seeds, rng=0)

    def _collision_free(self, q: np.ndarray, apple_id: int) -> bool:
        """No hard obstacle touches the arm at ``q``, or comes nearer than ``clearance_m``
        (the robot's contact margins are set to it for the duration of ``check``)."""
        w = self.world
        w.set_arm(q)
        for c in w.contacts():
            if w.built.geoms.apple_id[c.other_geom] == apple_id:
                continue
            if self.hard[c.other_geom]:  # (reported contacts are within the margin)
                return False
        return True

    def check(self, apple_id: int) -> Reach:
        w = self.world
        c = w.apple_centre(apple_id)
        saved_q, saved_width = w.q_rad, w.gripper_width_m
        robot = w.built.geoms.is_robot
        saved_margin = w.model.geom_margin[robot].copy()
        w.model.geom_margin[robot] = self.clearance_m
        w.set_gripper_width(rd.GRIPPER_OPEN_WIDTH_M)
        reason = "no_ik"
        try:
            for d in approach_directions(self.tool_start_world, c, self.shoulder_world):
                horizontal = np.cross([0.0, 0.0, 1.0], d)
                rolls = [horizontal, -horizontal, None] if np.linalg.norm(horizontal) > 1e-6 else [None]
                for closing in rolls:  # fingers closing horizontally first (clear of the twig above)
                    g = self._ik(c, d, [self.q_start, np.asarray(rd.NAMED_POSES["home"])], closing)
                    if not g.success:
                        continue
                    pre = self._ik(c - PREGRASP_M * d, d, [g.q], closing)
                    if not pre.success:
                        continue
                    reason = "collision"
                    samples = [pre.q + (g.q - pre.q) * t for t in np.linspace(0.0, 1.0, N_APPROACH_SAMPLES + 2)]
                    if all(self._collision_free(q, apple_id) for q in samples):
                        return Reach(apple_id, True, "", g.q, d, pre.q)
            return Reach(apple_id, False, reason)
        finally:
            w.model.geom_margin[robot] = saved_margin
            w.set_gripper_width(saved_width)
            w.set_arm(saved_q)

    def check_all(self) -> dict[int, Reach]:
        return {a.apple_id: self.check(a.apple_id) for a in self.world.scene.apples}
