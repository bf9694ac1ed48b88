"""An independent check of a final trajectory, with python-fcl and a KD-tree of the raw hard points.

Shares no code with ``checker.py`` (nor with ``common/robot.py``, which the checker uses): its own
forward kinematics straight from ``common/robot_description``'s numbers (in numpy, ``batched_link_poses``,
and compiled for its shapes, ``posed_shapes``), its own unpadded shapes, the raw hard points instead of
the checker's voxels (a point inside a robot shape is a hit), exact fcl apple spheres, petiole cylinders
and cell boxes. It samples the timed trajectory itself,
refined so that no robot point moves more than ``resolution_m`` (4 mm) between samples (a Lipschitz
bound with its own constants). Self-collision too: every pair of shapes on different bodies except the
adjacent ones of ``robot_description.DISABLED_COLLISION_PAIRS`` (the camera and fingers count as the gripper
body), and a held apple against the links up to the forearm; the robot shapes are unpadded there as well.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import fcl
import numba
import numpy as np
from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory
from pomona.services.planner.scene import PlanningScene

BLOCK = 8  # samples asked about together first by the KD-tree prefilter (TrajectoryValidator._near_points)
# distance from each joint axis to the farthest robot point beyond it, plus a safety factor
_REACH_M_PER_RAD = np.array([0.96, 0.93, 0.63, 0.41, 0.37, 0.14])


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _tf(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


_JOINT_ORIGINS = [_tf(_rpy(*j.rpy), j.xyz) for j in rd.ARM_JOINTS]
_FIXED = {f.name: (f.parent, _tf(_rpy(*f.rpy), f.xyz)) for f in rd.FIXED_FRAMES}


def link_poses(q: np.ndarray) -> dict[str, np.ndarray]:
    """T_base_link for every link and fixed frame, by plain matrix products."""
    out = {"base_link": np.eye(4)}
    T = np.eye(4)
    for j, origin, qi in zip(rd.ARM_JOINTS, _JOINT_ORIGINS, q, strict=True):
        c, s = np.cos(qi), np.sin(qi)
        T = T @ origin @ _tf(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), (0, 0, 0))
        out[j.child] = T
    for name, (parent, Tf) in _FIXED.items():
        out[name] = out[parent] @ Tf
    return out


def _robot_shapes() -> list[tuple[str, fcl.CollisionGeometry, np.ndarray, np.ndarray]]:
    """(link, fcl geometry, T_link_shape, size): capsule size (radius, half length), box half extents."""
    shapes = []
    for c in rd.CAPSULES:
        p0, p1 = np.array(c.p0), np.array(c.p1)
        d = p1 - p0
        z = d / np.linalg.norm(d)
        x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        L = float(np.linalg.norm(d))
        shapes.append((c.link, fcl.Capsule(c.radius_m, L), _tf(R, (p0 + p1) / 2), np.array([c.radius_m, L / 2])))
    b = rd.GRIPPER_BODY_BOX
    shapes.append((b.link, fcl.Box(*(2 * np.array(b.half_extents))), _tf(_rpy(*b.rpy), b.centre),
                   np.array(b.half_extents)))
    cb = rd.CAMERA_BOX
    shapes.append(("camera_link", fcl.Box(*(2 * np.array(cb.half_extents))), _tf(np.eye(3), cb.centre),
                   np.array(cb.half_extents)))
    # open fingers: from the finger roots (inside) to the open envelope, body top to fingertips
    z0, z1 = rd.FINGER_Z_RANGE_M
    y_in, y_out = rd.FINGER_ROOT_Y_M - rd.FINGER_HALF_THICKNESS_M, 0.0925
    for sgn in (1.0, -1.0):
        half = np.array([rd.FINGER_HALF_THICKNESS_M, (y_out - y_in) / 2, (z1 - z0) / 2])
        shapes.append(("gripper_base_link", fcl.Box(*(2 * half)),
                       _tf(np.eye(3), (0.0, sgn * (y_in + y_out) / 2, (z0 + z1) / 2)), half))
    return shapes


@dataclass
class ValidationResult:
    ok: bool
    n_samples: int
    first_hit_time_s: float | None = None
    hit: str = ""


def batched_link_poses(qs: np.ndarray) -> dict[str, np.ndarray]:
    """``link_poses`` for many configurations at once: (n, 4, 4) per frame."""
    n = len(qs)
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    out = {"base_link": T.copy()}
    for k, (j, origin) in enumerate(zip(rd.ARM_JOINTS, _JOINT_ORIGINS, strict=True)):
        c, s = np.cos(qs[:, k])[:, None], np.sin(qs[:, k])[:, None]
        A = _times_constant(T, origin)  # then the turn about the joint's z axis mixes columns 0 and 1
        T = A.copy()
        T[:, :, 0] = A[:, :, 0] * c + A[:, :, 1] * s
        T[:, :, 1] = A[:, :, 1] * c - A[:, :, 0] * s
        out[j.child] = T
    for name, (parent, Tf) in _FIXED.items():
        out[name] = _times_constant(out[parent], Tf)
    return out


# the frames of link_poses in one array: base_link, the joints' child links, then the fixed frames (each
# after its parent, as link_poses computes them)
_FRAME_NAMES = ("base_link", *(j.child for j in rd.ARM_JOINTS), *_FIXED)
_FRAME_INDEX = {name: i for i, name in enumerate(_FRAME_NAMES)}
_JOINT_ORIGIN_STACK = np.ascontiguousarray(np.stack(_JOINT_ORIGINS))
_FIXED_PARENT = np.array([_FRAME_INDEX[parent] for parent, _ in _FIXED.values()], dtype=np.int64)
_FIXED_T = np.ascontiguousarray(np.stack([Tf for _, Tf in _FIXED.values()])).reshape(-1, 4, 4)


def posed_shapes(qs: np.ndarray, frame_index: np.ndarray, T_local: np.ndarray) -> np.ndarray:
    """(shapes, n, 4, 4): T_base_shape of each shape (on frame ``_FRAME_NAMES[frame_index[h]]``, at
    ``T_local[h]`` in it) at each configuration of ``qs`` (n, 6). The products of ``batched_link_poses``
    compiled into one pass; ``tests/test_planner_core.py`` holds the two together."""
    qs = np.ascontiguousarray(qs, dtype=np.float64).reshape(-1, 6)
    out = np.empty((len(frame_index), len(qs), 4, 4))
    _posed_shapes(qs, _JOINT_ORIGIN_STACK, _FIXED_PARENT, _FIXED_T, frame_index, T_local, out)
    return out


@numba.njit(cache=True)
def _matmul4(A, B, out):
    for i in range(4):
        for j in range(4):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j] + A[i, 3] * B[3, j]


@numba.njit(cache=True)
def _posed_shapes(qs, joint_origin, fixed_parent, fixed_T, frame_index, T_local, out):
    nj, nfix = joint_origin.shape[0], fixed_T.shape[0]
    F = np.empty((1 + nj + nfix, 4, 4))
    A = np.empty((4, 4))
    for s in range(qs.shape[0]):
        F[0] = 0.0
        for d in range(4):
            F[0, d, d] = 1.0
        for k in range(nj):
            _matmul4(F[k], joint_origin[k], A)  # then the turn about the joint's z axis mixes columns 0 and 1
            c, sn = np.cos(qs[s, k]), np.sin(qs[s, k])
            for i in range(4):
                F[k + 1, i, 0] = A[i, 0] * c + A[i, 1] * sn
                F[k + 1, i, 1] = A[i, 1] * c - A[i, 0] * sn
                F[k + 1, i, 2] = A[i, 2]
                F[k + 1, i, 3] = A[i, 3]
        for f in range(nfix):
            _matmul4(F[fixed_parent[f]], fixed_T[f], F[1 + nj + f])
        for h in range(frame_index.shape[0]):
            _matmul4(F[frame_index[h]], T_local[h], out[h, s])


def _times_constant(T: np.ndarray, M: np.ndarray) -> np.ndarray:
    """T[i] @ M for a stack T (n, 4, 4) and one M (4, 4), as one (4n, 4) x (4, 4) product."""
    return (T.reshape(-1, 4) @ M).reshape(T.shape)


@dataclass(frozen=True)
class _Shape:
    link: str
    kind: str  # capsule | box | sphere
    size: np.ndarray  # capsule (radius, half_length); box half extents; sphere (radius,)
    T_local: np.ndarray
    fcl_geom: fcl.CollisionGeometry


def _validator_shapes(attached_radius_m: float) -> list[_Shape]:
    out = []
    for link, geom, T, size in _robot_shapes():
        out.append(_Shape(link, "capsule" if isinstance(geom, fcl.Capsule) else "box", size, T, geom))
    if attached_radius_m > 0:
        out.append(_Shape("tool_frame", "sphere", np.array([attached_radius_m]), np.eye(4),
                          fcl.Sphere(attached_radius_m)))
    return out


_GRIPPER_BODY = ("gripper_base_link", "camera_link")  # rigidly one body for self-collision
_HELD_APPLE_MEETS = ("base_link", "shoulder_link", "arm_link", "forearm_link")  # the rest hold it or are beside it


def _self_pairs(shapes: list[_Shape]) -> list[tuple[int, int]]:
    """Index pairs of ``shapes`` to test for self-collision (see the module docstring)."""
    disabled = {frozenset(p) for p in rd.DISABLED_COLLISION_PAIRS}

    def body(link: str) -> str:
        return "gripper_base_link" if link in _GRIPPER_BODY else link

    out = []
    for i, j in itertools.combinations(range(len(shapes)), 2):
        a, b = shapes[i], shapes[j]
        if "sphere" in (a.kind, b.kind):  # the held apple
            other = b if a.kind == "sphere" else a
            if other.link in _HELD_APPLE_MEETS:
                out.append((i, j))
        elif body(a.link) != body(b.link) and frozenset((body(a.link), body(b.link))) not in disabled:
            out.append((i, j))
    return out


@numba.njit(cache=True)
def _self_near(C, axis, bound, cap_half_radius, pairs):
    """(pairs, n) bool: the samples where the two shapes of a self pair may touch: their bounding spheres
    meet and, for each that is a capsule, the other's bounding sphere comes within its radius of its axis.
    ``C`` / ``axis``: (shapes, n, 3) centres and unit axes (local z); ``bound``: bounding-sphere radii."""
    n_pairs, n = pairs.shape[0], C.shape[1]
    near = np.zeros((n_pairs, n), dtype=np.bool_)
    for m in range(n_pairs):
        i, j = pairs[m, 0], pairs[m, 1]
        reach = bound[i] + bound[j]
        for s in range(n):
            dx, dy, dz = C[i, s, 0] - C[j, s, 0], C[i, s, 1] - C[j, s, 1], C[i, s, 2] - C[j, s, 2]
            if dx * dx + dy * dy + dz * dz > reach * reach:
                continue
            ok = True
            for a, b in ((i, j), (j, i)):
                if cap_half_radius[a, 0] == 0.0:
                    continue
                h, r = cap_half_radius[a, 1], cap_half_radius[a, 2]
                wx, wy, wz = C[b, s, 0] - C[a, s, 0], C[b, s, 1] - C[a, s, 1], C[b, s, 2] - C[a, s, 2]
                t = wx * axis[a, s, 0] + wy * axis[a, s, 1] + wz * axis[a, s, 2]
                t = min(h, max(-h, t))
                ex, ey, ez = wx - t * axis[a, s, 0], wy - t * axis[a, s, 1], wz - t * axis[a, s, 2]
                if ex * ex + ey * ey + ez * ez > (r + bound[b]) ** 2:
                    ok = False
                    break
            near[m, s] = ok
    return near


def aabb_overlaps(lo: np.ndarray, hi: np.ndarray, prim_lo: np.ndarray, prim_hi: np.ndarray,
                  prim_ok: np.ndarray | None = None, block: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(sample i, primitive k) for every overlap of the boxes ``lo[i]..hi[i]`` (n, 3) with
    ``prim_lo[k]..prim_hi[k]`` (m, 3), in row-major order (by i, then k), as ``np.nonzero`` of the full
    n x m overlap matrix gives them. The union of all the boxes is tested first, then blocks of ``block``
    consecutive samples with their union box, so only primitives near a block are tested sample by
    sample. ``prim_ok`` (m,) masks out primitives. (Compiled: ``_aabb_overlaps``; the tests hold it to
    the full matrix.)"""
    n, m = lo.shape[0], prim_lo.shape[0]
    if n == 0 or m == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    ok = np.ones(m, dtype=np.bool_) if prim_ok is None else np.ascontiguousarray(prim_ok, dtype=np.bool_)
    f = np.float64
    i, k = _aabb_overlaps(np.ascontiguousarray(lo, f), np.ascontiguousarray(hi, f), np.ascontiguousarray(prim_lo, f),
                          np.ascontiguousarray(prim_hi, f), ok, max(1, int(block)))
    return i.astype(np.intp, copy=False), k.astype(np.intp, copy=False)


