"""A free-space certificate ahead of coal: a quick, conservative test that a configuration is certainly
free, so that coal runs only on the ones it cannot certify. The checker's verdicts do not change.

The robot is covered by spheres (each capsule by spheres along its axis, each box by the spheres around
a grid of sub-boxes; both covers contain the shape), posed by the IK's compiled forward kinematics
(``ik_kernel.joint_frames``). A configuration is certified free when every sphere keeps more than the
pair's margin (``security_margin``) from a lower bound on the distance to:

* the scene's hard voxel boxes: an exact sphere-to-box distance, found by a descent through coarser
  levels of the occupancy (:class:`OccupancyPyramid`), so free space costs a few tests. The checker of a
  target apple drops the hard voxels whose centre lies within its clearing margin of the apple; the
  certificate skips the 1 cm boxes that lie wholly inside that ball (so every voxel of the checker, at any
  ``voxel_m``, that such a box holds was dropped too);
* the apples the checker keeps (not its target, nor its soft apples) and their petioles, each grown by a
  diagonal of the apple voxels that the checker's apple octree is made of
  (``checker.single_apple_occupancy``): exact sphere-to-sphere and sphere-to-segment distances
  (:class:`AppleBounds`). So a gripper at its target apple can be certified;
* the cell's boxes, as solid boxes (the checker has their surface);
* the robot's own shapes of each self-collision pair, and the held apple's sphere.

Each obstacle set here contains the checker's (the hard voxels of every target, at any ``voxel_m``,
lie in the scene's voxels; ``tests/test_planner_certify.py`` checks this on benchmark scenes), so a
certified configuration is one that coal would find free: only the time changes.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pinocchio as pin
from pomona.common.ik_kernel import joint_frames, joint_placements, pose_point
from pomona.services.planner.scene import PlanningScene

__all__ = ["AppleBounds", "Certifier", "OccupancyPyramid", "robot_spheres"]

SQRT3 = math.sqrt(3.0)


class OccupancyPyramid:
    """Occupied voxel boxes (``resolution_m``, on the lattice aligned at the origin; given by their
    integer keys floor(centre / resolution), repeats allowed) and their coarser levels (each cell of
    level k+1 is occupied when one of its 2x2x2 children is), for the distance test of
    :func:`_ball_clear`: is any occupied voxel box within a distance of a point."""

    def __init__(self, voxel_keys: np.ndarray, resolution_m: float) -> None:
        self.resolution_m = float(resolution_m)
        if voxel_keys.shape[0] == 0:
            voxel_keys = np.zeros((0, 3), dtype=np.int64)
        k_lo = voxel_keys.min(axis=0) if len(voxel_keys) else np.zeros(3, dtype=np.int64)
        occ = np.zeros(tuple(int(v) for v in (voxel_keys.max(axis=0) - k_lo + 1)) if len(voxel_keys) else (1, 1, 1),
                       dtype=np.uint8)
        idx = voxel_keys - k_lo
        occ[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
        levels = [occ]
        while max(levels[-1].shape) > 2:
            a = levels[-1]
            pad = [(0, d % 2) for d in a.shape]
            a = np.pad(a, pad)
            up = a[0::2, 0::2, 0::2].copy()  # the OR of the 8 children (faster than a max over axes)
            for di, dj, dk in ((0, 0, 1), (0, 1, 0), (0, 1, 1), (1, 0, 0), (1, 0, 1), (1, 1, 0), (1, 1, 1)):
                up |= a[di::2, dj::2, dk::2]
            levels.append(up)
        self.origin = k_lo * self.resolution_m  # the corner of level-0 cell (0, 0, 0)
        self.shapes = np.array([lv.shape for lv in levels], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum([lv.size for lv in levels])]).astype(np.int64)
        self.cells = np.concatenate([lv.ravel() for lv in levels])
        self.n_occupied = int(occ.sum())

    @classmethod
    def of_scene(cls, scene: PlanningScene) -> OccupancyPyramid:
        """The scene's hard voxels (every target's checker keeps a subset of them, at any ``voxel_m``)."""
        res = scene.config.resolution_m
        return cls(np.floor(scene.hard_voxels_base_m / res).astype(np.int64).reshape(-1, 3), res)


class AppleBounds:
    """Spheres and capsules that contain the apple voxels of the checker's octree, for the apples a checker
    keeps: each voxel of ``checker.single_apple_occupancy`` meets the apple sphere, or has its centre within
    the petiole radius plus half a voxel diagonal of the petiole's axis, so it lies within a voxel diagonal
    (``apple_resolution_m * sqrt(3)``) of the sphere or the petiole capsule; both are grown by that much."""

    def __init__(self, scene: PlanningScene, left_out: tuple[int | None, ...]) -> None:
        grow = scene.config.apple_resolution_m * SQRT3
        # the apples of the checker's octree (``checker.apple_occupancy``): the ones in the workspace
        kept = [a for aid, a in sorted(scene.apples.items()) if aid not in left_out and scene.apple_in_workspace(aid)]
        self.centre = np.array([a.centre_base_m for a in kept], dtype=np.float64).reshape(-1, 3)
        self.radius = np.array([a.radius_m + grow for a in kept], dtype=np.float64)
        self.petiole_p0 = np.array([a.petiole_p0_base_m for a in kept], dtype=np.float64).reshape(-1, 3)
        self.petiole_p1 = np.array([a.petiole_p1_base_m for a in kept], dtype=np.float64).reshape(-1, 3)
        self.petiole_radius = scene.config.petiole_radius_m + grow


def _sphere_cover_capsule(radius: float, half_length: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres (along local z) and radius of spheres whose union contains the capsule."""
    k = max(1, math.ceil(2.0 * half_length / radius)) if half_length > 0 else 0
    if k == 0:
        return np.zeros((1, 3)), np.array([radius])
    z = np.linspace(-half_length, half_length, k + 1)
    s = 2.0 * half_length / k
    centres = np.zeros((k + 1, 3))
    centres[:, 2] = z
    return centres, np.full(k + 1, math.hypot(radius, s / 2.0))


