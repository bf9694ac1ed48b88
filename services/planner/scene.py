"""The planning scene, built from labeled point clouds and the apple list.

Everything is expressed in ``base_link`` (the planner's frame; the pinocchio model's root). Hard points
(branches, trunks, poles, wires) become a voxel occupancy set at ``resolution_m`` (1 cm default), cropped
to ``max_range_m`` from the base and below the base. Leaves become a coarser soft voxel grid that is only a
cost. :func:`build_scene` builds a scene from scratch out of the clouds it is given; :class:`SceneMemory`
decides which clouds those are: the branch, wire and leaf clouds of the last scene updates of one harvest
run fused in world (``accumulate``, the default: the observation views add up to one map), or only the
newest update's (``clear``, like MoveIt's octomap updater in the thesis).
Apples become spheres with a petiole cylinder on top; the target apple is left out per request.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pomona.common import frames
from pomona.common.messages import AppleList, LabeledPointCloud, PixelClass, PlanningSceneSummary

HARD_CLASSES = (PixelClass.BRANCH, PixelClass.METAL_WIRE)
SOFT_CLASSES = (PixelClass.LEAVES,)


class SceneError(ValueError):
    """A scene input that cannot be used; carries the offending input."""

    def __init__(self, message: str, problem: object = None) -> None:
        super().__init__(message)
        self.problem = problem


@dataclass(frozen=True)
class StaticBox:
    """A known, fixed part of the robot cell (platform, ground, collection box), axis-aligned in world."""

    name: str
    centre_world_m: tuple[float, float, float]
    half_extents_m: tuple[float, float, float]


def base_pose(base_xyz_world_m: tuple[float, float, float], base_yaw_rad: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = frames.rot_z(base_yaw_rad)
    T[:3, 3] = base_xyz_world_m
    return T


def cell_boxes(base_z_m: float = 0.55, platform_centre_xy_m: tuple[float, float] = (0.0, -0.15),
               platform_half_m: tuple[float, float] = (0.30, 0.40),
               box_centre_m: tuple[float, float, float] = (-0.30, -0.25, 0.55),
               box_inner_half_m: tuple[float, float] = (0.14, 0.11), wall_height_m: float = 0.12,
               wall_thickness_m: float = 0.01) -> tuple[StaticBox, ...]:
    """Platform (ground to just below the base), the ground, and the open collection box."""
    bx, by, bz = box_centre_m
    ix, iy = box_inner_half_m
    h, t = wall_height_m, wall_thickness_m
    hz = (base_z_m - 0.003) / 2
    return (
        StaticBox("platform", (*platform_centre_xy_m, hz), (*platform_half_m, hz)),
        StaticBox("ground", (0.0, 0.0, -0.25), (3.0, 3.0, 0.25)),
        StaticBox("box_floor", (bx, by, bz - t / 2), (ix + t, iy + t, t / 2)),
        StaticBox("box_wall_xp", (bx + ix + t / 2, by, bz + h / 2), (t / 2, iy + t, h / 2)),
        StaticBox("box_wall_xn", (bx - ix - t / 2, by, bz + h / 2), (t / 2, iy + t, h / 2)),
        StaticBox("box_wall_yp", (bx, by + iy + t / 2, bz + h / 2), (ix + t, t / 2, h / 2)),
        StaticBox("box_wall_yn", (bx, by - iy - t / 2, bz + h / 2), (ix + t, t / 2, h / 2)),
    )


@dataclass(frozen=True)
class SceneConfig:
    resolution_m: float = 0.01
    soft_resolution_m: float = 0.02
    max_range_m: float = 1.1  # points farther than this from the base origin are dropped
    crop_below_base_m: float = 0.53  # points with z_base < -crop are dropped (ground and grass)
    # T_world_base; default: the twin's default station, base at (0, 0, 0.55) yawed +90 deg
    base_pose_world: np.ndarray = field(default_factory=lambda: base_pose((0.0, 0.0, 0.55), np.pi / 2))
    static_boxes: tuple[StaticBox, ...] = field(default_factory=cell_boxes)
    box_drop_world_m: tuple[float, float, float] = (-0.30, -0.25, 0.80)  # tool_frame above the box, z down
    petiole_length_m: float = 0.035
    petiole_radius_m: float = 0.004
    # hard points this close to the target apple's surface are dropped: perception noise on its rim
    target_clear_margin_m: float = 0.005
    # ... and, for the held apple only (retreat, box), this close: it starts the retreat touching its own
    # petiole and twig (>= pad + half a voxel diagonal). The gripper on the retreat retraces the approach,
    # which was checked with the small margin above.
    held_clear_margin_m: float = 0.02
    apple_resolution_m: float = 0.005  # voxel size of the non-target apple spheres and petioles
    # nothing of the robot (held apple included) gets farther than this from the shoulder centre
    # (base_link (0, 0, 0.24325)): 0.03 joint_2 offset + 0.769 tool_frame bound + fingers, apple, margin
    workspace_radius_m: float = 0.93

    def __post_init__(self) -> None:
        if not 0.001 <= self.resolution_m <= 0.1:
            raise ValueError(f"resolution_m must be in [0.001, 0.1], got {self.resolution_m}")
        if not self.max_range_m > 0:
            raise ValueError("max_range_m must be positive")
        if np.asarray(self.base_pose_world).shape != (4, 4):
            raise ValueError("base_pose_world must be a 4x4 homogeneous matrix")


@dataclass(frozen=True)
class AppleObstacle:
    apple_id: int
    centre_base_m: np.ndarray
    radius_m: float
    petiole_p0_base_m: np.ndarray  # top of the apple
    petiole_p1_base_m: np.ndarray  # where the petiole meets the branch
    approach_base: np.ndarray  # unit grasp approach axis (z of the detection's orientation), base_link


@dataclass(frozen=True)
class PlanningScene:
    config: SceneConfig
    cloud_seq: int
    stamp_ns: int
    hard_voxels_base_m: np.ndarray  # (N, 3) occupied voxel centres
    hard_points_base_m: np.ndarray  # (P, 3) the raw (cropped) hard points, for the independent validator
    soft_origin_base_m: np.ndarray  # (3,) corner of the soft grid
    soft_grid: np.ndarray  # bool (nx, ny, nz) leaf occupancy at soft_resolution_m
    apples: dict[int, AppleObstacle]
    build_ms: float
    cache: dict = field(default_factory=dict, compare=False, repr=False)  # derived data (voxelised apples)

    @property
    def n_hard_voxels(self) -> int:
        return int(self.hard_voxels_base_m.shape[0])

    @property
    def n_soft_voxels(self) -> int:
        if "n_soft_voxels" not in self.cache:  # the grid does not change after the scene is built
            self.cache["n_soft_voxels"] = int(self.soft_grid.sum())
        return int(self.cache["n_soft_voxels"])

    def hard_voxels_excluding(self, apple_id: int | None, margin_m: float | None = None,
                              resolution_m: float | None = None) -> np.ndarray:
        """Hard voxels, minus those within ``margin_m`` (default ``target_clear_margin_m``) of the apple;
        with ``resolution_m``, voxels of that size made from the same points (cached per size)."""
        return self._excluding(self.hard_voxels_at(resolution_m), apple_id, margin_m)

    def hard_voxels_at(self, resolution_m: float | None = None) -> np.ndarray:
        """The hard points voxelised at ``resolution_m`` (None or the scene's own: ``hard_voxels_base_m``)."""
        if resolution_m is None or resolution_m == self.config.resolution_m:
            return self.hard_voxels_base_m
        cache = self.cache.setdefault("hard_voxels_at", {})
        if resolution_m not in cache:
            cache[resolution_m] = voxelize(self.hard_points_base_m, resolution_m)
        return cache[resolution_m]

    def apple_in_workspace(self, apple_id: int) -> bool:
        """Can any part of the apple (its sphere and its petiole) lie within ``workspace_radius_m`` of the
        shoulder? The checker's apple octree holds only such apples, and so the certificate's apple bounds."""
        a = self.apples[apple_id]
        return bool(np.linalg.norm(a.centre_base_m - SHOULDER_CENTRE_BASE_M) - a.radius_m
                    - np.linalg.norm(a.petiole_p1_base_m - a.centre_base_m) <= self.config.workspace_radius_m)

    def hard_points_excluding(self, apple_id: int | None, margin_m: float | None = None) -> np.ndarray:
        return self._excluding(self.hard_points_base_m, apple_id, margin_m)

    def cleared_ball(self, apple_id: int | None, margin_m: float | None = None) -> tuple[np.ndarray, float] | None:
        """(centre, radius) of the ball around an apple in which the ``*_excluding`` methods drop every
        point or voxel centre: the apple's radius plus ``margin_m`` (default ``target_clear_margin_m``);
        None for no apple or one not in the scene."""
        if apple_id is None or apple_id not in self.apples:
            return None
        a = self.apples[apple_id]
        return a.centre_base_m, a.radius_m + (self.config.target_clear_margin_m if margin_m is None else margin_m)

    def _excluding(self, pts: np.ndarray, apple_id: int | None, margin_m: float | None) -> np.ndarray:
        ball = self.cleared_ball(apple_id, margin_m)
        if ball is None:
            return pts
        return pts[np.linalg.norm(pts - ball[0], axis=1) > ball[1]]

    def soft_occupied(self, points_base_m: np.ndarray) -> np.ndarray:
        """Leaf occupancy (bool) at ``points_base_m`` (..., 3)."""
        idx = np.floor((points_base_m - self.soft_origin_base_m) / self.config.soft_resolution_m).astype(np.int64)
        shape = np.array(self.soft_grid.shape)
        inside = np.all((idx >= 0) & (idx < shape), axis=-1)
        out = np.zeros(points_base_m.shape[:-1], dtype=bool)
        ii = idx[inside]
        out[inside] = self.soft_grid[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out

    def summary(self) -> PlanningSceneSummary:
        return PlanningSceneSummary(stamp_ns=self.stamp_ns, cloud_seq=self.cloud_seq,
                                    resolution_m=self.config.resolution_m, n_hard_voxels=self.n_hard_voxels,
                                    n_soft_voxels=self.n_soft_voxels, n_apples=len(self.apples),
                                    build_ms=self.build_ms)


def world_to_base(config: SceneConfig, xyz_world_m: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(np.asarray(config.base_pose_world, dtype=np.float64))
    return xyz_world_m @ T[:3, :3].T + T[:3, 3]


def voxelize(points_m: np.ndarray, resolution_m: float) -> np.ndarray:
    """Centres of the voxels (grid aligned at the origin) that contain at least one point."""
    if points_m.shape[0] == 0:
        return np.zeros((0, 3))
    keys = np.unique(np.floor(points_m / resolution_m).astype(np.int64), axis=0)
    return (keys + 0.5) * resolution_m


SHOULDER_CENTRE_BASE_M = np.array([0.0, 0.0, 0.24325])


def _crop(config: SceneConfig, pts_base: np.ndarray) -> np.ndarray:
    keep = ((np.linalg.norm(pts_base, axis=1) <= config.max_range_m)
            & (pts_base[:, 2] >= -config.crop_below_base_m)
            & (np.linalg.norm(pts_base - SHOULDER_CENTRE_BASE_M, axis=1) <= config.workspace_radius_m))
    return pts_base[keep]


def build_scene(config: SceneConfig, clouds: list[LabeledPointCloud], apples: AppleList | None) -> PlanningScene:
    """Build a fresh scene (nothing carries over from a previous one)."""
    t0 = time.perf_counter()
    hard, soft = [], []
    seq, stamp = -1, 0
    for c in clouds:
        if c.frame_id != "world":
            raise SceneError(f"clouds must be in frame 'world', got {c.frame_id!r}", c)
        seq, stamp = max(seq, c.seq), max(stamp, c.stamp_ns)
        xyz = world_to_base(config, c.xyz_m.astype(np.float64))
        cls = c.class_id
        hard.append(xyz[np.isin(cls, [int(k) for k in HARD_CLASSES])])
        soft.append(xyz[np.isin(cls, [int(k) for k in SOFT_CLASSES])])
    hard_pts = _crop(config, np.concatenate(hard) if hard else np.zeros((0, 3)))
    soft_pts = _crop(config, np.concatenate(soft) if soft else np.zeros((0, 3)))
    hard_vox = voxelize(hard_pts, config.resolution_m)

    r = config.max_range_m
    origin = np.array([-r, -r, -config.crop_below_base_m - config.soft_resolution_m])
    n = np.ceil((np.array([r, r, r]) - origin) / config.soft_resolution_m).astype(int) + 1
    grid = np.zeros(tuple(n), dtype=bool)
    if soft_pts.shape[0]:
        idx = np.floor((soft_pts - origin) / config.soft_resolution_m).astype(np.int64)
        idx = np.clip(idx, 0, n - 1)
        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True

    apple_obs: dict[int, AppleObstacle] = {}
    if apples is not None:
        R = np.linalg.inv(np.asarray(config.base_pose_world))[:3, :3]
        up_base = R @ np.array([0.0, 0.0, 1.0])
        for a in apples.apples:
            if not a.radius_m > 0:
                raise SceneError(f"apple {a.apple_id} has radius {a.radius_m}, expected > 0", a)
            c = world_to_base(config, a.centre_world_m[None, :])[0]
            p0 = c + up_base * a.radius_m * 0.8
            approach = R @ frames.quat_xyzw_to_matrix(a.orientation_world_xyzw)[:, 2]
            apple_obs[a.apple_id] = AppleObstacle(a.apple_id, c, float(a.radius_m), p0,
                                                  p0 + up_base * config.petiole_length_m, approach)
        seq = max(seq, apples.seq)
        stamp = max(stamp, apples.stamp_ns)
    return PlanningScene(config=config, cloud_seq=seq, stamp_ns=stamp, hard_voxels_base_m=hard_vox,
                         hard_points_base_m=hard_pts, soft_origin_base_m=origin, soft_grid=grid,
                         apples=apple_obs, build_ms=(time.perf_counter() - t0) * 1e3)


def empty_scene(config: SceneConfig | None = None) -> PlanningScene:
    return build_scene(config or SceneConfig(), [], None)


# --------------------------------------------------------------------------- memory over scene updates

SCENE_MEMORY_POLICIES = ("accumulate", "clear")
FUSED_CLASSES = (*HARD_CLASSES, *SOFT_CLASSES)


@dataclass(frozen=True)
class MemoryConfig:
    """How the hard and soft clouds of successive scene updates are kept.

    ``accumulate`` fuses the branch, wire and leaf clouds of the last ``max_updates`` scene updates of one
    harvest run (and none older than ``max_age_s`` before the newest, by the clouds' stamps) into one map in
    world; ``clear`` keeps only the newest update (the thesis: the octomap is cleared per update). Points of
    the fused map are de-duplicated on a ``dedup_m`` grid in world (the newest observation of a cell wins).
    Apples and the background always come from the newest update only."""

    policy: str = "accumulate"
    max_updates: int = 16
    max_age_s: float = 300.0
    dedup_m: float = 0.005

    def __post_init__(self) -> None:
        if self.policy not in SCENE_MEMORY_POLICIES:
            raise ValueError(f"scene memory policy must be one of {SCENE_MEMORY_POLICIES}, got {self.policy!r}")
        if self.max_updates < 1:
            raise ValueError(f"max_updates must be >= 1, got {self.max_updates}")
        if not self.max_age_s > 0:
            raise ValueError(f"max_age_s must be positive, got {self.max_age_s}")
        if not 0.0005 <= self.dedup_m <= 0.05:
            raise ValueError(f"dedup_m must be in [0.0005, 0.05], got {self.dedup_m}")


@dataclass
class _Update:
    seq: int
    stamp_ns: int
    clouds: dict[int, LabeledPointCloud]  # PixelClass value -> that class's cloud of this update


def _cloud_class(cloud: LabeledPointCloud) -> int:
    """The class of a per-class cloud (perception publishes one cloud per class)."""
    if cloud.class_id.size == 0:
        return -1
    cls = np.unique(cloud.class_id)
    if cls.size != 1:
        raise SceneError(f"expected a per-class cloud (one class), got classes {cls.tolist()}", cloud)
    return int(cls[0])


class SceneMemory:
    """The clouds of the scene updates of one harvest run, fused in world (pure; not thread-safe).

    :meth:`add` takes each per-class cloud as it arrives (clouds of one update share their ``seq``);
    a cloud tagged with another ``run_id`` than the memory's starts a new run and forgets everything.
    :meth:`clouds` gives one cloud per class for :func:`build_scene`: the fused hard and soft classes
    and the newest update's other classes. Stale cells are not cleared by free space seen in a newer
    view (the clouds carry no camera pose or rays): a branch cell stays until it ages out."""

    def __init__(self, config: MemoryConfig | None = None) -> None:
        self.config = config or MemoryConfig()
        self.run_id = ""
        self._updates: dict[int, _Update] = {}

    @property
    def n_updates(self) -> int:
        return len(self._updates)

    def reset(self, run_id: str = "") -> None:
        self.run_id = run_id
        self._updates = {}

    def add(self, cloud: LabeledPointCloud, cls: int | None = None) -> bool:
        """Keep ``cloud``; False when it is a late cloud of an earlier run (older than what is kept).

        ``cls``: the class whose key it came on (an empty cloud carries no class of its own); a
        non-empty cloud must hold that class only."""
        if cloud.frame_id != "world":
            raise SceneError(f"clouds must be in frame 'world', got {cloud.frame_id!r}", cloud)
        own = _cloud_class(cloud)
        if cls is not None and own not in (-1, cls):
            raise SceneError(f"a cloud on the key of class {cls} holds class {own}", cloud)
        cls = own if cls is None else cls
        if cloud.run_id != self.run_id:
            if self._updates and cloud.stamp_ns < max(u.stamp_ns for u in self._updates.values()):
                return False
            self.reset(cloud.run_id)
        u = self._updates.get(cloud.seq)
        if u is None:
            u = self._updates[cloud.seq] = _Update(cloud.seq, cloud.stamp_ns, {})
        u.stamp_ns = max(u.stamp_ns, cloud.stamp_ns)
        u.clouds[cls] = cloud
        self._forget()
        return True

    def missing_classes(self, seq: int) -> set[int]:
        """The PixelClass values with no cloud of update ``seq`` (perception puts one per class per update)."""
        u = self._updates.get(seq)
        return {int(c) for c in PixelClass} - (set(u.clouds) if u is not None else set())

    def _forget(self) -> None:
        cfg = self.config
        keep = 1 if cfg.policy == "clear" else cfg.max_updates
        ordered = sorted(self._updates.values(), key=lambda u: u.seq, reverse=True)
        newest_ns = ordered[0].stamp_ns if ordered else 0
        kept = [u for u in ordered[:keep] if newest_ns - u.stamp_ns <= cfg.max_age_s * 1e9]
        self._updates = {u.seq: u for u in kept}

    def clouds(self) -> list[LabeledPointCloud]:
        """One world cloud per class: the hard and soft classes fused over the kept updates (newest first,
        de-duplicated), every other class from the newest update that has it."""
        if not self._updates:
            return []
        ordered = sorted(self._updates.values(), key=lambda u: u.seq, reverse=True)
        seq, stamp = ordered[0].seq, ordered[0].stamp_ns
        out: list[LabeledPointCloud] = []
        fused = {int(k) for k in FUSED_CLASSES}
        for cls in sorted({c for u in ordered for c in u.clouds}):
            if cls < 0:
                continue
            parts = [u.clouds[cls] for u in ordered if cls in u.clouds]
            if cls not in fused:
                out.append(parts[0])
                continue
            xyz = np.concatenate([p.xyz_m for p in parts]).astype(np.float32) if parts else np.zeros((0, 3), np.float32)
            if xyz.shape[0]:
                cell = np.floor(xyz.astype(np.float64) / self.config.dedup_m).astype(np.int64) + (1 << 20)
                keys = (cell[:, 0] << 42) | (cell[:, 1] << 21) | cell[:, 2]  # one int per cell (|xyz| < 5 km)
                _, first = np.unique(keys, return_index=True)  # the first (newest) point of each cell
                xyz = xyz[np.sort(first)]
            n = xyz.shape[0]
            out.append(LabeledPointCloud(stamp_ns=stamp, seq=seq, frame_id="world", xyz_m=xyz,
                                         class_id=np.full(n, cls, dtype=np.uint8),
                                         instance_id=np.full(n, -1, dtype=np.int32), run_id=self.run_id))
        return out