@numba.njit(cache=True)
def _boxes_meet(alo, ahi, blo, bhi):
    return (alo[0] <= bhi[0] and alo[1] <= bhi[1] and alo[2] <= bhi[2]
            and ahi[0] >= blo[0] and ahi[1] >= blo[1] and ahi[2] >= blo[2])


@numba.njit(cache=True)
def _aabb_overlaps(lo, hi, prim_lo, prim_hi, prim_ok, block):
    """See ``aabb_overlaps``: the union box, then each block's union box, then each sample of a block
    against the primitives that met the block's box, in order."""
    n, m = lo.shape[0], prim_lo.shape[0]
    ulo, uhi = lo[0].copy(), hi[0].copy()
    for i in range(1, n):
        for a in range(3):
            ulo[a] = min(ulo[a], lo[i, a])
            uhi[a] = max(uhi[a], hi[i, a])
    keep = np.empty(m, dtype=np.int64)
    nk = 0
    for k in range(m):
        if prim_ok[k] and _boxes_meet(ulo, uhi, prim_lo[k], prim_hi[k]):
            keep[nk] = k
            nk += 1
    out_i = np.empty(n * nk, dtype=np.int64)
    out_k = np.empty(n * nk, dtype=np.int64)
    count = 0
    near = np.empty(nk, dtype=np.int64)
    blo, bhi = np.empty(3), np.empty(3)
    for s0 in range(0, n, block):
        s1 = min(n, s0 + block)
        blo[:] = lo[s0]
        bhi[:] = hi[s0]
        for i in range(s0 + 1, s1):
            for a in range(3):
                blo[a] = min(blo[a], lo[i, a])
                bhi[a] = max(bhi[a], hi[i, a])
        nn = 0
        for j in range(nk):
            if _boxes_meet(blo, bhi, prim_lo[keep[j]], prim_hi[keep[j]]):
                near[nn] = keep[j]
                nn += 1
        for i in range(s0, s1):
            for j in range(nn):
                if _boxes_meet(lo[i], hi[i], prim_lo[near[j]], prim_hi[near[j]]):
                    out_i[count] = i
                    out_k[count] = near[j]
                    count += 1
    return out_i[:count].copy(), out_k[:count].copy()