def _sphere_cover_box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres and radii of spheres, one around each sub-box of a grid, whose union contains the box."""
    cell = 2.0 * float(np.min(half))
    n = [max(1, math.ceil(2.0 * h / cell)) for h in half]
    sub = np.array([h / k for h, k in zip(half, n, strict=True)])
    axes = [np.linspace(-h + s, h - s, k) for h, s, k in zip(half, sub, n, strict=True)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return g, np.full(len(g), float(np.linalg.norm(sub)))


def robot_spheres(geom_model: pin.GeometryModel, robot_ids: list[int]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Covering spheres of the given geometry objects: (parent joint (n,), centre in that joint's frame
    (n, 3), radius (n,), geometry object id (n,)). Capsules, boxes and spheres only."""
    import coal

    joint, centre, radius, owner = [], [], [], []
    for gid in robot_ids:
        go = geom_model.geometryObjects[gid]
        g = go.geometry
        if isinstance(g, coal.Capsule):
            c, r = _sphere_cover_capsule(float(g.radius), float(g.halfLength))
        elif isinstance(g, coal.Box):
            c, r = _sphere_cover_box(np.asarray(g.halfSide, float))
        elif isinstance(g, coal.Sphere):
            c, r = np.zeros((1, 3)), np.array([float(g.radius)])
        else:
            raise ValueError(f"robot_spheres: geometry {go.name!r} is a {type(g).__name__}; expected a "
                             "capsule, box or sphere")
        M = go.placement.homogeneous
        joint += [int(go.parentJoint)] * len(r)
        centre.append(c @ M[:3, :3].T + M[:3, 3])
        radius.append(r)
        owner += [gid] * len(r)
    return (np.array(joint, dtype=np.int64), np.concatenate(centre), np.concatenate(radius),
            np.array(owner, dtype=np.int64))


