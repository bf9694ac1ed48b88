"""The planner's pure core: a ``PlanProblem`` (request + scene + config) is built first, then solved.

``Planner.solve`` returns the timed segments or raises ``PlanFailure`` carrying the PlanError and the
problem. Per (scene, target, held apple) checkers and validators are cached.

Goals are ranked by the time the move there costs (the rest-to-rest straight joint-space move under the
velocity and acceleration limits, ``timing.edge_duration_s``), and the fastest one reachable by a direct
edge is taken before any OMPL call. The box drop is any point over the box opening with the tool up to
``box_max_tilt_deg`` from straight down. A box (or joints/pose) move names the held apple, or the planner
infers it (``infer_held_apple``); a start that collides only with apples or within the padding is left
along a short, relaxed-checked and validated edge (``_escape``) instead of refused.

Apples other than the target are hard spheres, except its cluster mates (``cluster_gap_m``). Only when a
request finds nothing that way (an apple: after the tight pass) is it searched once more with the apples
within ``brush_gap_m`` of the target (or the held apple) soft too (``brush_apples``, the last resort:
the twin counts apple contact as soft, and a real gripper brushes the fruit around the one it picks);
the plan's info has ``brush`` then.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pomona.common import frames
from pomona.common import ik as ik_lib
from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory, PlanError, PlanRequest
from pomona.services.planner import timing, topp
from pomona.services.planner.cartesian import straight_line
from pomona.services.planner.checker import CheckerConfig, CollisionChecker
from pomona.services.planner.goals import (
    IkSolver,
    IkTarget,
    approach_axes,
    default_seeds,
    level_rolls,
    out_of_reach,
    pregrasp_target,
    roll_variants,
    solve_many,
)
from pomona.services.planner.ompl_planner import PlanningFailed, plan_joint_path
from pomona.services.planner.scene import SHOULDER_CENTRE_BASE_M, PlanningScene, SceneConfig
from pomona.services.planner.soft_cost import leaf_cost, leaf_costs, line_leaf_voxels
from pomona.services.planner.validator import TrajectoryValidator

# the failures that the last resort with the other apples soft (PlannerConfig.brush_apples) may undo
BRUSH_RETRIED = (PlanError.START_IN_COLLISION, PlanError.GOAL_IN_COLLISION, PlanError.NO_PATH)
LOWER_J1, UPPER_J1 = float(rd.lower_limits_rad()[0]), float(rd.upper_limits_rad()[0])


@dataclass(frozen=True)
class PlannerConfig:
    backoff_m: float = 0.10  # pre-grasp distance from the grasp along -approach
    approach_cone_deg: float = 30.0  # if the given approach axis fails, try axes tilted up to this
    # the tight pass's last-resort axes: the two extra axes (start tool -> apple, shoulder -> apple) tilted
    # by this much up, down and sideways, then the shoulder's axis levelled (the twin's reachability tries those)
    extra_tilt_deg: float = 20.0
    # apples this close to the target (surface gap) are soft while that apple is harvested (to pre-grasp,
    # approach, retreat, and to the box holding it): the open fingers (an 18.5 cm envelope) and the wrist
    # cannot reach into a cluster without brushing them; every other apple stays a hard sphere. The twin
    # counts apple contacts as soft too. 8 cm rather than 5 cm: 89.4 % instead of 86.5 % of the reachable
    # apples planned on seeds 1000-1014, plans with a soft contact 100 instead of 98 (docs/BENCHMARKS.md)
    cluster_gap_m: float = 0.08
    embedded_min_points: int = 5  # this many hard points inside 0.8 x the target's radius: refuse it
    free_roll_penalty_s: float = 1.0  # prefer fingers closing level (clear of the twig above the apple)
    leaf_weight_s: float = 0.25  # soft cost: a leaf voxel at a pre-grasp counts like this much motion time
    n_ik_random_seeds: int = 12
    simplify: bool = True  # shorten OMPL paths (shortcuts, pulled taut; off for the thesis baseline)
    # the planner's tree step (rad, joint-space distance; None: OMPL's default, a fifth of the space's extent,
    # 2.55 rad here): 1.0 took 0.80x the time on the 98 OMPL plans of seeds 1000-1029 and planned 1026/16,
    # which the default could not in 5 s (docs/BENCHMARKS.md, Planner, session 26)
    ompl_range_rad: float | None = 1.0
    direct_first: bool = True  # try the straight joint-space edge before calling OMPL
    timing: str = "optimal"  # optimal (per-edge optimal / TOPP-RA) | trapezoid (thesis baseline)
    topp_engine: str = "pomona"  # TOPP-RA by services/planner/topp.py, or "toppra" (the package; same result, slower)
    validate: bool = True
    validator_resolution_m: float = 0.004
    checker: CheckerConfig = field(default_factory=CheckerConfig)
    # the drop over the collection box: the held apple's centre anywhere over the opening (kept this far
    # inside the inner walls beyond its radius), its bottom this far above the wall tops, its centre at
    # most box_drop_max_m above the floor (the twin places an apple released < 0.6 m above it), the
    # tool's z axis within box_max_tilt_deg of straight down; the fastest free one is taken
    box_margin_m: float = 0.01
    box_clear_m: float = 0.03
    box_drop_max_m: float = 0.45
    box_max_tilt_deg: float = 60.0
    # a non-apple move whose start collides only with apples (soft in the twin) or only within the
    # padding (e.g. the end of a validated retreat after the scene changed) first steps out along a short
    # straight edge checked with the apples soft and this padding (then validated), instead of refusing
    escape_pad_m: float = 0.003
    # padding of the second, denser check of an approach or retreat line that the padded check refused
    line_pad_m: float = 0.003
    # the tight pass (see Planner._apple_paths), run only for an apple the usual search cannot plan: the
    # dense line check on hard voxels of this size (None: the scene's 1 cm), which reach less far beyond
    # their points; approach lines tracked in halved steps this many times where a joint turns fast; and
    # the last-resort approach axes (extra_tilt_deg)
    tight_pass: bool = True
    line_voxel_m: float | None = 0.005
    line_max_halvings: int = 3
    # and in the tight pass: each pre-grasp branch also at this many rolls (joint_6 turned; 0: only its own),
    # and this many fresh random IK seeds per tilted axis instead of 3 (a few can miss a whole family of
    # solutions, e.g. the other side of the shoulder: seed 1002, apple 30)
    tight_rolls: int = 8
    tight_random_seeds: int = 12
    escape_steps_m: tuple[float, ...] = (0.02, 0.04, 0.07, 0.10)
    # the last resort, after the tight pass (or, for the other moves, the usual search) found nothing: the
    # apples whose surface is within brush_gap_m of the target's (or the held one's) soft too, as the twin
    # counts every apple (an apple touched is not a collision; branches, wires, poles are): an apple that
    # the wrist or the fingers can reach only by brushing its neighbours is picked, and the move to the box
    # from among them is planned; the apples farther away stay hard, so the arm does not sweep through the
    # canopy. The plan's info says so (``brush``); with brush_apples off such requests are refused
    brush_apples: bool = True
    brush_gap_m: float = 0.25  # about tool_frame (at the apple centre) back to joint_5: the fingers, gripper, upper wrist

    def __post_init__(self) -> None:
        if self.timing not in ("optimal", "trapezoid"):
            raise ValueError(f"timing: expected 'optimal' or 'trapezoid', got {self.timing!r}")
        if not (isinstance(self.tight_rolls, int) and (self.tight_rolls == 0 or 2 <= self.tight_rolls <= 64)):
            raise ValueError(f"tight_rolls: expected 0 or an int in [2, 64], got {self.tight_rolls!r}")
        if not (isinstance(self.tight_random_seeds, int) and self.tight_random_seeds >= 0):
            raise ValueError(f"tight_random_seeds: expected an int >= 0, got {self.tight_random_seeds!r}")
        if self.ompl_range_rad is not None and not (np.isfinite(self.ompl_range_rad) and self.ompl_range_rad > 0):
            raise ValueError(f"ompl_range_rad: expected None or a positive joint-space distance (rad), "
                             f"got {self.ompl_range_rad!r}")
        if not (np.isfinite(self.brush_gap_m) and self.brush_gap_m >= self.cluster_gap_m):
            raise ValueError(f"brush_gap_m: expected a gap (m) of at least cluster_gap_m = {self.cluster_gap_m}, "
                             f"got {self.brush_gap_m!r}")
        if self.topp_engine not in timing.ENGINES:
            raise ValueError(f"topp_engine: expected one of {timing.ENGINES}, got {self.topp_engine!r}")


class PlanFailure(Exception):  # noqa: N818 (the reply field is "error"; this is the failure)
    def __init__(self, error: PlanError, message: str, problem: object = None) -> None:
        super().__init__(f"{error.value}: {message}")
        self.error = error
        self.message = message
        self.problem = problem


@dataclass(frozen=True)
class PlanProblem:
    request: PlanRequest
    scene: PlanningScene
    config: PlannerConfig


@dataclass
class PlanResult:
    segments: list[JointTrajectory]
    timings_ms: dict[str, float]
    info: dict[str, float]


def build_problem(request: PlanRequest, scene: PlanningScene, config: PlannerConfig) -> PlanProblem:
    """Validate a request against the scene (raises PlanFailure INVALID_REQUEST)."""
    if not np.all(np.isfinite(request.start_rad)):
        raise PlanFailure(PlanError.INVALID_REQUEST, "start_rad must be finite", request)
    if request.target_kind == "apple" and request.apple_id not in scene.apples:
        raise PlanFailure(PlanError.INVALID_REQUEST,
                          f"apple_id {request.apple_id} is not in the planning scene (has {sorted(scene.apples)})",
                          request)
    if request.target_kind == "joints" and request.joints_rad is not None and not np.all(
            np.isfinite(request.joints_rad)):
        raise PlanFailure(PlanError.INVALID_REQUEST, "joints_rad must be finite", request)
    from pomona.services.planner.ompl_planner import PLANNERS
    if request.planner not in PLANNERS:
        raise PlanFailure(PlanError.INVALID_REQUEST,
                          f"unknown planner {request.planner!r}; expected one of {sorted(PLANNERS)}", request)
    return PlanProblem(request, scene, config)


class Planner:
    """Holds caches for one scene; not thread-safe (the service serialises requests)."""

    def __init__(self, scene: PlanningScene, config: PlannerConfig | None = None) -> None:
        self.scene = scene
        self.config = config or PlannerConfig()
        self.ik = IkSolver()
        self._checkers: dict[tuple[int | None, float, bool, bool, float | None, float | None], CollisionChecker] = {}
        self._validators: dict[tuple[int | None, float, tuple[int, ...]], TrajectoryValidator] = {}
        self._relaxed: dict[tuple[int | None, float], CollisionChecker] = {}

    def warm_up(self) -> float:
        """Load (or compile) the compiled loops now: the IK's, the free-space certificate's and the
        validator's, so that the first plan request does not pay for them (seconds, once per process);
        returns the seconds."""
        t0 = time.perf_counter()
        ik_lib.warm_up()
        topp.warm_up()
        home = np.array(rd.NAMED_POSES["home"])
        chk = self.checker(None)
        chk.in_collision(home)
        chk.path_free(np.stack([home, home + 0.01]))
        if self.config.validate:
            self.validator(None).validate(timing.time_linear(np.stack([home, home + 0.01]), 1.0, "warm_up"))
        return time.perf_counter() - t0

    def cluster_mates(self, apple_id: int, gap_m: float | None = None) -> tuple[int, ...]:
        """Apples whose surface is within ``gap_m`` (default ``cluster_gap_m``) of this one's."""
        a = self.scene.apples[apple_id]
        gap = self.config.cluster_gap_m if gap_m is None else gap_m
        return tuple(sorted(
            b.apple_id for b in self.scene.apples.values() if b.apple_id != apple_id
            and np.linalg.norm(b.centre_base_m - a.centre_base_m) - a.radius_m - b.radius_m < gap))

    def checker(self, target: int | None, held_r: float = 0.0, cluster_soft: bool = False,
                pad_m: float | None = None, voxel_m: float | None = None, brush: bool = False) -> CollisionChecker:
        """The checker leaving out ``target`` (and, with ``cluster_soft``, the apples touching it; with
        ``brush``, the apples within ``brush_gap_m`` of it: see ``soft_apples``); with ``pad_m``, that padding
        (and a validator margin of a third of it) instead of the configured one; with ``voxel_m``, hard
        voxels of that size instead of the scene's."""
        key = (target, held_r, cluster_soft and not brush, brush, pad_m, voxel_m)
        if key not in self._checkers:
            cfg = self._checker_config(held_r, pad_m, voxel_m)
            if pad_m is not None and voxel_m is None:  # same obstacles as the configured padding's: share them
                self._checkers[key] = self.checker(target, held_r, cluster_soft, brush=brush).with_config(cfg)
            else:
                self._checkers[key] = CollisionChecker(self.scene, target, cfg,
                                                       self.soft_apples(target, cluster_soft, brush))
        return self._checkers[key]

    def soft_apples(self, target: int | None, cluster_soft: bool, brush: bool) -> tuple[int, ...]:
        """The apples left out of the hard obstacles besides ``target``: with ``brush``, those within
        ``brush_gap_m`` of it; with ``cluster_soft``, its cluster mates (``cluster_gap_m``); else none."""
        if target is None:
            return ()
        if brush:
            return self.cluster_mates(target, self.config.brush_gap_m)
        return self.cluster_mates(target) if cluster_soft else ()

    def validator(self, target: int | None, held_r: float = 0.0, soft: tuple[int, ...] = ()) -> TrajectoryValidator:
        key = (target, held_r, soft)
        if key not in self._validators:
            self._validators[key] = TrajectoryValidator(self.scene, target, held_r,
                                                        self.config.validator_resolution_m, soft)
        return self._validators[key]

    def prepare(self, apple_ids: list[int] | None = None) -> float:
        """Build the checkers and validators for the apples in reach (target, and target held) ahead of
        the queries; returns the time it took (ms). Planning works without it (they are built lazily)."""
        t0 = time.perf_counter()
        ids = list(self.scene.apples) if apple_ids is None else apple_ids
        for aid in ids:
            a = self.scene.apples[aid]
            g = IkTarget(a.centre_base_m, a.approach_base)
            if out_of_reach(g, margin_m=0.1):
                continue
            self.checker(aid, cluster_soft=True)
            self.checker(aid, round(a.radius_m, 4), cluster_soft=True)
            if self.config.validate:
                self.validator(aid, 0.0, self.cluster_mates(aid))
                self.validator(aid, round(a.radius_m, 4), self.cluster_mates(aid))
        return (time.perf_counter() - t0) * 1e3

    @property
    def n_checks(self) -> int:
        return sum(c.n_checks for c in (*self._checkers.values(), *self._relaxed.values()))

    @property
    def check_time_s(self) -> float:
        return sum(c.check_time_s for c in (*self._checkers.values(), *self._relaxed.values()))

    def _checker_config(self, held_r: float, pad_m: float | None, voxel_m: float | None = None) -> CheckerConfig:
        """The configured checker settings with a held apple of ``held_r``; with ``pad_m``, that padding
        (and a validator margin of at most a third of it); with ``voxel_m``, that voxel size."""
        over: dict[str, float | None] = {"attached_radius_m": held_r}
        if pad_m is not None:
            over.update(pad_m=pad_m, validator_margin_m=min(self.config.checker.validator_margin_m, pad_m / 3))
        if voxel_m is not None:
            over["voxel_m"] = voxel_m
        return CheckerConfig(**{**self.config.checker.__dict__, **over})

    def relaxed_checker(self, target: int | None, held_r: float) -> CollisionChecker:
        """Every apple soft (left out) and the padding cut to ``escape_pad_m``: for stepping out of a
        start that collides only with apples or within the padding (see ``PlannerConfig``)."""
        key = (target, held_r)
        if key not in self._relaxed:
            cfg = self._checker_config(held_r, self.config.escape_pad_m)
            soft = tuple(sorted(a for a in self.scene.apples if a != target))
            self._relaxed[key] = CollisionChecker(self.scene, target, cfg, soft)
        return self._relaxed[key]

    def infer_held_apple(self, q: np.ndarray, held_r: float) -> int | None:
        """The scene apple that the gripper at ``q`` holds (a request that names no apple but holds one):
        one of about that radius ahead of tool_frame on its z axis, between the tool (perceived in the
        gripper) and ``backoff_m`` + 5 cm (where it hung before the retreat); the nearest to that axis."""
        T = self.ik.solver.robot.fk(np.asarray(q, float))
        p, z = T[:3, 3], T[:3, 2]
        best, best_lat = None, 0.03
        for a in self.scene.apples.values():
            v = a.centre_base_m - p
            along = float(v @ z)
            lat = float(np.linalg.norm(v - along * z))
            if -0.03 <= along <= self.config.backoff_m + 0.05 and abs(a.radius_m - held_r) <= 0.015 and lat < best_lat:
                best, best_lat = a.apple_id, lat
        return best

    def _escape(self, q0: np.ndarray, target: int | None, held_r: float, chk: CollisionChecker,
                info: dict[str, float]) -> tuple[CollisionChecker, np.ndarray] | None:
        """A short straight edge from a start that collides only with apples or within the padding to a
        configuration free under ``chk``: tool_frame backed off along its z axis, lifted, or both, by
        the shortest of ``escape_steps_m`` that works. None if the start collides at the relaxed check."""
        relaxed = self.relaxed_checker(target, held_r)
        if relaxed.in_collision(q0):
            return None
        T = self.ik.solver.robot.fk(q0)
        p, z = T[:3, 3], T[:3, 2]
        up = np.linalg.inv(np.asarray(self.scene.config.base_pose_world))[:3, :3] @ np.array([0.0, 0.0, 1.0])
        dirs = [-z, up, (up - z) / max(float(np.linalg.norm(up - z)), 1e-9)]
        for dist in self.config.escape_steps_m:
            for d in dirs:
                q1 = self.ik.solve(IkTarget(p + dist * d, z), q0, max_iter=30)
                if q1 is None or np.max(np.abs(q1 - q0)) > 0.6 or chk.in_collision(q1):
                    continue
                if relaxed.edge_free(q0, q1):
                    info["escape_m"] = float(dist)
                    return relaxed, q1
        return None

    # ------------------------------------------------------------------ the drop over the box
    def _box_nominal(self) -> IkTarget:
        T_base_world = np.linalg.inv(np.asarray(self.scene.config.base_pose_world))
        p = T_base_world[:3, :3] @ np.array(self.scene.config.box_drop_world_m) + T_base_world[:3, 3]
        return IkTarget(p, T_base_world[:3, :3] @ np.array([0.0, 0.0, -1.0]))

    def _box_goals(self, q0: np.ndarray, held_r: float, seeds: list[np.ndarray]) -> list[np.ndarray]:
        """IK solutions that hold the apple (at tool_frame) over the box opening: drop points over the
        opening (the one nearest to where turning joint_1 alone would bring the tool, and a grid), the
        tool straight down or tilted towards its current direction by up to ``box_max_tilt_deg``; seeded
        from the start, that joint_1-turned start and home. Plus the nominal drop point straight down
        from every seed (and, if nothing at all, tilted up to 30 deg)."""
        cfg = self.config
        T_bw = np.linalg.inv(np.asarray(self.scene.config.base_pose_world))
        R_bw, t_bw = T_bw[:3, :3], T_bw[:3, 3]
        down = R_bw @ np.array([0.0, 0.0, -1.0])
        nominal = self._box_nominal()
        out: list[np.ndarray] = []
        opening = box_opening(self.scene.config)
        if opening is not None:
            (bx, by, bz), ix, iy, h = opening
            ax = max(0.0, ix - held_r - cfg.box_margin_m)
            ay = max(0.0, iy - held_r - cfg.box_margin_m)
            zmin, zmax = bz + h + held_r + cfg.box_clear_m, bz + cfg.box_drop_max_m
            T0 = self.ik.solver.robot.fk(q0)
            p0, z0 = T0[:3, 3], T0[:3, 2]
            c_base = R_bw @ np.array([bx, by, bz]) + t_bw
            turn = float(np.arctan2(c_base[1], c_base[0]) - np.arctan2(p0[1], p0[0]))
            turn = (turn + np.pi) % (2 * np.pi) - np.pi
            q_turn = q0.copy()  # the shorter turn within the joint limit (else as far as the limit allows)
            turns = [c for c in (turn, turn - 2 * np.pi, turn + 2 * np.pi) if LOWER_J1 <= q0[0] + c <= UPPER_J1]
            q_turn[0] = q0[0] + turns[0] if turns else float(np.clip(q0[0] + turn, LOWER_J1, UPPER_J1))
            Rz = frames.rot_z(q_turn[0] - q0[0])
            p_turn_world = R_bw.T @ (Rz @ p0 - t_bw)
            z_turn = Rz @ z0
            near = np.array([np.clip(p_turn_world[0], bx - ax, bx + ax), np.clip(p_turn_world[1], by - ay, by + ay),
                             np.clip(p_turn_world[2], zmin, max(zmin, zmax))])
            pts_world = [near] + [np.array([bx + sx * ax, by + sy * ay, zz])
                                  for zz in sorted({zmin, float(near[2])})
                                  for sx, sy in ((0, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))]
            axes = [down, _clamp_to_cone(z_turn, down, np.radians(cfg.box_max_tilt_deg))]
            near_seeds = [q_turn, q0, seeds[1]]  # seeds[1]: home
            for pw in pts_world:
                pb = R_bw @ pw + t_bw
                for axis in axes:
                    out += solve_many(self.ik, IkTarget(pb, axis), near_seeds, max_solutions=2)
        out += solve_many(self.ik, nominal, seeds)  # straight down at the nominal point, from every seed
        if not out:  # drop tilted up to 30 deg from straight down
            for axis in approach_axes(nominal.approach_base, 30.0)[1:]:
                out = solve_many(self.ik, IkTarget(nominal.position_base_m, axis), seeds)
                if out:
                    break
        return out

    # ------------------------------------------------------------------ the free-space move
    def _free_path(self, checker: CollisionChecker, q0: np.ndarray, q1: np.ndarray, problem: PlanProblem,
                   info: dict[str, float], deadline: float, try_direct: bool = True) -> np.ndarray:
        cfg, req = problem.config, problem.request
        if try_direct and cfg.direct_first and checker.edge_free(q0, q1):
            info["direct"] = info.get("direct", 0) + 1
            return np.stack([q0, q1])
        if cfg.direct_first:  # one via point (two straight edges) before OMPL: fast paths, no RRT detour
            via = self._via_path(checker, q0, q1, req.speed_scale)
            if via is not None:
                info["via"] = info.get("via", 0) + 1
                return via
        left = deadline - time.perf_counter()
        if left <= 0:
            raise PlanFailure(PlanError.TIMEOUT, "no time left for OMPL", problem)
        try:
            res = plan_joint_path(checker, q0, q1, req.planner, left, cfg.simplify,
                                  seed=zlib.crc32(req.request_id.encode()) % 100000, problem=problem,
                                  range_rad=cfg.ompl_range_rad)
        except PlanningFailed as exc:
            raise PlanFailure(PlanError.TIMEOUT if exc.timeout else PlanError.NO_PATH, str(exc), problem) from exc
        info["ompl"] = info.get("ompl", 0) + 1
        info["ompl_solve_ms"] = info.get("ompl_solve_ms", 0.0) + res.solve_ms
        info["ompl_waypoints"] = float(len(res.path))
        info["simplify_rejected"] = info.get("simplify_rejected", 0) + int(res.simplify_rejected)
        return res.path

    @staticmethod
    def _via_path(checker: CollisionChecker, q0: np.ndarray, q1: np.ndarray, speed_scale: float) -> np.ndarray | None:
        """q0 -> v -> q1 for the fastest free via point v among a few cheap ones: the shoulder and elbow
        (joints 2, 3) raised halfway to home while the others move halfway, the wrist or the base turned
        first, or home itself; None if every one is blocked."""
        home = np.array(rd.NAMED_POSES["home"])
        mid = (q0 + q1) / 2
        cands = []
        for w in (0.5, 1.0):
            v = mid.copy()
            v[1:3] = (1 - w) * mid[1:3] + w * home[1:3]
            cands.append(v)
        for first in ((0,), (3, 4, 5), (0, 3, 4, 5)):  # these joints move first, the rest second
            v = q0.copy()
            v[list(first)] = q1[list(first)]
            cands.append(v)
        cands.append(home)
        cands.sort(key=lambda v: timing.edge_duration_s(q0, v, speed_scale) + timing.edge_duration_s(v, q1, speed_scale))
        for v in cands:
            path = np.stack([q0, v, q1])
            if checker.path_free(path):
                return path
        return None

    def _time(self, checker: CollisionChecker, path: np.ndarray, label: str, problem: PlanProblem,
              info: dict[str, float]) -> JointTrajectory:
        """The fastest valid timing: rest-to-rest edges (exactly on the checked path; time-optimal for
        a single straight edge) or TOPP-RA along a spline (re-checked: it leaves the polyline)."""
        s = problem.request.speed_scale
        linear = timing.time_linear(path, s, label)
        if problem.config.timing == "trapezoid" or len(path) == 2:
            return linear
        for dense in (path, _subdivide(path, 4)):  # a spline through a denser polyline hugs it closer
            traj = timing.time_toppra(dense, s, label, engine=problem.config.topp_engine,
                                      max_duration_s=linear.duration_s)
            if traj is not None and traj.duration_s < linear.duration_s and checker.path_free(traj.positions_rad):
                return traj
        info["toppra_rejected"] = info.get("toppra_rejected", 0) + 1
        return linear

    @staticmethod
    def _reuse_reversed(checker: CollisionChecker, path: np.ndarray, label: str, prev_path: np.ndarray,
                        prev: JointTrajectory) -> JointTrajectory | None:
        """The previous segment played backwards when this path is the previous one reversed (the retreat
        along the approach line): the same timing without timing it again. Its samples are checked with
        this segment's checker (the retreat holds the apple); None when that check fails."""
        if not np.array_equal(path, prev_path[::-1]):  # (different shapes: not equal)
            return None
        back = timing.time_reversed(prev, label)
        return back if checker.path_free(back.positions_rad) else None

    # ------------------------------------------------------------------ solve
    def solve(self, problem: PlanProblem) -> PlanResult:
        t0 = time.perf_counter()
        req, cfg = problem.request, problem.config
        deadline = t0 + req.timeout_s
        info: dict[str, float] = {}
        tm: dict[str, float] = {}
        q0 = np.asarray(req.start_rad, float)
        # an apple target is left out of the obstacles; for the other targets apple_id names the apple
        # being held (it has left the tree): it is left out too, and rides at tool_frame as a sphere
        target = req.apple_id if req.apple_id in self.scene.apples else None
        held = 0.0
        if req.target_kind != "apple":
            held = float((req.options or {}).get("held_apple_radius_m", 0.0))
            if target is None and held > 0.0:  # which apple is held (still in the scene where it hung)?
                target = self.infer_held_apple(q0, held)
                if target is not None:
                    info["held_apple_inferred"] = float(target)
            if held == 0.0 and target is not None:
                held = round(self.scene.apples[target].radius_m, 4)
        label = {"joints": "to_goal", "box": "to_box", "pose": "to_pose"}.get(req.target_kind, "to_pregrasp")
        if req.target_kind == "apple" and target is not None:
            # refused before any checker is built (20-30 ms for an apple that ``prepare`` left out)
            apple = self.scene.apples[target]
            if out_of_reach(IkTarget(apple.centre_base_m, apple.approach_base)):
                raise PlanFailure(PlanError.NO_IK, f"apple {apple.apple_id} is out of reach", problem)
        memo: dict[tuple, object] = {}  # checker-free results (IK, lines) the last resort asks for again
        try:
            paths = self._paths(problem, q0, target, held, label, info, deadline, False, memo)
        except PlanFailure as exc:
            if not (cfg.brush_apples and exc.error in BRUSH_RETRIED
                    and self.soft_apples(target, True, True) != self.soft_apples(target, True, False)):
                raise
            info["brush"] = 1.0
            paths = self._paths(problem, q0, target, held, label, info, deadline, True, memo)
        tm["plan"] = (time.perf_counter() - t0) * 1e3
        t1 = time.perf_counter()
        segs: list[JointTrajectory] = []
        for k, (name, c, p) in enumerate(paths):
            back = self._reuse_reversed(c, p, name, paths[k - 1][2], segs[-1]) if k else None
            segs.append(back if back is not None else self._time(c, p, name, problem, info))
        tm["timing"] = (time.perf_counter() - t1) * 1e3
        if cfg.validate:
            t2 = time.perf_counter()
            for (name, c, _), seg in zip(paths, segs, strict=True):
                v = self.validator(c.target_apple_id, c.config.attached_radius_m, c.soft_apple_ids)
                r = v.validate(seg)
                info["validator_samples"] = info.get("validator_samples", 0) + r.n_samples
                if not r.ok:
                    raise PlanFailure(PlanError.VALIDATION_FAILED,
                                      f"{name}: independent check hit {r.hit} at t={r.first_hit_time_s:.3f} s", problem)
            tm["validate"] = (time.perf_counter() - t2) * 1e3
        info["leaf_cost"] = float(sum(leaf_cost(self.scene, s.positions_rad) for s in segs))
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return PlanResult(segs, tm, info)

    def _paths(self, problem: PlanProblem, q0: np.ndarray, target: int | None, held: float, label: str,
               info: dict[str, float], deadline: float, brush: bool, memo: dict
               ) -> list[tuple[str, CollisionChecker, np.ndarray]]:
        """The named paths of a request, each with the checker that passed it (untimed); with ``brush``,
        the apples near ``target`` are soft too (``PlannerConfig.brush_apples``). ``memo`` holds what does
        not depend on the checker (IK solutions, approach lines), shared by the two calls of a request."""
        req, cfg = problem.request, problem.config
        chk = self.checker(target, held, cluster_soft=target is not None, brush=brush)
        prefix: list[tuple[str, CollisionChecker, np.ndarray]] = []
        if chk.in_collision(q0):
            esc = self._escape(q0, target, held, chk, info) if req.target_kind != "apple" else None
            if esc is None:
                pairs = chk.colliding_pairs(q0) if chk.within_limits(q0) else [("joint", "limit")]
                raise PlanFailure(PlanError.START_IN_COLLISION, f"start collides: {pairs[:4]}", problem)
            prefix = [(f"{label}_escape", esc[0], np.stack([q0, esc[1]]))]
            q0 = esc[1]
        rng = np.random.default_rng(zlib.crc32(req.request_id.encode()))
        seeds = default_seeds(q0, rng, cfg.n_ik_random_seeds)
        s = req.speed_scale
        if req.target_kind == "joints":
            q1 = np.asarray(req.joints_rad, float)
            if chk.in_collision(q1):
                raise PlanFailure(PlanError.GOAL_IN_COLLISION, f"goal collides: {chk.colliding_pairs(q1)[:4]}",
                                  problem)
            paths = [(label, chk, self._free_path(chk, q0, q1, problem, info, deadline))]
        elif req.target_kind in ("pose", "box"):
            if req.target_kind == "box":
                sols = self._box_goals(q0, held, seeds)
                tgt = self._box_nominal()
            else:
                T = np.linalg.inv(np.asarray(self.scene.config.base_pose_world)) @ frames.pose_to_matrix(req.pose_world)
                tgt = IkTarget(T[:3, 3], T[:3, 2])
                sols = solve_many(self.ik, tgt, seeds)
            if not sols:
                raise PlanFailure(PlanError.NO_IK, f"no IK for tool_frame at {np.round(tgt.position_base_m, 3)}",
                                  problem)
            # fastest first: the time of the direct (straight joint-space, rest-to-rest) move there
            sols = [sols[i] for i in np.argsort(timing.edge_durations_s(q0, np.stack(sols), s), kind="stable")]
            free = [q for q in sols if not chk.in_collision(q)]
            if not free:
                raise PlanFailure(PlanError.GOAL_IN_COLLISION, f"all {len(sols)} IK solutions collide", problem)
            info["goal_candidates"] = float(len(sols))
            paths = []
            if cfg.direct_first:  # the fastest goal whose direct edge is free (no OMPL) among the first few
                for q1 in free[:6]:
                    if chk.edge_free(q0, q1):
                        info["direct"] = info.get("direct", 0) + 1
                        paths = [(label, chk, np.stack([q0, q1]))]
                        break
            last: PlanFailure | None = None
            for q1 in ([] if paths else free[:3]):
                try:
                    paths = [(label, chk, self._free_path(chk, q0, q1, problem, info, deadline,
                                                          try_direct=not cfg.direct_first))]
                    break
                except PlanFailure as exc:
                    last = exc
            if not paths:
                assert last is not None
                raise last
        else:
            paths = self._apple_paths(problem, chk, q0, seeds, info, deadline, brush, memo)
        return prefix + paths

    def _apple_paths(self, problem: PlanProblem, chk: CollisionChecker, q0: np.ndarray, seeds: list[np.ndarray],
                     info: dict[str, float], deadline: float, brush: bool, memo: dict
                     ) -> list[tuple[str, CollisionChecker, np.ndarray]]:
        """To the pre-grasp, the approach line and the retreat. The search runs first as it always has;
        only if it finds nothing (every candidate collides, or no IK) does it run again with the tight
        settings (``tight_pass``): approach lines tracked in finer steps near the edge of the workspace,
        their dense re-check on ``line_voxel_m`` voxels, and the last-resort approach axes. So an apple
        that can be planned with the usual room keeps that plan; only an apple that cannot gets a
        tighter one. The tight pass has only what is left of the request's timeout. With ``brush`` (the last
        resort, ``PlannerConfig.brush_apples``: ``chk`` has every other apple soft) only the tight pass runs."""
        cfg, req = problem.config, problem.request
        apple = self.scene.apples[req.apple_id]  # (one out of reach was refused by ``solve``)
        pts = self.scene.hard_points_base_m
        inside = int(np.count_nonzero(np.linalg.norm(pts - apple.centre_base_m, axis=1) < 0.8 * apple.radius_m))
        if inside >= cfg.embedded_min_points:  # hard points in the apple's core: it is stuck in a branch or pole
            raise PlanFailure(PlanError.GOAL_IN_COLLISION,
                              f"apple {apple.apple_id} overlaps a hard obstacle ({inside} hard points inside it)", problem)
        if not brush:
            try:
                return self._apple_search(problem, chk, q0, seeds, info, deadline, False, False, memo)
            except PlanFailure as exc:
                if not cfg.tight_pass or exc.error not in (PlanError.GOAL_IN_COLLISION, PlanError.NO_IK):
                    raise
            info["tight_pass"] = 1.0
        return self._apple_search(problem, chk, q0, seeds, info, deadline, cfg.tight_pass, brush, memo)

    def _apple_search(self, problem: PlanProblem, chk: CollisionChecker, q0: np.ndarray, seeds: list[np.ndarray],
                      info: dict[str, float], deadline: float, tight: bool, brush: bool, memo: dict
                      ) -> list[tuple[str, CollisionChecker, np.ndarray]]:
        """One search over approach axes and pre-grasps (see ``_apple_paths``); ``tight`` for the second,
        ``brush`` for the last resort (the apples near the target soft, as in ``chk``). The pre-grasp
        candidates and approach lines go through ``memo`` (see ``_paths``)."""
        cfg, req = problem.config, problem.request
        apple = self.scene.apples[req.apple_id]
        line_chk = chk  # the apples near the target are soft for this whole harvest (see cluster_gap_m)
        held_chk = self.checker(apple.apple_id, round(apple.radius_m, 4), cluster_soft=True, brush=brush)
        # the short approach and retreat lines, where the padded check says no: again with the padding cut
        # to line_pad_m (denser samples), and in the tight pass on voxels of line_voxel_m (the validator
        # still checks them unpadded against the raw points); built only when first needed (a new octree
        # for the tight pass: 10-30 ms)
        voxel_m = cfg.line_voxel_m if tight else None

        def line_fine() -> CollisionChecker:
            return self.checker(apple.apple_id, 0.0, cluster_soft=True, pad_m=cfg.line_pad_m, voxel_m=voxel_m,
                                brush=brush)

        def held_fine() -> CollisionChecker:
            return self.checker(apple.apple_id, round(apple.radius_m, 4), cluster_soft=True, pad_m=cfg.line_pad_m,
                                voxel_m=voxel_m, brush=brush)

        n_ik = n_coll = 0
        last: PlanFailure | None = None
        rng = np.random.default_rng(zlib.crc32(req.request_id.encode()) + (2 if tight else 1))
        found: list[np.ndarray] = []
        axes = approach_axes(apple.approach_base, cfg.approach_cone_deg)
        # two more candidates after the given axis: from the start pose's tool towards the apple, and
        # radially out from the shoulder
        tool0 = self.ik.solver.robot.fk(q0)[:3, 3]
        extra = [apple.centre_base_m - tool0, apple.centre_base_m - SHOULDER_CENTRE_BASE_M]
        extra = [e / np.linalg.norm(e) for e in extra if np.linalg.norm(e) > 1e-6]
        # leaves as a cost: within each ring of tilts, the approach line through fewer leaf voxels first
        def fewer_leaves_first(ring: list[np.ndarray]) -> list[np.ndarray]:
            return sorted(ring, key=lambda a: line_leaf_voxels(self.scene, apple.centre_base_m, a, cfg.backoff_m))

        ring1, ring2 = fewer_leaves_first(axes[1:9]), fewer_leaves_first(axes[9:])
        ring3 = fewer_leaves_first(self._last_resort_axes(apple.centre_base_m, extra, [*axes, *extra])) if tight else []
        for k, axis in enumerate([axes[0], *extra, *ring1, *ring2, *ring3]):
            if k == 9 + len(extra) and n_ik == 0:
                break  # nothing within the first ring of tilts: give up early
            if k > 0:  # tilted axes: start from what converged before, plus a few fresh seeds (more in the tight pass)
                seeds = [*found[-4:], q0, *default_seeds(q0, rng, cfg.tight_random_seeds if tight else 3)[1:]]
            if time.perf_counter() > deadline:
                raise PlanFailure(PlanError.TIMEOUT, f"apple {apple.apple_id}: out of time choosing an approach",
                                  problem)
            grasp = IkTarget(apple.centre_base_m, axis)
            pre = pregrasp_target(grasp, cfg.backoff_m)
            if out_of_reach(grasp) or out_of_reach(pre):
                continue
            ik_key = ("pre-grasps", tight, axis.tobytes(), np.stack(seeds).tobytes())
            if ik_key not in memo:  # (the last resort asks the tight pass's questions again: answered once)
                memo[ik_key] = self._pregrasp_candidates(cfg, pre, seeds, q0, req.speed_scale, tight)
            sols, ik_found = memo[ik_key]
            found += ik_found  # (the next axes' seeds: the IK's solutions, not the extra rolls)
            n_ik += len(sols)
            # (pre-grasp, approach line, its checker, the retreat's), fastest first; the first one whose
            # direct edge from the start is free ends the search (the same pick as checking the direct
            # edges of the first three valid ones, with fewer checks)
            valid: list[tuple[np.ndarray, np.ndarray, CollisionChecker, CollisionChecker]] = []
            direct: list[int] = []
            for q_pre in sols:
                if len(valid) == 3 or direct:
                    break
                if chk.in_collision(q_pre):
                    n_coll += 1
                    continue
                line_key = ("line", q_pre.tobytes(), axis.tobytes(), tight)
                if line_key not in memo:
                    memo[line_key] = straight_line(self.ik, q_pre, pre, grasp,
                                                   max_halvings=cfg.line_max_halvings if tight else 0)
                line = memo[line_key]
                if line is None:
                    continue
                a_chk = _first_free(line[::-1], line_chk, line_fine)  # apple end first: most hits are there
                if a_chk is None:
                    n_coll += 1
                    info["approach_collides"] = info.get("approach_collides", 0) + 1
                    continue
                r_chk = _first_free(line[::-1], held_chk, held_fine)
                # a retreat that only the tight pass's fine check passed must still end where the move to the
                # box, which starts with held_chk, can start (seed 1004, apple 19: its end touched 1 cm voxels)
                if tight and r_chk is not None and r_chk is not held_chk and held_chk.in_collision(q_pre):
                    r_chk = None
                if r_chk is None:
                    n_coll += 1
                    info["retreat_collides"] = info.get("retreat_collides", 0) + 1
                    continue
                valid.append((q_pre, line, a_chk, r_chk))
                if cfg.direct_first and chk.edge_free(q0, q_pre):
                    direct.append(len(valid) - 1)
            # the fastest one reachable by a direct edge, else OMPL to each in turn
            for k in direct[:1] or range(len(valid)):
                q_pre, line, a_chk, r_chk = valid[k]
                if direct:
                    info["direct"] = info.get("direct", 0) + 1
                    path = np.stack([q0, q_pre])
                else:
                    try:
                        path = self._free_path(chk, q0, q_pre, problem, info, deadline, try_direct=False)
                    except PlanFailure as exc:
                        last = exc
                        if exc.error is PlanError.TIMEOUT:
                            raise
                        continue
                info["approach_tilt_deg"] = float(np.degrees(np.arccos(np.clip(
                    axis @ apple.approach_base / np.linalg.norm(apple.approach_base), -1, 1))))
                info["leaf_cost_approach"] = float(leaf_cost(self.scene, line))
                info["fine_line_checks"] = float((a_chk is not line_chk) + (r_chk is not held_chk))
                return [("to_pregrasp", chk, path), ("approach", a_chk, line),
                        ("retreat", r_chk, line[::-1].copy())]
        if last is not None:
            raise last
        if n_coll:
            raise PlanFailure(PlanError.GOAL_IN_COLLISION,
                              f"apple {apple.apple_id}: every pre-grasp/approach/retreat ({n_coll}) collides "
                              f"({ {k: v for k, v in info.items() if 'collides' in k} })", problem)
        if n_ik == 0:
            raise PlanFailure(PlanError.NO_IK, f"apple {apple.apple_id}: no IK for any pre-grasp "
                              f"within {cfg.approach_cone_deg:g} deg of the approach axis", problem)
        raise PlanFailure(PlanError.NO_IK, f"apple {apple.apple_id}: no IK along the approach line", problem)

    def _pregrasp_candidates(self, cfg: PlannerConfig, pre: IkTarget, seeds: list[np.ndarray], q0: np.ndarray,
                             speed_scale: float, tight: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The pre-grasps at ``pre`` from ``seeds``, cheapest first, and the IK's own solutions among them:
        the level rolls (fingers closing level), the IK's other rolls and, in the tight pass, more rolls
        of each branch (``tight_rolls``). The cost is the direct move's time from ``q0`` under the velocity
        and acceleration limits, plus the leaf cost, plus ``free_roll_penalty_s`` for a roll that is not
        level. No collision check: the same for every checker."""
        any_roll = solve_many(self.ik, pre, seeds)
        level = level_rolls(self.ik, pre, any_roll, q0, speed_scale)
        free_roll = [q for q in any_roll if all(np.abs(q - o).max() > 0.05 for o in level)]
        ik_found = level + free_roll
        if tight and cfg.tight_rolls:  # more rolls of each branch, counted as free rolls
            free_roll = free_roll + roll_variants(ik_found, cfg.tight_rolls)
        sols = level + free_roll
        if sols:  # (the first len(level) are the level ones)
            qs = np.stack(sols)
            cost = (timing.edge_durations_s(q0, qs, speed_scale) + cfg.leaf_weight_s * leaf_costs(self.scene, qs)
                    + np.where(np.arange(len(sols)) < len(level), 0.0, cfg.free_roll_penalty_s))
            sols = [sols[i] for i in np.argsort(cost, kind="stable")]
        return sols, ik_found

    def _last_resort_axes(self, centre_base_m: np.ndarray, extra: list[np.ndarray],
                          tried: list[np.ndarray]) -> list[np.ndarray]:
        """Approach axes tried only after every axis of the cone has failed: each of the two extra
        directions (start tool -> apple, shoulder -> apple) tilted by ``extra_tilt_deg`` up, down and to
        either side, and the shoulder's direction levelled; axes within 5 deg of one in ``tried`` (or
        of one kept before) are left out."""
        out: list[np.ndarray] = []
        if self.config.extra_tilt_deg > 0:
            for e in extra:
                out += approach_axes(e, self.config.extra_tilt_deg, steps=1)[1:5]
        radial = centre_base_m - SHOULDER_CENTRE_BASE_M
        radial[2] = 0.0
        if np.linalg.norm(radial) > 1e-6:
            out.append(radial / np.linalg.norm(radial))
        kept: list[np.ndarray] = []
        for a in out:
            if all(float(a @ b) < np.cos(np.radians(5.0)) for b in (*tried, *kept)):
                kept.append(a)
        return kept


def _first_free(path: np.ndarray, *checkers: CollisionChecker | Callable[[], CollisionChecker]
                ) -> CollisionChecker | None:
    """The first checker that finds ``path`` free (None if none does); a callable stands for a checker
    that is made (by calling it) only when the ones before it said no.

    ``path[0]`` is checked alone first: a path whose first configuration collides is not free (it is one
    of the path's samples), and the callers pass approach lines apple end first, where nearly every refused
    line collides (259 of 268 on seeds 1000 and 1003): one configuration instead of all the samples."""
    for c in checkers:
        chk = c if isinstance(c, CollisionChecker) else c()
        if not chk.in_collision(path[0]) and chk.path_free(path):
            return chk
    return None


def box_opening(config: SceneConfig) -> tuple[tuple[float, float, float], float, float, float] | None:
    """The collection box of the scene's static boxes (``cell_boxes`` layout), in world: (centre of the
    floor's top face, inner half x, inner half y, wall height); None if the scene has no box."""
    boxes = {b.name: b for b in config.static_boxes}
    floor, wall = boxes.get("box_floor"), boxes.get("box_wall_xp")
    if floor is None or wall is None:
        return None
    t = 2.0 * floor.half_extents_m[2]
    cx, cy, cz = floor.centre_world_m
    return ((cx, cy, cz + t / 2), floor.half_extents_m[0] - t, floor.half_extents_m[1] - t, 2.0 * wall.half_extents_m[2])


def _clamp_to_cone(axis: np.ndarray, centre: np.ndarray, max_rad: float) -> np.ndarray:
    """``axis`` turned towards ``centre`` until it is within ``max_rad`` of it (unit vectors)."""
    a = axis / np.linalg.norm(axis)
    ang = float(np.arccos(np.clip(a @ centre, -1.0, 1.0)))
    if ang <= max_rad:
        return a
    perp = a - (a @ centre) * centre
    n = float(np.linalg.norm(perp))
    if n < 1e-9:
        return centre.copy()
    return np.cos(max_rad) * centre + np.sin(max_rad) * perp / n


def _subdivide(path: np.ndarray, k: int) -> np.ndarray:
    t = np.arange(k) / k
    pts = [path[i] + t[:, None] * (path[i + 1] - path[i]) for i in range(len(path) - 1)]
    return np.concatenate([*pts, path[-1:]])
