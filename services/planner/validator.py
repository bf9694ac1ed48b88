"""An independent check of a final trajectory with python-fcl.

Shares no code with ``checker.py`` (nor with ``common/robot.py``, which the checker uses): its own
forward kinematics in numpy straight from ``common/robot_description``'s numbers, its own fcl shapes
(unpadded), its own voxelisation of the raw hard points, exact apple spheres and petiole cylinders,
and the cell's boxes. It samples the trajectory so that no robot point moves more than
``resolution_m`` between samples (the same kind of Lipschitz bound, with its own constants), at the
trajectory's own (timed) positions. Self-collision is left to the checker.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np

from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory
from pomona.services.planner.scene import PlanningScene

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


def _robot_shapes() -> list[tuple[str, fcl.CollisionGeometry, np.ndarray]]:
    shapes = []
    for c in rd.CAPSULES:
        p0, p1 = np.array(c.p0), np.array(c.p1)
        d = p1 - p0
        z = d / np.linalg.norm(d)
        x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        shapes.append((c.link, fcl.Capsule(c.radius_m, float(np.linalg.norm(d))), _tf(R, (p0 + p1) / 2)))
    b = rd.GRIPPER_BODY_BOX
    shapes.append((b.link, fcl.Box(*(2 * np.array(b.half_extents))), _tf(_rpy(*b.rpy), b.centre)))
    cb = rd.CAMERA_BOX
    shapes.append(("camera_link", fcl.Box(*(2 * np.array(cb.half_extents))), _tf(np.eye(3), cb.centre)))
    # open fingers: from the finger roots (inside) to the open envelope, body top to fingertips
    z0, z1 = rd.FINGER_Z_RANGE_M
    y_in, y_out = rd.FINGER_ROOT_Y_M - rd.FINGER_HALF_THICKNESS_M, 0.0925
    for sgn in (1.0, -1.0):
        shapes.append(("gripper_base_link", fcl.Box(2 * rd.FINGER_HALF_THICKNESS_M, y_out - y_in, z1 - z0),
                       _tf(np.eye(3), (0.0, sgn * (y_in + y_out) / 2, (z0 + z1) / 2))))
    return shapes


@dataclass
class ValidationResult:
    ok: bool
    n_samples: int
    first_hit_time_s: float | None = None
    hit: str = ""


class TrajectoryValidator:
    """Built once per (scene, target apple, held apple); checks any number of trajectories."""

    def __init__(self, scene: PlanningScene, target_apple_id: int | None = None, attached_radius_m: float = 0.0,
                 resolution_m: float = 0.004) -> None:
        self.resolution_m = resolution_m
        res = scene.config.resolution_m
        pts = scene.hard_points_excluding(target_apple_id)
        keys = np.unique(np.floor(pts / res).astype(np.int64), axis=0) if len(pts) else np.zeros((0, 3), int)
        objs, self._names = [], []
        box = fcl.Box(res, res, res)
        for k in keys:
            objs.append(fcl.CollisionObject(box, fcl.Transform((k + 0.5) * res)))
            self._names.append("hard_voxel")
        for a in scene.apples.values():
            if a.apple_id == target_apple_id:
                continue
            objs.append(fcl.CollisionObject(fcl.Sphere(a.radius_m), fcl.Transform(a.centre_base_m)))
            self._names.append(f"apple_{a.apple_id}")
            d = a.petiole_p1_base_m - a.petiole_p0_base_m
            z = d / np.linalg.norm(d)
            x = np.cross([1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            R = np.column_stack([x, np.cross(z, x), z])
            objs.append(fcl.CollisionObject(fcl.Cylinder(scene.config.petiole_radius_m, float(np.linalg.norm(d))),
                                            fcl.Transform(R, (a.petiole_p0_base_m + a.petiole_p1_base_m) / 2)))
            self._names.append(f"petiole_{a.apple_id}")
        T_base_world = np.linalg.inv(np.asarray(scene.config.base_pose_world))
        for b in scene.config.static_boxes:
            c = T_base_world[:3, :3] @ np.array(b.centre_world_m) + T_base_world[:3, 3]
            objs.append(fcl.CollisionObject(fcl.Box(*(2 * np.array(b.half_extents_m))),
                                            fcl.Transform(T_base_world[:3, :3], c)))
            self._names.append(b.name)
        self._env = fcl.DynamicAABBTreeCollisionManager()
        self._env.registerObjects(objs)
        self._env.setup()
        # base_link and shoulder_link sit on the platform: they are checked against everything else
        cell = {b.name for b in scene.config.static_boxes}
        self._env_no_cell = fcl.DynamicAABBTreeCollisionManager()
        self._env_no_cell.registerObjects([o for o, n in zip(objs, self._names, strict=True) if n not in cell])
        self._env_no_cell.setup()
        self._robot = _robot_shapes()
        if attached_radius_m > 0:
            self._robot.append(("tool_frame", fcl.Sphere(attached_radius_m), np.eye(4)))
        self._robot_objs = [fcl.CollisionObject(g, fcl.Transform()) for _, g, _ in self._robot]
        self._fixed_links = ("base_link", "shoulder_link")

    def _config_hits(self, q: np.ndarray) -> str:
        poses = link_poses(q)
        for (link, _, T_local), obj in zip(self._robot, self._robot_objs, strict=True):
            T = poses[link] @ T_local
            obj.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
            data = fcl.CollisionData(request=fcl.CollisionRequest(num_max_contacts=1))
            env = self._env_no_cell if link in self._fixed_links else self._env
            env.collide(obj, data, fcl.defaultCollisionCallback)
            if data.result.is_collision:
                return f"{link}~environment"
        return ""

    def samples(self, traj: JointTrajectory) -> tuple[np.ndarray, np.ndarray]:
        """The trajectory's own points, refined by linear interpolation to the resolution bound."""
        ts, qs = [traj.times_s[0]], [traj.positions_rad[0]]
        for i in range(len(traj.times_s) - 1):
            d = float(np.abs(traj.positions_rad[i + 1] - traj.positions_rad[i]) @ _REACH_M_PER_RAD)
            n = max(1, int(np.ceil(d / self.resolution_m)))
            for k in range(1, n + 1):
                t = k / n
                ts.append(traj.times_s[i] + t * (traj.times_s[i + 1] - traj.times_s[i]))
                qs.append(traj.positions_rad[i] + t * (traj.positions_rad[i + 1] - traj.positions_rad[i]))
        return np.array(ts), np.array(qs)

    def validate(self, traj: JointTrajectory) -> ValidationResult:
        ts, qs = self.samples(traj)
        lo, hi = rd.lower_limits_rad(), rd.upper_limits_rad()
        for t, q in zip(ts, qs, strict=True):
            if np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9):
                return ValidationResult(False, len(ts), float(t), "joint_limit")
            hit = self._config_hits(q)
            if hit:
                return ValidationResult(False, len(ts), float(t), hit)
        return ValidationResult(True, len(ts))