class Certifier:
    """Certificates for one checker's geometry and pairs (see the module docstring).

    Two levels of spheres: one around each shape, tried first, and the shape's cover, tried only where
    the one around it is too close to something."""

    def __init__(self, scene: PlanningScene, model: pin.Model, geom_model: pin.GeometryModel,
                 env_pairs: list[tuple[int, int]], self_pairs: list[tuple[int, int]],
                 env_kind: dict[int, int], left_out_apples: tuple[int | None, ...] = (),
                 cleared: tuple[np.ndarray, float] | None = None) -> None:
        """``env_pairs`` / ``self_pairs``: (geometry id, geometry id) as the checker has them, robot (or
        held apple) first in an env pair; ``env_kind``: env geometry id -> 1 (hard voxels), 2 (apples)
        or 4 (the cell's boxes); ``left_out_apples``: the apples that the checker's apple octree lacks
        (its target and soft apples); ``cleared``: the ball in which the checker dropped every hard
        voxel whose centre lies (``PlanningScene.cleared_ball``), or None."""
        cache = scene.cache.setdefault("certifier", {})
        if "pyramid" not in cache:
            cache["pyramid"] = OccupancyPyramid.of_scene(scene)
            cache["boxes"] = _cell_boxes(scene)
        self.pyramid: OccupancyPyramid = cache["pyramid"]
        self.boxes = cache["boxes"]
        apples_key = ("apples", frozenset(left_out_apples))
        if apples_key not in cache:
            cache[apples_key] = AppleBounds(scene, tuple(left_out_apples))
        self.apples: AppleBounds = cache[apples_key]
        # a 1 cm box lies wholly in the cleared ball when its centre is within the radius less half a diagonal
        self.hole = np.array([0.0, 0.0, 0.0, -1.0])
        if cleared is not None:
            inner = cleared[1] - self.pyramid.resolution_m * SQRT3 / 2
            if inner > 0:
                self.hole = np.array([*np.asarray(cleared[0], dtype=np.float64), inner])
        # the shapes nearest the gripper first: near obstacles they fail first, which ends a configuration
        # that cannot be certified sooner (the verdicts do not depend on the order)
        robot_ids = sorted({a for a, _ in env_pairs} | {x for p in self_pairs for x in p},
                           key=lambda g: (-int(geom_model.geometryObjects[g].parentJoint), g))
        joint, self.centre, self.radius, owner = robot_spheres(geom_model, robot_ids)
        # per shape: its spheres' index range, a sphere around them (centred on their mean), its joint, and
        # which obstacle sets it meets
        n = len(robot_ids)
        self.shape_range = np.zeros((n, 2), dtype=np.int64)
        self.shape_centre = np.zeros((n, 3))
        self.shape_radius = np.zeros(n)
        self.shape_joint = np.zeros(n, dtype=np.int64)
        self.shape_kinds = np.zeros(n, dtype=np.int64)
        index = {gid: k for k, gid in enumerate(robot_ids)}
        for k, gid in enumerate(robot_ids):
            ii = np.nonzero(owner == gid)[0]
            self.shape_range[k] = ii[0], ii[-1] + 1  # robot_spheres keeps each shape's spheres together
            c = self.centre[ii].mean(axis=0)
            self.shape_centre[k] = c
            self.shape_radius[k] = float(np.max(np.linalg.norm(self.centre[ii] - c, axis=1) + self.radius[ii]))
            self.shape_joint[k] = joint[ii[0]]  # every sphere of a shape is on its joint
        for a, e in env_pairs:
            self.shape_kinds[index[a]] |= env_kind[e]
        self.shape_pairs = np.array([(index[a], index[b]) for a, b in self_pairs], dtype=np.int64).reshape(-1, 2)
        self.M_joint = joint_placements(model)

    def free(self, qs: np.ndarray, env_margin_m: float, self_margin_m: float) -> np.ndarray:
        """(n,) bool: True where configuration ``qs[i]`` is certainly free at these margins."""
        qs = np.ascontiguousarray(np.atleast_2d(qs), dtype=np.float64)
        p, a = self.pyramid, self.apples
        return _certify(qs, self.M_joint, self.centre, self.radius, self.shape_range, self.shape_joint,
                        self.shape_centre, self.shape_radius, self.shape_kinds, self.shape_pairs, p.cells, p.offsets,
                        p.shapes, p.origin, p.resolution_m, self.hole, self.boxes, a.centre, a.radius, a.petiole_p0,
                        a.petiole_p1, a.petiole_radius, env_margin_m, self_margin_m)

    def self_free(self, qs: np.ndarray, self_margin_m: float) -> np.ndarray:
        """(n,) bool: True where configuration ``qs[i]`` certainly keeps more than ``self_margin_m`` between the
        shapes of every self pair (the obstacles are not looked at)."""
        qs = np.ascontiguousarray(np.atleast_2d(qs), dtype=np.float64)
        return _certify_self(qs, self.M_joint, self.centre, self.radius, self.shape_range, self.shape_joint,
                             self.shape_centre, self.shape_radius, self.shape_pairs, self_margin_m)


def _cell_boxes(scene: PlanningScene) -> np.ndarray:
    """The cell's boxes in base_link, (m, 15): centre, half extents, rotation (row-major; its columns are
    the box's axes)."""
    T = np.linalg.inv(np.asarray(scene.config.base_pose_world))
    boxes = []
    for b in scene.config.static_boxes:
        c = T[:3, :3] @ np.array(b.centre_world_m) + T[:3, 3]
        boxes.append([*c, *b.half_extents_m, *T[:3, :3].ravel()])
    return np.array(boxes, dtype=np.float64).reshape(-1, 15)