class TrajectoryValidator:
    """Built once per (scene, target apple, held apple); checks any number of trajectories.

    Obstacles: the raw hard points (a KD-tree; a hit is a point inside a robot shape), exact fcl
    spheres and cylinders for the other apples and petioles, fcl boxes for the cell. Robot shapes are
    unpadded. All samples of a trajectory are posed at once (batched FK); fcl's exact test runs only on
    (sample, shape, object) triples whose bounding boxes overlap.
    """

    def __init__(self, scene: PlanningScene, target_apple_id: int | None = None, attached_radius_m: float = 0.0,
                 resolution_m: float = 0.004, soft_apple_ids: tuple[int, ...] = ()) -> None:
        from scipy.spatial import cKDTree

        self.resolution_m = resolution_m
        clear = scene.config.held_clear_margin_m if attached_radius_m > 0 else None
        self.points = scene.hard_points_excluding(target_apple_id, clear)
        self.tree = cKDTree(self.points) if len(self.points) else None
        prims: list[tuple[str, fcl.CollisionObject, np.ndarray, np.ndarray, bool]] = []  # name, obj, lo, hi, cell
        for a in scene.apples.values():
            if a.apple_id == target_apple_id or a.apple_id in soft_apple_ids:
                continue
            r = a.radius_m
            prims.append((f"apple_{a.apple_id}", fcl.CollisionObject(fcl.Sphere(r), fcl.Transform(a.centre_base_m)),
                          a.centre_base_m - r, a.centre_base_m + r, False))
            d = a.petiole_p1_base_m - a.petiole_p0_base_m
            z = d / np.linalg.norm(d)
            x = np.cross([1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            R = np.column_stack([x, np.cross(z, x), z])
            rp = scene.config.petiole_radius_m
            lo = np.minimum(a.petiole_p0_base_m, a.petiole_p1_base_m) - rp
            hi = np.maximum(a.petiole_p0_base_m, a.petiole_p1_base_m) + rp
            prims.append((f"petiole_{a.apple_id}", fcl.CollisionObject(
                fcl.Cylinder(rp, float(np.linalg.norm(d))),
                fcl.Transform(R, (a.petiole_p0_base_m + a.petiole_p1_base_m) / 2)), lo, hi, False))
        T_base_world = np.linalg.inv(np.asarray(scene.config.base_pose_world))
        for b in scene.config.static_boxes:
            c = T_base_world[:3, :3] @ np.array(b.centre_world_m) + T_base_world[:3, 3]
            ext = np.abs(T_base_world[:3, :3]) @ np.array(b.half_extents_m)
            prims.append((b.name, fcl.CollisionObject(fcl.Box(*(2 * np.array(b.half_extents_m))),
                                                      fcl.Transform(T_base_world[:3, :3], c)), c - ext, c + ext, True))
        self.prims = prims
        self.prim_lo = np.array([p[2] for p in prims]).reshape(-1, 3)
        self.prim_hi = np.array([p[3] for p in prims]).reshape(-1, 3)
        self.prim_cell = np.array([p[4] for p in prims], dtype=bool)
        self.shapes = _validator_shapes(attached_radius_m)
        self._shape_frame = np.array([_FRAME_INDEX[sh.link] for sh in self.shapes], dtype=np.int64)
        self._shape_T_local = np.ascontiguousarray(np.stack([sh.T_local for sh in self.shapes]), dtype=np.float64)
        self.self_pairs = _self_pairs(self.shapes)
        self._self_pair_array = np.array(self.self_pairs, dtype=np.int64).reshape(-1, 2)
        # per shape: is a capsule, its half length and radius (0 for the other kinds), for _self_near
        self._cap_half_radius = np.array([(1.0, sh.size[1], sh.size[0]) if sh.kind == "capsule" else (0.0, 0.0, 0.0)
                                          for sh in self.shapes]).reshape(-1, 3)

    def samples(self, traj: JointTrajectory) -> tuple[np.ndarray, np.ndarray]:
        """Points on the trajectory's polyline (what the arm interpolates), evenly spaced along it so
        that no robot point moves more than ``resolution_m`` between samples; with their times."""
        P, t = traj.positions_rad, traj.times_s
        d = np.abs(np.diff(P, axis=0)) @ _REACH_M_PER_RAD
        u_pts = np.concatenate([[0.0], np.cumsum(d)])
        if u_pts[-1] == 0.0:
            return t[:1].copy(), P[:1].copy()
        keep = np.concatenate([[True], d > 0])  # u must increase for the interpolation
        u = np.linspace(0.0, u_pts[-1], max(1, int(np.ceil(u_pts[-1] / self.resolution_m))) + 1)
        qs = np.stack([np.interp(u, u_pts[keep], P[keep, j]) for j in range(P.shape[1])], axis=1)
        return np.interp(u, u_pts[keep], t[keep]), qs

    def hits(self, qs: np.ndarray, consecutive: bool = False) -> list[tuple[int, str]]:
        """(sample index, what) for every colliding sample found (one per shape and obstacle kind).

        ``consecutive``: ``qs`` are :meth:`samples` of one trajectory (no robot point moves more than
        ``resolution_m`` from one to the next), which lets the KD-tree prefilter ask about blocks of
        them first (``_near_points``); any other ``qs`` are asked about one by one."""
        T_shapes = posed_shapes(qs, self._shape_frame, self._shape_T_local)
        found: list[tuple[int, str]] = []
        posed: list[tuple[np.ndarray, np.ndarray, float]] = []  # per shape: centres, rotations, bounding radius
        for sh, T in zip(self.shapes, T_shapes, strict=True):
            c, R = T[:, :3, 3], T[:, :3, :3]
            if sh.kind == "capsule":
                r, h = sh.size
                a, b = c - h * R[:, :, 2], c + h * R[:, :, 2]
                bound, ext = h + r, np.abs(R[:, :, 2]) * h + r
            elif sh.kind == "box":
                bound = float(np.linalg.norm(sh.size))
                ext = np.einsum("nij,j->ni", np.abs(R), sh.size)
            else:
                bound = float(sh.size[0])
                ext = np.full((len(qs), 3), bound)
            posed.append((c, R, bound))
            if self.tree is not None:
                # prefilter: the samples with a hard point within the shape's bounding sphere
                # (_near_points), then (a capsule) of those, the ones with a point within its covering
                # spheres along the axis, in one KD-tree call. A point inside the shape is in both, so
                # the exact test below sees every sample that has one (the covering spheres may reach
                # past the bounding sphere; what they add there lies outside the shape)
                flagged = self._near_points(c, bound, BLOCK if consecutive else 1)
                if sh.kind == "capsule" and len(flagged):
                    m = int(np.ceil(2 * h / r)) + 1
                    f = np.linspace(0.0, 1.0, m)
                    af, bf = a[flagged], b[flagged]
                    centres = af[:, None, :] + f[None, :, None] * (bf - af)[:, None, :]
                    rad = float(np.hypot(r, h / max(m - 1, 1)))
                    dist, _ = self.tree.query(centres.reshape(-1, 3), distance_upper_bound=rad)
                    flagged = flagged[np.any(dist.reshape(len(flagged), -1) <= rad, axis=1)]
                end_a, end_b = (a, b) if sh.kind == "capsule" else (c, c)
                first = self._first_point_hit(sh, flagged, c, R, end_a, end_b, bound)
                if first is not None:
                    found.append((first, f"{sh.link}~hard_point"))
            if not len(self.prims):
                continue
            prim_ok = ~self.prim_cell if sh.link in ("base_link", "shoulder_link") else None  # on the platform
            obj = fcl.CollisionObject(sh.fcl_geom, fcl.Transform())
            for i, k in zip(*aabb_overlaps(c - ext, c + ext, self.prim_lo, self.prim_hi, prim_ok), strict=True):
                obj.setTransform(fcl.Transform(R[i], c[i]))
                res = fcl.CollisionResult()
                if fcl.collide(obj, self.prims[k][1], fcl.CollisionRequest(), res):
                    found.append((int(i), f"{sh.link}~{self.prims[k][0]}"))
                    break
        found += self._self_hits(posed)
        return found

    def _self_hits(self, posed: list[tuple[np.ndarray, np.ndarray, float]]) -> list[tuple[int, str]]:
        """(first sample, "link~link") for every self pair that touches somewhere in the posed samples. fcl's
        exact test runs on the samples where the shapes' bounding spheres meet and, for a capsule, where the
        other shape's bounding sphere comes within the capsule's radius of its axis (all pairs at once)."""
        if not self.self_pairs:
            return []
        C = np.ascontiguousarray(np.stack([c for c, _, _ in posed]))  # (shapes, n, 3)
        axis = np.ascontiguousarray(np.stack([R[:, :, 2] for _, R, _ in posed]))
        near = _self_near(C, axis, np.array([b for _, _, b in posed]), self._cap_half_radius,
                          self._self_pair_array)
        found = []
        for m in np.nonzero(near.any(axis=1))[0]:
            i, j = self.self_pairs[m]
            (ci, Ri, _), (cj, Rj, _) = posed[i], posed[j]
            oi = fcl.CollisionObject(self.shapes[i].fcl_geom, fcl.Transform())
            oj = fcl.CollisionObject(self.shapes[j].fcl_geom, fcl.Transform())
            for s in np.nonzero(near[m])[0]:
                oi.setTransform(fcl.Transform(Ri[s], ci[s]))
                oj.setTransform(fcl.Transform(Rj[s], cj[s]))
                if fcl.collide(oi, oj, fcl.CollisionRequest(), fcl.CollisionResult()):
                    found.append((int(s), f"{self.shapes[i].link}~{self.shapes[j].link}"))
                    break
        return found

    def _near_points(self, c: np.ndarray, radius_m: float, block: int = BLOCK) -> np.ndarray:
        """Indices of the samples whose centre ``c[i]`` has a hard point within ``radius_m``, in order.

        Consecutive samples are at most ``resolution_m`` apart for every robot point (``samples``), so a
        block of ``block`` samples is first asked about once, at its middle sample, with the radius grown
        by the farthest of its samples' distance bound; only the samples of blocks with a point that near
        are asked about one by one. Both levels are KD-tree calls; the result is what asking every
        sample gives."""
        if self.tree is None:
            return np.zeros(0, dtype=np.intp)
        n = len(c)
        if n <= block or block <= 1:
            dist, _ = self.tree.query(c, distance_upper_bound=radius_m)
            return np.nonzero(dist <= radius_m)[0]
        starts = np.arange(0, n, block)
        mids = np.minimum(starts + block // 2, n - 1)
        reach = radius_m + (block // 2) * self.resolution_m * (1 + 1e-9)
        dist, _ = self.tree.query(c[mids], distance_upper_bound=reach)
        near = starts[dist <= reach]
        if not len(near):
            return near
        cand = (near[:, None] + np.arange(block)[None, :]).ravel()
        cand = cand[cand < n]
        dist, _ = self.tree.query(c[cand], distance_upper_bound=radius_m)
        return cand[dist <= radius_m]

    def _first_point_hit(self, sh: _Shape, flagged: np.ndarray, c: np.ndarray, R: np.ndarray,
                         a: np.ndarray, b: np.ndarray, bound: float) -> int | None:
        """The first of the ``flagged`` samples with a hard point inside shape ``sh`` (posed at ``c``,
        ``R``; a capsule's axis from ``a`` to ``b``, unused for the other kinds), or None. Every (sample, point) pair within ``bound``
        of the shape's centre is tested at once."""
        if self.tree is None or len(flagged) == 0:
            return None
        cand = self.tree.query_ball_point(c[flagged], bound)
        lens = np.fromiter((len(x) for x in cand), np.int64, len(cand))
        n = int(lens.sum())
        if n == 0:
            return None
        si = np.repeat(flagged, lens)  # the sample of each candidate point, in sample order
        p = self.points[np.fromiter(itertools.chain.from_iterable(cand), np.int64, n)]
        if sh.kind == "capsule":
            r = sh.size[0]
            a_s, v = a[si], b[si] - a[si]
            t = np.clip(np.einsum("nj,nj->n", p - a_s, v) / np.einsum("nj,nj->n", v, v), 0.0, 1.0)
            inside = np.linalg.norm(p - (a_s + t[:, None] * v), axis=1) <= r
        elif sh.kind == "box":
            local = np.einsum("nj,nji->ni", p - c[si], R[si])
            inside = np.all(np.abs(local) <= sh.size, axis=1)
        else:
            inside = np.linalg.norm(p - c[si], axis=1) <= bound
        hit = si[inside]
        return int(hit[0]) if hit.size else None

    def config_hits(self, q: np.ndarray) -> str:
        h = self.hits(np.asarray(q, float)[None, :])
        return h[0][1] if h else ""

    def validate(self, traj: JointTrajectory) -> ValidationResult:
        ts, qs = self.samples(traj)
        lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
        bad = np.nonzero(np.any((qs < lo - 1e-9) | (qs > hi + 1e-9), axis=1))[0]
        if len(bad):
            return ValidationResult(False, len(ts), float(ts[bad[0]]), "joint_limit")
        h = self.hits(qs, consecutive=True)
        if h:
            i, what = min(h)
            return ValidationResult(False, len(ts), float(ts[i]), what)
        return ValidationResult(True, len(ts))
