"""Fast collision checking with coal through pinocchio (the planner's inner loop).

All hard voxels sit in one coal ``OcTree``; apples are spheres plus petiole cylinders; the platform is a
box; the robot is the capsules and boxes of ``robot_model``. Obstacle pairs use coal's security margin
as padding (``pad_m``), which is what makes discrete edge checks safe: an edge is sampled so that no
robot point moves more than ``2 * pad_m - 2 * validator_margin_m`` between samples (a Lipschitz bound
over the joints), so every intermediate pose keeps the validator's margin. The configurations of an
edge (or a whole path) that the free-space certificate (``certify.py``) cannot prove free go to
``pinocchio.computeCollisionsInParallel`` over a GeometryPool, in chunks that stop at the first collision.
The sparse level of a path check pads the obstacles only; the self pairs of the spans it stands for are
checked at every dense sample (``self_batch_free``: the certificate's self part, then coal's self pairs).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import coal
import numba
import numpy as np
import pinocchio as pin
from pomona.common import robot as robot_lib
from pomona.common import robot_description as rd
from pomona.services.planner import robot_model as rm
from pomona.services.planner.certify import Certifier
from pomona.services.planner.scene import PlanningScene

LOWER = rd.lower_limits_rad()
UPPER = rd.upper_limits_rad()
FIXED_LINKS = ("base_link", "shoulder_link")  # they never move relative to the platform
MEMO_SIZE = 4096  # path_free verdicts remembered per checker
FIRST_CHUNK = 8  # configurations in batch_free's first chunk (then 16, 32, ...)


@dataclass(frozen=True)
class CheckerConfig:
    pad_m: float = 0.008  # security margin on every robot-obstacle pair
    coarse_pad_m: float = 0.04  # first pass: a free edge at this margin is free at sparse samples
    self_pad_m: float = 0.008  # security margin on self-collision pairs
    validator_margin_m: float = 0.002  # clearance the sampled edge must keep between samples
    attached_radius_m: float = 0.0  # > 0: an apple of this radius is held at tool_frame
    # hard voxels of this size (m) instead of the scene's resolution_m (None): finer voxels reach less
    # far beyond the points they stand for (the dense re-check of approach and retreat lines)
    voxel_m: float | None = None
    # configurations that certify.Certifier proves free skip coal (the verdicts are the same)
    certify: bool = True

    @property
    def step_m(self) -> float:
        """Largest Cartesian displacement (bound) between consecutive samples of an edge."""
        return 2.0 * (self.pad_m - self.validator_margin_m)

    @property
    def coarse_step_m(self) -> float:
        return 2.0 * (self.coarse_pad_m - self.validator_margin_m)

    def __post_init__(self) -> None:
        if not self.coarse_pad_m >= self.pad_m > self.validator_margin_m >= 0:
            raise ValueError("need coarse_pad_m >= pad_m > validator_margin_m >= 0")
        if self.voxel_m is not None and not 0.001 <= self.voxel_m <= 0.1:
            raise ValueError(f"voxel_m must be None or in [0.001, 0.1] m, got {self.voxel_m}")


@lru_cache(maxsize=1)
def _model() -> pin.Model:
    return robot_lib.build_model()


class CollisionChecker:
    """Collision checker for one scene and one target apple (which is left out of the obstacles)."""

    def __init__(self, scene: PlanningScene, target_apple_id: int | None = None,
                 config: CheckerConfig | None = None, soft_apple_ids: tuple[int, ...] = ()) -> None:
        self.scene = scene
        self.target_apple_id = target_apple_id
        self.soft_apple_ids = soft_apple_ids  # apples left out besides the target (treated as soft)
        self.config = config or CheckerConfig()
        self.model = _model()
        self.data = self.model.createData()
        gm = robot_lib.build_geometry_model(self.model, self_collision=False)
        robot_ids = {gm.geometryObjects[i].name: i for i in range(gm.ngeoms)}
        shapes = robot_lib.collision_shapes_local()
        attached_id = None
        if self.config.attached_radius_m > 0:
            tool = self.model.frames[self.model.getFrameId("tool_frame")]
            attached_id = gm.addGeometryObject(pin.GeometryObject(
                "attached_apple", tool.parentJoint, tool.placement, coal.Sphere(self.config.attached_radius_m)))
        env_ids: list[tuple[int, bool]] = []  # (geometry id, is_platform)
        res = self.config.voxel_m or scene.config.resolution_m
        clear = scene.config.held_clear_margin_m if self.config.attached_radius_m > 0 else None
        # the octrees are shared between the checkers of one scene (a held-apple checker reuses the
        # apples' octree of its target's checker): the scene's cache, keyed by what was left out
        trees = scene.cache.setdefault("checker_octrees", {})
        hard_key = ("hard", target_apple_id, clear, res)
        if hard_key not in trees:
            voxels = scene.hard_voxels_excluding(target_apple_id, clear, res)
            trees[hard_key] = (int(voxels.shape[0]), coal.makeOctree(np.ascontiguousarray(voxels, dtype=np.float64), res)
                               if voxels.shape[0] else None)
        self.n_voxels, octree = trees[hard_key]
        if octree is not None:
            env_ids.append((gm.addGeometryObject(pin.GeometryObject("hard_voxels", 0, pin.SE3.Identity(), octree)),
                            False))
        apple_key = ("apples", frozenset({target_apple_id, *soft_apple_ids}))
        if apple_key not in trees:
            apple_voxels = apple_occupancy(scene, (target_apple_id, *soft_apple_ids))
            trees[apple_key] = (coal.makeOctree(np.ascontiguousarray(apple_voxels), scene.config.apple_resolution_m)
                                if apple_voxels.shape[0] else None)
        octree = trees[apple_key]
        if octree is not None:
            env_ids.append((gm.addGeometryObject(pin.GeometryObject("apples", 0, pin.SE3.Identity(), octree)),
                            False))
        mesh = static_cell_mesh(scene)
        env_ids.append((gm.addGeometryObject(pin.GeometryObject("static_cell", 0, pin.SE3.Identity(), mesh)), True))
        env_pairs, self_pairs = [], []
        for rid in robot_ids.values():
            for eid, is_platform in env_ids:
                if not (is_platform and shapes[rid].link in FIXED_LINKS):
                    env_pairs.append((rid, eid))
        for a, b in robot_lib.self_collision_pairs(shapes):
            self_pairs.append((robot_ids[shapes[a].name], robot_ids[shapes[b].name]))
        if attached_id is not None:
            env_pairs += [(attached_id, eid) for eid, _ in env_ids]
            self_pairs += [(rid, attached_id) for rid, s in enumerate(shapes)
                           if s.link in ("base_link", "shoulder_link", "arm_link", "forearm_link")]
        for a, b in env_pairs + self_pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        self.geom_model = gm
        self.self_geom_model = gm.copy()  # the self pairs alone: the dense self check of sparse-certified spans
        self.self_geom_model.removeAllCollisionPairs()
        for a, b in self_pairs:
            self.self_geom_model.addCollisionPair(pin.CollisionPair(a, b))
        kind_of = {"hard_voxels": 1, "apples": 2, "static_cell": 4}
        self.certifier = (Certifier(scene, self.model, gm, env_pairs, self_pairs,
                                    {eid: kind_of[gm.geometryObjects[eid].name] for eid, _ in env_ids},
                                    (target_apple_id, *soft_apple_ids), scene.cleared_ball(target_apple_id, clear))
                          if self.config.certify else None)
        self.n_env_pairs = len(env_pairs)
        self._set_margins()
        self.n_checks = 0
        self.check_time_s = 0.0  # time spent inside coal/pinocchio calls
        self._verdicts: OrderedDict[bytes, bool] = OrderedDict()  # path_free memo (see there)

    def _set_margins(self) -> None:
        """Per-pair security margins (fine and coarse) in fresh geometry data and pools."""
        n_env, n_all = self.n_env_pairs, len(self.geom_model.collisionPairs)
        fine = [self.config.pad_m] * n_env + [self.config.self_pad_m] * (n_all - n_env)
        coarse = [self.config.coarse_pad_m] * n_env + [self.config.self_pad_m] * (n_all - n_env)
        self.geom_data = pin.GeometryData(self.geom_model)
        for i, m in enumerate(fine):
            self.geom_data.collisionRequests[i].security_margin = m
        self.pool = pin.GeometryPool(self.model, self.geom_model, 1)
        self.coarse_pool = pin.GeometryPool(self.model, self.geom_model, 1)
        for i in range(n_all):
            self.pool.getGeometryData(0).collisionRequests[i].security_margin = fine[i]
            self.coarse_pool.getGeometryData(0).collisionRequests[i].security_margin = coarse[i]
        self.self_pool = pin.GeometryPool(self.model, self.self_geom_model, 1)
        for i in range(len(self.self_geom_model.collisionPairs)):
            self.self_pool.getGeometryData(0).collisionRequests[i].security_margin = self.config.self_pad_m

    def with_config(self, config: CheckerConfig) -> CollisionChecker:
        """The same obstacles and robot (shared, not rebuilt: about 0.3 ms instead of 15-20 ms) with other
        margins and edge steps. ``config.attached_radius_m`` must match: the held apple is geometry."""
        if config.attached_radius_m != self.config.attached_radius_m:
            raise ValueError(f"with_config: attached_radius_m must stay {self.config.attached_radius_m} "
                             f"(got {config.attached_radius_m}); build a new checker for another held apple")
        if config.voxel_m != self.config.voxel_m:
            raise ValueError(f"with_config: voxel_m must stay {self.config.voxel_m} (got {config.voxel_m}); "
                             "build a new checker for other voxels")
        other = object.__new__(CollisionChecker)
        other.__dict__.update(self.__dict__)
        other.config = config
        other.data = self.model.createData()
        other._set_margins()
        other.n_checks = 0
        other.check_time_s = 0.0
        other._verdicts = OrderedDict()  # other margins: other verdicts
        return other

    # ---------------------------------------------------------------- configurations
    @staticmethod
    def within_limits(q: np.ndarray) -> bool:
        return bool((q >= LOWER).all() and (q <= UPPER).all())

    def in_collision(self, q: np.ndarray) -> bool:
        """True if ``q`` collides (with padding) or breaks a joint limit."""
        self.n_checks += 1
        if not self.within_limits(q):
            return True
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=np.float64)
        if self.certifier is not None and self.certifier.free(q, self.config.pad_m, self.config.self_pad_m)[0]:
            self.check_time_s += time.perf_counter() - t0
            return False
        hit = bool(pin.computeCollisions(self.model, self.data, self.geom_model, self.geom_data, q, True))
        self.check_time_s += time.perf_counter() - t0
        return hit

    def _uncertified(self, qs: np.ndarray, env_margin_m: float) -> np.ndarray:
        """Indices of the configurations of ``qs`` (n, 6) that the certifier cannot prove free (all of
        them without one)."""
        if self.certifier is None:
            return np.arange(len(qs))
        return np.nonzero(~self.certifier.free(qs, env_margin_m, self.config.self_pad_m))[0]

    def colliding_pairs(self, q: np.ndarray) -> list[tuple[str, str]]:
        """Names of colliding pairs at ``q`` (diagnostics)."""
        pin.computeCollisions(self.model, self.data, self.geom_model, self.geom_data, np.asarray(q, float), False)
        out = []
        for k, cp in enumerate(self.geom_model.collisionPairs):
            if self.geom_data.collisionResults[k].isCollision():
                out.append((self.geom_model.geometryObjects[cp.first].name,
                            self.geom_model.geometryObjects[cp.second].name))
        return out

    def batch_free(self, qs: np.ndarray) -> bool:
        """True if every configuration in ``qs`` (n, 6) is free at the fine margin and within limits.

        The configurations are taken in order, in chunks that double from ``FIRST_CHUNK``: each chunk is
        certified, and what the certificate cannot prove free goes to coal (one call, stopping at the first
        collision). The first collision ends the batch, so a colliding batch whose collision comes early
        (``path_free`` orders its samples nearest a coarse hit first) costs a few chunks, not a certificate
        of every sample. The verdict is that of checking every configuration."""
        qs = np.asarray(qs, dtype=np.float64)
        if not ((qs >= LOWER).all() and (qs <= UPPER).all()):
            self.n_checks += qs.shape[0]
            return False
        t0 = time.perf_counter()
        start, size = 0, FIRST_CHUNK
        try:
            while start < len(qs):
                part = qs[start:start + size]
                rest = part[self._uncertified(part, self.config.pad_m)]
                res = pin.computeCollisionsInParallel(1, self.pool, np.asfortranarray(rest.T), True, True) \
                    if len(rest) else []
                if np.any(res):
                    # with stop-at-first-in-batch the configurations after a hit are not checked
                    self.n_checks += start + len(part) - len(rest) + int(np.argmax(res)) + 1
                    return False
                start, size = start + len(part), 2 * size
            self.n_checks += len(qs)
            return True
        finally:
            self.check_time_s += time.perf_counter() - t0

    def self_batch_free(self, qs: np.ndarray) -> bool:
        """True if no self pair of any configuration in ``qs`` (n, 6) collides at the fine self margin (the
        obstacles are not looked at): the certificate's self part, then coal on what it cannot prove."""
        if len(qs) == 0:
            return True
        t0 = time.perf_counter()
        try:
            qs = np.ascontiguousarray(qs, dtype=np.float64)
            rest = qs if self.certifier is None else qs[~self.certifier.self_free(qs, self.config.self_pad_m)]
            self.n_checks += len(rest)
            return not (len(rest) and np.any(pin.computeCollisionsInParallel(
                1, self.self_pool, np.asfortranarray(rest.T), True, True)))
        finally:
            self.check_time_s += time.perf_counter() - t0

    # ---------------------------------------------------------------- edges and paths
    @staticmethod
    def param_samples(path: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Samples on a polyline, evenly spaced in its path parameter u (m): the cumulative
        displacement bound, so that no robot point moves more than |u_i - u_j| between samples i and j.
        Both ends are included; no two samples are more than ``step_m`` apart in u. (Compiled: the
        numpy of ``np.linspace`` and ``np.interp`` on the cumulative ``displacement_bound_m``, with the
        same arithmetic; ``tests/test_planner_core.py`` compares them.)"""
        path = np.ascontiguousarray(path, dtype=np.float64)
        return _param_samples(path, rm.displacement_bound_m(np.diff(path, axis=0)), float(step_m))

    def path_free(self, path: np.ndarray) -> bool:
        """Every point of a piecewise-linear joint path keeps ``validator_margin_m`` from the obstacles.

        Two levels: sparse samples at the coarse margin (each free one certifies the path within half a
        coarse step of it), then dense samples at the fine margin only where the coarse level did not
        certify (within half a fine step of an uncertified point). With a certifier, the sparse level is
        the certificate alone; without one, coal at the coarse margin. The coarse margin is for the
        obstacles only: the self pairs keep the fine one there (at a coarse one some pairs are never
        certified), so the dense samples that the sparse level stands for are checked for self-collision
        alone (:meth:`self_batch_free`, mostly the certificate's self part).

        The verdicts of the last ``MEMO_SIZE`` paths are remembered (keyed by the exact path): path
        shortening asks about the same edges again and again.
        """
        path = np.ascontiguousarray(path, dtype=float)
        key = path.tobytes()
        if key in self._verdicts:
            self._verdicts.move_to_end(key)
            return self._verdicts[key]
        verdict = self._path_free(path)
        self._verdicts[key] = verdict
        if len(self._verdicts) > MEMO_SIZE:
            self._verdicts.popitem(last=False)
        return verdict

    def _path_free(self, path: np.ndarray) -> bool:
        if not ((path >= LOWER).all() and (path <= UPPER).all()):
            return False
        cfg = self.config
        bound_m = rm.displacement_bound_m(np.diff(path, axis=0))  # shared by both levels' samples
        qc, uc = _param_samples(path, bound_m, cfg.coarse_step_m)
        self.n_checks += len(qc)
        t0 = time.perf_counter()
        hit_c = np.zeros(len(qc), dtype=bool)
        rest = self._uncertified(qc, cfg.coarse_pad_m)
        if len(rest) and self.certifier is not None:
            # a sparse sample the certificate cannot prove free is left to the dense level, not asked of coal:
            # where coal finds it free at the coarse margin, the certificate passes the dense samples it
            # would have spared nearly always (same verdicts; on 9 harvest queries the dense level asked
            # coal about no more configurations, and coal at the coarse margin had cost 0.11 s of 0.16)
            hit_c[rest] = True
        elif len(rest):
            hit_c[rest] = np.asarray(pin.computeCollisionsInParallel(1, self.coarse_pool, np.asfortranarray(qc[rest].T),
                                                                     True, False), dtype=bool)
        self.check_time_s += time.perf_counter() - t0
        qf, uf = _param_samples(path, bound_m, cfg.step_m)
        if not hit_c.any():
            return self.self_batch_free(qf)
        free_u = uc[~hit_c]
        if len(free_u):
            need = _distance_to_nearest(free_u, uf) > (cfg.coarse_step_m - cfg.step_m) / 2.0
        else:
            need = np.ones(len(uf), dtype=bool)
        if need.any():
            # nearest a coarse hit first: the batch stops at the first collision, and a colliding edge
            # collides there (the verdict does not depend on the order)
            gap = _distance_to_nearest(uc[hit_c], uf[need])
            if not self.batch_free(qf[need][np.argsort(gap, kind="stable")]):
                return False
        return self.self_batch_free(qf[~need])

    def edge_free(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        """Is the straight joint-space edge qa -> qb free (both ends included)?"""
        return self.path_free(np.stack([np.asarray(qa, float), np.asarray(qb, float)]))


@numba.njit(cache=True)
def _param_samples(path, bound_m, step_m):
    """See ``CollisionChecker.param_samples``; ``bound_m``: each segment's displacement bound (m - 1,) (by
    numpy: its dot product rounds as BLAS does). Returns (samples (n + 1, dof), u (n + 1,))."""
    m, dof = path.shape
    u_pts = np.zeros(m)
    for i in range(1, m):
        u_pts[i] = u_pts[i - 1] + bound_m[i - 1]
    total = u_pts[m - 1]
    if total == 0.0:
        return path[:1].copy(), np.zeros(1)
    n = max(1, int(np.ceil(total / step_m)))
    u = np.empty(n + 1)
    step = total / n  # as np.linspace(0, total, n + 1): i * step, and the end exactly
    for i in range(n):
        u[i] = i * step
    u[n] = total
    qs = np.empty((n + 1, dof))
    k = 0  # as np.interp: the segment with u_pts[k] <= x < u_pts[k + 1]; x = total gives the last point
    for i in range(n + 1):
        x = u[i]
        if x >= total:
            for j in range(dof):
                qs[i, j] = path[m - 1, j]
            continue
        while u_pts[k + 1] <= x:
            k += 1
        dx = u_pts[k + 1] - u_pts[k]
        for j in range(dof):
            slope = (path[k + 1, j] - path[k, j]) / dx
            v = slope * (x - u_pts[k]) + path[k, j]
            if np.isnan(v):
                v = slope * (x - u_pts[k + 1]) + path[k + 1, j]
                if np.isnan(v) and path[k, j] == path[k + 1, j]:
                    v = path[k, j]
            qs[i, j] = v
    return qs, u


def _distance_to_nearest(sorted_u: np.ndarray, x: np.ndarray) -> np.ndarray:
    """For each value of ``x``, its distance to the nearest value of the sorted, non-empty ``sorted_u``."""
    j = np.clip(np.searchsorted(sorted_u, x), 1, len(sorted_u)) - 1
    return np.minimum(np.abs(x - sorted_u[j]), np.abs(x - sorted_u[np.minimum(j + 1, len(sorted_u) - 1)]))


def apple_occupancy(scene: PlanningScene, left_out: tuple[int | None, ...]) -> np.ndarray:
    """Centres of the voxels (``apple_resolution_m``) that intersect a non-target apple sphere (exact
    voxel-vs-sphere test) or may intersect its petiole (centre within radius + half a voxel diagonal).
    Duplicates between apples are harmless to the octree."""
    parts = [single_apple_occupancy(scene, aid) for aid in scene.apples
             if aid not in left_out and scene.apple_in_workspace(aid)]  # others are out of the robot's reach
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def single_apple_occupancy(scene: PlanningScene, apple_id: int) -> np.ndarray:
    cache = scene.cache.setdefault("apple_voxels", {})
    if apple_id in cache:
        return cache[apple_id]
    a = scene.apples[apple_id]
    res = scene.config.apple_resolution_m
    out = []
    for p0, p1, r in ((a.centre_base_m, a.centre_base_m, a.radius_m),
                      (a.petiole_p0_base_m, a.petiole_p1_base_m, scene.config.petiole_radius_m)):
        lo = np.floor((np.minimum(p0, p1) - r) / res).astype(int) - 1
        hi = np.floor((np.maximum(p0, p1) + r) / res).astype(int) + 1
        g = np.stack(np.meshgrid(*[np.arange(lo[k], hi[k] + 1) for k in range(3)], indexing="ij"), -1).reshape(-1, 3)
        c = (g + 0.5) * res
        v = p1 - p0
        vv = float(v @ v)
        t = np.clip((c - p0) @ v / vv, 0.0, 1.0) if vv > 0 else np.zeros(len(c))
        nearest_axis = p0 + t[:, None] * v
        if vv > 0:  # capsule: centre within r + half a voxel diagonal (a superset)
            out.append(c[np.linalg.norm(c - nearest_axis, axis=1) <= r + res * np.sqrt(3.0) / 2])
        else:  # sphere: the voxel box's closest point to the centre is inside (exact)
            closest = np.clip(nearest_axis, c - res / 2, c + res / 2)
            out.append(c[np.linalg.norm(closest - nearest_axis, axis=1) <= r])
    cache[apple_id] = np.concatenate(out)
    return cache[apple_id]


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
_BOX_TRIANGLES = np.array([
    [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
    [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def static_cell_mesh(scene: PlanningScene) -> coal.BVHModelOBBRSS:
    """The cell's fixed boxes (platform, ground, collection box) as one triangle BVH, in base_link.

    A triangle mesh reports only surface contact; a robot shape cannot get inside one of these boxes
    without crossing a face between two samples spaced by the edge step (the boxes are larger)."""
    T = np.linalg.inv(np.asarray(scene.config.base_pose_world))
    verts, tris = [], []
    for k, box in enumerate(scene.config.static_boxes):
        corners_world = np.array(box.centre_world_m) + _BOX_CORNERS * np.array(box.half_extents_m)
        verts.append(corners_world @ T[:3, :3].T + T[:3, 3])
        tris.append(_BOX_TRIANGLES + 8 * k)
    mesh = coal.BVHModelOBBRSS()
    v = np.ascontiguousarray(np.concatenate(verts))
    t = np.ascontiguousarray(np.concatenate(tris))
    mesh.beginModel(len(t), len(v))
    mesh.addVertices(v)
    mesh.addTriangles(t)
    mesh.endModel()
    return mesh