@numba.njit(cache=True)
def _ball_clear(p, d, cells, offsets, shapes, origin, res, hole, stack):
    """True when no occupied voxel box lies within distance ``d`` of point ``p``: a descent from the top
    level, into the occupied cells whose box is within ``d`` (``stack``: scratch, (>= 8 * levels + 8, 4)).
    A level-0 box whose centre lies within ``hole[3]`` of ``hole[:3]`` counts as free (none: -1)."""
    top = shapes.shape[0] - 1
    n = 0
    for i in range(shapes[top, 0]):
        for j in range(shapes[top, 1]):
            for k in range(shapes[top, 2]):
                stack[n, 0], stack[n, 1], stack[n, 2], stack[n, 3] = top, i, j, k
                n += 1
    while n > 0:
        n -= 1
        lv, i, j, k = stack[n, 0], stack[n, 1], stack[n, 2], stack[n, 3]
        sx, sy, sz = shapes[lv, 0], shapes[lv, 1], shapes[lv, 2]
        if i >= sx or j >= sy or k >= sz:
            continue
        if cells[offsets[lv] + (i * sy + j) * sz + k] == 0:
            continue
        size = res * (1 << lv)
        d2 = 0.0
        for a in range(3):
            c = i if a == 0 else (j if a == 1 else k)
            lo = origin[a] + c * size
            if p[a] < lo:
                d2 += (lo - p[a]) ** 2
            elif p[a] > lo + size:
                d2 += (p[a] - lo - size) ** 2
        if d2 > d * d:
            continue
        if lv == 0:
            if hole[3] > 0.0:
                hx = origin[0] + (i + 0.5) * res - hole[0]
                hy = origin[1] + (j + 0.5) * res - hole[1]
                hz = origin[2] + (k + 0.5) * res - hole[2]
                if hx * hx + hy * hy + hz * hz <= hole[3] * hole[3]:
                    continue
            return False
        for di in range(2):
            for dj in range(2):
                for dk in range(2):
                    stack[n, 0], stack[n, 1], stack[n, 2], stack[n, 3] = lv - 1, 2 * i + di, 2 * j + dj, 2 * k + dk
                    n += 1
    return True


@numba.njit(cache=True)
def _apples_clear(p, d, apple_c, apple_r, pet_p0, pet_p1, pet_r):
    """True when the ball of radius ``d`` at ``p`` is clear of every (grown) apple sphere and petiole."""
    for i in range(apple_r.shape[0]):
        dx, dy, dz = p[0] - apple_c[i, 0], p[1] - apple_c[i, 1], p[2] - apple_c[i, 2]
        reach = apple_r[i] + d
        if dx * dx + dy * dy + dz * dz <= reach * reach:
            return False
        vx, vy, vz = pet_p1[i, 0] - pet_p0[i, 0], pet_p1[i, 1] - pet_p0[i, 1], pet_p1[i, 2] - pet_p0[i, 2]
        wx, wy, wz = p[0] - pet_p0[i, 0], p[1] - pet_p0[i, 1], p[2] - pet_p0[i, 2]
        vv = vx * vx + vy * vy + vz * vz
        t = 0.0
        if vv > 0.0:
            t = min(1.0, max(0.0, (wx * vx + wy * vy + wz * vz) / vv))
        ex, ey, ez = wx - t * vx, wy - t * vy, wz - t * vz
        reach = pet_r + d
        if ex * ex + ey * ey + ez * ez <= reach * reach:
            return False
    return True


@numba.njit(cache=True)
def _env_clear(p, need, kinds, cells, offsets, shapes, origin, res, hole, boxes, apple_c, apple_r, pet_p0, pet_p1,
               pet_r, stack):
    """Is the ball of radius ``need`` at ``p`` clear of the obstacle sets in ``kinds``?"""
    if kinds & 1 and not _ball_clear(p, need, cells, offsets, shapes, origin, res, hole, stack):
        return False
    if kinds & 2 and not _apples_clear(p, need, apple_c, apple_r, pet_p0, pet_p1, pet_r):
        return False
    if kinds & 4:
        for b in range(boxes.shape[0]):
            d2 = 0.0
            for ax in range(3):
                # the point in the box's axes (rotation row-major at 6..14: its columns are the box axes)
                loc = ((p[0] - boxes[b, 0]) * boxes[b, 6 + ax] + (p[1] - boxes[b, 1]) * boxes[b, 9 + ax]
                       + (p[2] - boxes[b, 2]) * boxes[b, 12 + ax])
                e = abs(loc) - boxes[b, 3 + ax]
                if e > 0.0:
                    d2 += e * e
            if d2 <= need * need:
                return False
    return True


