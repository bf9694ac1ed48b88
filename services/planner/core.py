"""The planner's pure core: a ``PlanProblem`` (request + scene + config) is built first, then solved.

``Planner.solve`` returns the timed segments or raises ``PlanFailure`` carrying the PlanError and the
problem. Per (scene, target, held apple) checkers and validators are cached.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field

import numpy as np
from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory, PlanError, PlanRequest
from pomona.services.planner import timing
from pomona.services.planner.cartesian import straight_line
from pomona.services.planner.checker import CheckerConfig, CollisionChecker
from pomona.services.planner.goals import (
    IkSolver,
    IkTarget,
    approach_axes,
    default_seeds,
    out_of_reach,
    pregrasp_target,
    solve_horizontal_closing,
    solve_many,
)
from pomona.services.planner.ompl_planner import PlanningFailed, plan_joint_path
from pomona.services.planner.scene import SHOULDER_CENTRE_BASE_M, PlanningScene
from pomona.services.planner.soft_cost import leaf_cost, line_leaf_voxels
from pomona.services.planner.validator import TrajectoryValidator


@dataclass(frozen=True)
class PlannerConfig:
    backoff_m: float = 0.10  # pre-grasp distance from the grasp along -approach
    approach_cone_deg: float = 30.0  # if the given approach axis fails, try axes tilted up to this
    # apples this close to the target (surface gap) are soft while that apple is harvested (to pre-grasp,
    # approach, retreat, and to the box holding it): the open fingers (an 18.5 cm envelope) cannot reach
    # into a cluster without brushing them; every other apple stays a hard sphere. The twin counts apple
    # contacts as soft too.
    cluster_gap_m: float = 0.05
    embedded_min_points: int = 5  # this many hard points inside 0.8 x the target's radius: refuse it
    free_roll_penalty_s: float = 1.0  # prefer fingers closing level (clear of the twig above the apple)
    leaf_weight_s: float = 0.25  # soft cost: a leaf voxel at a pre-grasp counts like this much motion time
    n_ik_random_seeds: int = 12
    simplify: bool = True  # OMPL simplifySolution + our shortcut (off for the thesis baseline)
    direct_first: bool = True  # try the straight joint-space edge before calling OMPL
    timing: str = "optimal"  # optimal (per-edge optimal / TOPP-RA) | trapezoid (thesis baseline)
    validate: bool = True
    validator_resolution_m: float = 0.004
    checker: CheckerConfig = field(default_factory=CheckerConfig)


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
        self._checkers: dict[tuple[int | None, float, bool], CollisionChecker] = {}
        self._validators: dict[tuple[int | None, float, tuple[int, ...]], TrajectoryValidator] = {}

    def cluster_mates(self, apple_id: int) -> tuple[int, ...]:
        """Apples whose surface is within ``cluster_gap_m`` of this one's (touching clusters)."""
        a = self.scene.apples[apple_id]
        return tuple(sorted(
            b.apple_id for b in self.scene.apples.values() if b.apple_id != apple_id
            and np.linalg.norm(b.centre_base_m - a.centre_base_m) - a.radius_m - b.radius_m < self.config.cluster_gap_m))

    def checker(self, target: int | None, held_r: float = 0.0, cluster_soft: bool = False) -> CollisionChecker:
        """The checker leaving out ``target`` (and, with ``cluster_soft``, the apples touching it)."""
        key = (target, held_r, cluster_soft)
        if key not in self._checkers:
            cfg = CheckerConfig(**{**self.config.checker.__dict__, "attached_radius_m": held_r})
            soft = self.cluster_mates(target) if (cluster_soft and target is not None) else ()
            self._checkers[key] = CollisionChecker(self.scene, target, cfg, soft)
        return self._checkers[key]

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
        return sum(c.n_checks for c in self._checkers.values())

    @property
    def check_time_s(self) -> float:
        return sum(c.check_time_s for c in self._checkers.values())

    # ------------------------------------------------------------------ the free-space move
    def _free_path(self, checker: CollisionChecker, q0: np.ndarray, q1: np.ndarray, problem: PlanProblem,
                   info: dict[str, float], deadline: float) -> np.ndarray:
        cfg, req = problem.config, problem.request
        if cfg.direct_first and checker.edge_free(q0, q1):
            info["direct"] = info.get("direct", 0) + 1
            return np.stack([q0, q1])
        left = deadline - time.perf_counter()
        if left <= 0:
            raise PlanFailure(PlanError.TIMEOUT, "no time left for OMPL", problem)
        try:
            res = plan_joint_path(checker, q0, q1, req.planner, left, cfg.simplify,
                                  seed=zlib.crc32(req.request_id.encode()) % 100000, problem=problem)
        except PlanningFailed as exc:
            raise PlanFailure(PlanError.TIMEOUT if exc.timeout else PlanError.NO_PATH, str(exc), problem) from exc
        info["ompl"] = info.get("ompl", 0) + 1
        info["ompl_solve_ms"] = info.get("ompl_solve_ms", 0.0) + res.solve_ms
        info["ompl_waypoints"] = float(len(res.path))
        info["simplify_rejected"] = info.get("simplify_rejected", 0) + int(res.simplify_rejected)
        return res.path

    def _time(self, checker: CollisionChecker, path: np.ndarray, label: str, problem: PlanProblem,
              info: dict[str, float]) -> JointTrajectory:
        """The fastest valid timing: rest-to-rest edges (exactly on the checked path; time-optimal for
        a single straight edge) or TOPP-RA along a spline (re-checked: it leaves the polyline)."""
        s = problem.request.speed_scale
        linear = timing.time_linear(path, s, label)
        if problem.config.timing == "trapezoid" or len(path) == 2:
            return linear
        for dense in (path, _subdivide(path, 4)):  # a spline through a denser polyline hugs it closer
            traj = timing.time_toppra(dense, s, label)
            if traj is not None and traj.duration_s < linear.duration_s and checker.path_free(traj.positions_rad):
                return traj
        info["toppra_rejected"] = info.get("toppra_rejected", 0) + 1
        return linear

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
            if held == 0.0 and target is not None:
                held = round(self.scene.apples[target].radius_m, 4)
        chk = self.checker(target, held, cluster_soft=target is not None)
        if chk.in_collision(q0):
            pairs = chk.colliding_pairs(q0) if chk.within_limits(q0) else [("joint", "limit")]
            raise PlanFailure(PlanError.START_IN_COLLISION, f"start collides: {pairs[:4]}", problem)
        rng = np.random.default_rng(zlib.crc32(req.request_id.encode()))
        seeds = default_seeds(q0, rng, cfg.n_ik_random_seeds)
        if req.target_kind == "joints":
            q1 = np.asarray(req.joints_rad, float)
            if chk.in_collision(q1):
                raise PlanFailure(PlanError.GOAL_IN_COLLISION, f"goal collides: {chk.colliding_pairs(q1)[:4]}",
                                  problem)
            paths = [("to_goal", chk, self._free_path(chk, q0, q1, problem, info, deadline))]
        elif req.target_kind in ("pose", "box"):
            if req.target_kind == "box":
                T_base_world = np.linalg.inv(np.asarray(self.scene.config.base_pose_world))
                p = T_base_world[:3, :3] @ np.array(self.scene.config.box_drop_world_m) + T_base_world[:3, 3]
                tgt = IkTarget(p, T_base_world[:3, :3] @ np.array([0.0, 0.0, -1.0]))
                label = "to_box"
            else:
                T = np.linalg.inv(np.asarray(self.scene.config.base_pose_world)) @ frames.pose_to_matrix(req.pose_world)
                tgt = IkTarget(T[:3, 3], T[:3, 2])
                label = "to_pose"
            sols = solve_many(self.ik, tgt, seeds)
            if not sols and req.target_kind == "box":  # drop tilted up to 30 deg from straight down
                for axis in approach_axes(tgt.approach_base, 30.0)[1:]:
                    sols = solve_many(self.ik, IkTarget(tgt.position_base_m, axis), seeds)
                    if sols:
                        break
            if not sols:
                raise PlanFailure(PlanError.NO_IK, f"no IK for tool_frame at {np.round(tgt.position_base_m, 3)}",
                                  problem)
            free = [q for q in sols if not chk.in_collision(q)]
            if not free:
                raise PlanFailure(PlanError.GOAL_IN_COLLISION, f"all {len(sols)} IK solutions collide", problem)
            free.sort(key=lambda q: float(np.max(np.abs(q - q0) / rd.velocity_limits_rad_s())))
            last: PlanFailure | None = None
            paths = []
            for q1 in free[:3]:
                try:
                    paths = [(label, chk, self._free_path(chk, q0, q1, problem, info, deadline))]
                    break
                except PlanFailure as exc:
                    last = exc
            if not paths:
                assert last is not None
                raise last
        else:
            paths = self._apple_paths(problem, chk, q0, seeds, info, deadline)
        tm["plan"] = (time.perf_counter() - t0) * 1e3
        t1 = time.perf_counter()
        segs = [self._time(c, p, label, problem, info) for label, c, p in paths]
        tm["timing"] = (time.perf_counter() - t1) * 1e3
        if cfg.validate:
            t2 = time.perf_counter()
            for (label, c, _), seg in zip(paths, segs, strict=True):
                v = self.validator(c.target_apple_id, c.config.attached_radius_m, c.soft_apple_ids)
                r = v.validate(seg)
                info["validator_samples"] = info.get("validator_samples", 0) + r.n_samples
                if not r.ok:
                    raise PlanFailure(PlanError.VALIDATION_FAILED,
                                      f"{label}: independent check hit {r.hit} at t={r.first_hit_time_s:.3f} s", problem)
            tm["validate"] = (time.perf_counter() - t2) * 1e3
        info["leaf_cost"] = float(sum(leaf_cost(self.scene, s.positions_rad) for s in segs))
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return PlanResult(segs, tm, info)

    def _apple_paths(self, problem: PlanProblem, chk: CollisionChecker, q0: np.ndarray, seeds: list[np.ndarray],
                     info: dict[str, float], deadline: float) -> list[tuple[str, CollisionChecker, np.ndarray]]:
        cfg, req = problem.config, problem.request
        apple = self.scene.apples[req.apple_id]
        line_chk = chk  # the apples near the target are soft for this whole harvest (see cluster_gap_m)
        held_chk = self.checker(apple.apple_id, round(apple.radius_m, 4), cluster_soft=True)
        vmax = rd.velocity_limits_rad_s()
        n_ik = n_coll = 0
        last: PlanFailure | None = None
        if out_of_reach(IkTarget(apple.centre_base_m, apple.approach_base)):
            raise PlanFailure(PlanError.NO_IK, f"apple {apple.apple_id} is out of reach", problem)
        pts = self.scene.hard_points_base_m
        inside = int(np.count_nonzero(np.linalg.norm(pts - apple.centre_base_m, axis=1) < 0.8 * apple.radius_m))
        if inside >= cfg.embedded_min_points:  # hard points in the apple's core: it is stuck in a branch or pole
            raise PlanFailure(PlanError.GOAL_IN_COLLISION,
                              f"apple {apple.apple_id} overlaps a hard obstacle ({inside} hard points inside it)", problem)
        rng = np.random.default_rng(zlib.crc32(req.request_id.encode()) + 1)
        found: list[np.ndarray] = []
        axes = approach_axes(apple.approach_base, cfg.approach_cone_deg)
        # two more candidates after the given axis: from the start pose's tool towards the apple, and
        # radially out from the shoulder
        tool0 = self.ik.solver.robot.fk(q0)[:3, 3]
        extra = [apple.centre_base_m - tool0, apple.centre_base_m - SHOULDER_CENTRE_BASE_M]
        extra = [e / np.linalg.norm(e) for e in extra if np.linalg.norm(e) > 1e-6]
        # leaves as a cost: within each ring of tilts, the approach line through fewer leaf voxels first
        ring1 = sorted(axes[1:9], key=lambda a: line_leaf_voxels(self.scene, apple.centre_base_m, a, cfg.backoff_m))
        ring2 = sorted(axes[9:], key=lambda a: line_leaf_voxels(self.scene, apple.centre_base_m, a, cfg.backoff_m))
        for k, axis in enumerate([axes[0], *extra, *ring1, *ring2]):
            if k == 9 + len(extra) and n_ik == 0:
                break  # nothing within the first ring of tilts: give up early
            if k > 0:  # tilted axes: start from what converged before, plus a few fresh seeds
                seeds = [*found[-4:], q0, *default_seeds(q0, rng, 3)[1:]]
            if time.perf_counter() > deadline:
                raise PlanFailure(PlanError.TIMEOUT, f"apple {apple.apple_id}: out of time choosing an approach",
                                  problem)
            grasp = IkTarget(apple.centre_base_m, axis)
            pre = pregrasp_target(grasp, cfg.backoff_m)
            if out_of_reach(grasp) or out_of_reach(pre):
                continue
            level = solve_horizontal_closing(self.ik, pre, seeds)  # fingers closing level first
            free_roll = [q for q in solve_many(self.ik, pre, seeds)
                         if all(np.max(np.abs(q - o)) > 0.05 for o in level)]
            sols = level + free_roll
            n_ik += len(sols)
            found += sols
            # nearest pre-grasp first (in time at full speed; a free roll counts extra), lazily checked
            sols.sort(key=lambda q: float(np.max(np.abs(q - q0) / vmax))
                      + cfg.leaf_weight_s * leaf_cost(self.scene, q[None, :])
                      + (0.0 if any(q is l_ for l_ in level) else cfg.free_roll_penalty_s))
            n_tried = 0
            for q_pre in sols:
                if n_tried == 3:
                    break
                if chk.in_collision(q_pre):
                    n_coll += 1
                    continue
                line = straight_line(self.ik, q_pre, pre, grasp)
                if line is None:
                    continue
                if not line_chk.path_free(line):
                    n_coll += 1
                    info["approach_collides"] = info.get("approach_collides", 0) + 1
                    continue
                if not held_chk.path_free(line[::-1]):
                    n_coll += 1
                    info["retreat_collides"] = info.get("retreat_collides", 0) + 1
                    continue
                n_tried += 1
                try:
                    path = self._free_path(chk, q0, q_pre, problem, info, deadline)
                except PlanFailure as exc:
                    last = exc
                    if exc.error is PlanError.TIMEOUT:
                        raise
                    continue
                info["approach_tilt_deg"] = float(np.degrees(np.arccos(np.clip(
                    axis @ apple.approach_base / np.linalg.norm(apple.approach_base), -1, 1))))
                info["leaf_cost_approach"] = float(leaf_cost(self.scene, line))
                return [("to_pregrasp", chk, path), ("approach", line_chk, line),
                        ("retreat", held_chk, line[::-1].copy())]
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


def _subdivide(path: np.ndarray, k: int) -> np.ndarray:
    t = np.arange(k) / k
    pts = [path[i] + t[:, None] * (path[i + 1] - path[i]) for i in range(len(path) - 1)]
    return np.concatenate([*pts, path[-1:]])