@numba.njit(cache=True)
def _certify(qs, M_joint, centre, radius, shape_range, shape_joint, shape_centre, shape_radius, shape_kinds,
             shape_pairs, cells, offsets, shapes, origin, res, hole, boxes, apple_c, apple_r, pet_p0, pet_p1, pet_r,
             env_margin, self_margin):
    n, nq = qs.shape
    ns, nshape = radius.shape[0], shape_radius.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    T_joint = np.empty((nq + 1, 4, 4))
    world = np.empty((ns, 3))
    posed = np.zeros(ns, dtype=np.bool_)  # a sphere's world centre is computed when first needed
    shape_world = np.empty((nshape, 3))
    stack = np.empty((64 * (shapes.shape[0] + 1) + 64, 4), dtype=np.int64)
    for s in range(n):
        joint_frames(qs[s], M_joint, nq, T_joint)  # T_joint[0]: base, T_joint[i]: joint i's frame
        posed[:] = False
        ok = True
        for h in range(nshape):  # each shape against the obstacles: its sphere, else its cover
            pose_point(T_joint, shape_joint[h], shape_centre[h], shape_world[h])
            if _env_clear(shape_world[h], shape_radius[h] + env_margin, shape_kinds[h], cells, offsets, shapes,
                          origin, res, hole, boxes, apple_c, apple_r, pet_p0, pet_p1, pet_r, stack):
                continue
            for k in range(shape_range[h, 0], shape_range[h, 1]):
                pose_point(T_joint, shape_joint[h], centre[k], world[k])
                posed[k] = True
                if not _env_clear(world[k], radius[k] + env_margin, shape_kinds[h], cells, offsets, shapes, origin,
                                  res, hole, boxes, apple_c, apple_r, pet_p0, pet_p1, pet_r, stack):
                    ok = False
                    break
            if not ok:
                break
        if ok:
            ok = _self_clear(T_joint, centre, radius, shape_range, shape_joint, shape_world, shape_radius, shape_pairs,
                             self_margin, world, posed)
        out[s] = ok
    return out


@numba.njit(cache=True)
def _self_clear(T_joint, centre, radius, shape_range, shape_joint, shape_world, shape_radius, shape_pairs, self_margin,
                world, posed):
    """Does every self pair keep more than ``self_margin`` apart at the posed joints ``T_joint``? The two shapes'
    spheres first, else their covers. ``shape_world``: every shape's sphere centre, posed; ``world`` / ``posed``:
    the cover spheres' centres, posed where ``posed`` says so (this poses the others it needs)."""
    for m in range(shape_pairs.shape[0]):
        ha, hb = shape_pairs[m, 0], shape_pairs[m, 1]
        dx = shape_world[ha, 0] - shape_world[hb, 0]
        dy = shape_world[ha, 1] - shape_world[hb, 1]
        dz = shape_world[ha, 2] - shape_world[hb, 2]
        if math.sqrt(dx * dx + dy * dy + dz * dz) - shape_radius[ha] - shape_radius[hb] > self_margin:
            continue
        for a in range(shape_range[ha, 0], shape_range[ha, 1]):
            if not posed[a]:
                pose_point(T_joint, shape_joint[ha], centre[a], world[a])
                posed[a] = True
            for b in range(shape_range[hb, 0], shape_range[hb, 1]):
                if not posed[b]:
                    pose_point(T_joint, shape_joint[hb], centre[b], world[b])
                    posed[b] = True
                dx, dy, dz = world[a, 0] - world[b, 0], world[a, 1] - world[b, 1], world[a, 2] - world[b, 2]
                if math.sqrt(dx * dx + dy * dy + dz * dz) - radius[a] - radius[b] <= self_margin:
                    return False
    return True


@numba.njit(cache=True)
def _certify_self(qs, M_joint, centre, radius, shape_range, shape_joint, shape_centre, shape_radius, shape_pairs,
                  self_margin):
    """(n,) bool: the self pairs alone certified at ``self_margin`` (no obstacles)."""
    n, nq = qs.shape
    ns, nshape = radius.shape[0], shape_radius.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    T_joint = np.empty((nq + 1, 4, 4))
    world = np.empty((ns, 3))
    posed = np.zeros(ns, dtype=np.bool_)
    shape_world = np.empty((nshape, 3))
    for s in range(n):
        joint_frames(qs[s], M_joint, nq, T_joint)
        posed[:] = False
        for h in range(nshape):
            pose_point(T_joint, shape_joint[h], shape_centre[h], shape_world[h])
        out[s] = _self_clear(T_joint, centre, radius, shape_range, shape_joint, shape_world, shape_radius, shape_pairs,
                             self_margin, world, posed)
    return out
