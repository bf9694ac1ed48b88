"""The twin's world state: one MuJoCo model and data, the arm's joints, the gripper, the apples.

Motion is kinematic: joint angles are set (``set_arm``), never integrated, and contacts are
read from MuJoCo's collision pass. The gripper is two finger boxes resized to the opening.
Apples are mocap bodies: a grasped apple follows the gripper, a released one lands in the
box (placed) or on the ground (dropped). Grasp rule, in ``gripper_base_link`` coordinates
``p`` of the apple centre (docs/SCENES.md):

* ``|p_x| <= GRASP_TOL_X_M`` (the finger pads are 24 mm wide in x),
* ``|p_y| <= GRASP_TOL_Y_M`` (centred between the fingers, which close along y),
* ``FINGER_Z0 + r - GRASP_TOL_Z_M <= p_z <= FINGER_TIP_Z + GRASP_TOL_Z_M`` (between the pads),
* ``2 r`` no larger than the opening before the close, and larger than the commanded width
  (so the fingers stop on the apple).

The nearest qualifying apple to the tool axis is grasped; the fingers stop at ``2 r``.
Not thread-safe: the server drives one World from one thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.messages import Pose, SimApple, SimGroundTruth, SimState
from pomona.common.robot import finger_boxes_local

from . import mjcf
from .scene import Scene

GRASP_TOL_X_M = 0.015
GRASP_TOL_Y_M = 0.020
GRASP_TOL_Z_M = 0.010
FINGER_Z0_M = rd.FINGER_Z_RANGE_M[0]
FINGER_TIP_Z_M = rd.FINGER_Z_RANGE_M[1]
START_TOL_RAD = 0.02  # a trajectory must start this close to the current joints


@dataclass
class GraspOutcome:
    success: bool
    message: str
    width_m: float
    grasped_apple_id: int | None = None


@dataclass
class AppleState:
    apple_id: int
    radius_m: float
    picked: bool = False  # left the tree (grasped at least once)
    in_box: bool = False
    dropped: bool = False


@dataclass
class RawContact:
    robot_geom: int
    other_geom: int
    dist_m: float


@dataclass
class World:
    scene: Scene
    built: mjcf.BuiltModel = field(init=False)
    data: mujoco.MjData = field(init=False)

    def __post_init__(self) -> None:
        self.built = mjcf.build_model(self.scene)
        self.model = self.built.model
        self.data = mujoco.MjData(self.model)
        self.sim_time_s = 0.0
        self.gripper_width_m = rd.GRIPPER_OPEN_WIDTH_M
        self.grasped_apple_id: int | None = None
        self._T_gripper_apple: np.ndarray | None = None
        self.apples = {a.apple_id: AppleState(a.apple_id, a.radius_m) for a in self.scene.apples}
        self.reachable: dict[int, bool] = {}
        self._robot_geom = self.built.geoms.is_robot
        self._gripper_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "gripper_base_link")
        self._optical_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, mjcf.OPTICAL_SITE)
        self._geom_pos0 = self.model.geom_pos.copy()
        self._geom_quat0 = self.model.geom_quat.copy()
        self._apple_pos0 = {a.apple_id: np.array(a.centre_m) for a in self.scene.apples}
        self.set_arm(np.asarray(self.scene.station.start_joints_rad, float))

    # ------------------------------------------------------------------ kinematics
    @property
    def q_rad(self) -> np.ndarray:
        return self.data.qpos[self.built.arm_qpos_adr].copy()

    def set_arm(self, q_rad: np.ndarray) -> None:
        self.data.qpos[self.built.arm_qpos_adr] = q_rad
        mujoco.mj_kinematics(self.model, self.data)
        if self.grasped_apple_id is not None and self._T_gripper_apple is not None:
            T = self.world_from_gripper() @ self._T_gripper_apple
            self._set_apple_pos(self.grasped_apple_id, T[:3, 3])
            mujoco.mj_kinematics(self.model, self.data)

    def sync_for_render(self) -> None:
        """Camera and light poses (mj_camlight) for the current joints; call before rendering."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def _set_apple_pos(self, apple_id: int, pos: np.ndarray) -> None:
        self.data.mocap_pos[self.built.apple_mocap[apple_id]] = pos

    def apple_centre(self, apple_id: int) -> np.ndarray:
        return self.data.mocap_pos[self.built.apple_mocap[apple_id]].copy()

    def world_from_gripper(self) -> np.ndarray:
        return frames.make_transform(self.data.xmat[self._gripper_body].reshape(3, 3), self.data.xpos[self._gripper_body])

    def world_from_tool(self) -> np.ndarray:
        s = self.built.tool_site
        return frames.make_transform(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def world_from_camera(self) -> np.ndarray:
        """T_world_camera_color_optical_frame (z forward, x right, y down)."""
        s = self._optical_site
        return frames.make_transform(frames.orthonormalize(self.data.site_xmat[s].reshape(3, 3)), self.data.site_xpos[s])

    def camera_pose_world(self) -> Pose:
        return frames.matrix_to_pose(self.world_from_camera())

    def world_from_base(self) -> np.ndarray:
        st = self.scene.station
        return frames.make_transform(frames.rot_z(st.base_yaw_rad), st.base_m)

    # ------------------------------------------------------------------ contacts
    def contacts(self) -> list[RawContact]:
        """Robot contacts in the current configuration (penetrating or touching)."""
        mujoco.mj_collision(self.model, self.data)
        out = []
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            r1, r2 = self._robot_geom[g1], self._robot_geom[g2]
            if not (r1 or r2):
                continue
            if r1:
                out.append(RawContact(g1, g2, float(c.dist)))
            else:
                out.append(RawContact(g2, g1, float(c.dist)))
        if self.grasped_apple_id is not None:
            out = [c for c in out if self.built.geoms.apple_id[c.other_geom] != self.grasped_apple_id]
        return out

    # ------------------------------------------------------------------ gripper
    def set_gripper_width(self, width_m: float) -> None:
        w = float(np.clip(width_m, rd.GRIPPER_CLOSED_WIDTH_M, rd.GRIPPER_OPEN_WIDTH_M))
        for gid, box in zip(self.built.finger_geoms, finger_boxes_local(w), strict=True):
            self.model.geom_pos[gid] = box.T_frame_shape[:3, 3]
            self.model.geom_size[gid] = box.half_extents_m
            self.model.geom_rbound[gid] = float(np.linalg.norm(box.half_extents_m))
            self.model.geom_aabb[gid] = np.concatenate([np.zeros(3), box.half_extents_m])
        self.gripper_width_m = w
        mujoco.mj_kinematics(self.model, self.data)

    def apple_in_gripper_frame(self, apple_id: int) -> np.ndarray:
        return frames.transform_points(frames.invert(self.world_from_gripper()), self.apple_centre(apple_id)[None])[0]

    def graspable(self, apple_id: int, width_before_m: float, commanded_width_m: float) -> bool:
        st = self.apples[apple_id]
        if st.in_box or st.dropped:
            return False
        r = st.radius_m
        p = self.apple_in_gripper_frame(apple_id)
        if abs(p[0]) > GRASP_TOL_X_M or abs(p[1]) > GRASP_TOL_Y_M:
            return False
        if not (FINGER_Z0_M + r - GRASP_TOL_Z_M <= p[2] <= FINGER_TIP_Z_M + GRASP_TOL_Z_M):
            return False
        return commanded_width_m < 2 * r <= width_before_m

    def close_gripper(self, width_m: float | None = None) -> GraspOutcome:
        target = rd.GRIPPER_CLOSED_WIDTH_M if width_m is None else float(width_m)
        if not (rd.GRIPPER_CLOSED_WIDTH_M <= target <= rd.GRIPPER_OPEN_WIDTH_M):
            return GraspOutcome(False, f"width_m must be in [0, {rd.GRIPPER_OPEN_WIDTH_M}] m, got {target}",
                                self.gripper_width_m, self.grasped_apple_id)
        if self.grasped_apple_id is not None:
            return GraspOutcome(True, "already holding an apple", self.gripper_width_m, self.grasped_apple_id)
        before = self.gripper_width_m
        cands = [aid for aid in self.apples if self.graspable(aid, before, target)]
        if not cands:
            self.set_gripper_width(min(target, before))
            return GraspOutcome(True, "closed on nothing", self.gripper_width_m, None)
        aid = min(cands, key=lambda a: float(np.hypot(*self.apple_in_gripper_frame(a)[:2])))
        self.grasped_apple_id = aid
        self.apples[aid].picked = True
        self._T_gripper_apple = frames.invert(self.world_from_gripper()) @ frames.make_transform(
            None, self.apple_centre(aid))
        self.set_gripper_width(2 * self.apples[aid].radius_m)
        return GraspOutcome(True, f"grasped apple {aid}", self.gripper_width_m, aid)

    def open_gripper(self, width_m: float | None = None) -> GraspOutcome:
        target = rd.GRIPPER_OPEN_WIDTH_M if width_m is None else float(width_m)
        if not (rd.GRIPPER_CLOSED_WIDTH_M <= target <= rd.GRIPPER_OPEN_WIDTH_M):
            return GraspOutcome(False, f"width_m must be in [0, {rd.GRIPPER_OPEN_WIDTH_M}] m, got {target}",
                                self.gripper_width_m, self.grasped_apple_id)
        msg = "opened"
        aid = self.grasped_apple_id
        if aid is not None and target > 2 * self.apples[aid].radius_m:
            self.grasped_apple_id = None
            self._T_gripper_apple = None
            msg = self._release(aid)
        self.set_gripper_width(max(target, self.gripper_width_m) if aid is None else target)
        return GraspOutcome(True, msg, self.gripper_width_m, self.grasped_apple_id)

    def over_box(self, centre: np.ndarray, radius_m: float) -> bool:
        bx = self.scene.station.box
        c0 = np.asarray(bx.centre_m)
        hx, hy = bx.inner_half_m
        return (abs(centre[0] - c0[0]) <= hx - 0.5 * radius_m and abs(centre[1] - c0[1]) <= hy - 0.5 * radius_m
                and c0[2] < centre[2] < c0[2] + 0.6)

    def _release(self, aid: int) -> str:
        st = self.apples[aid]
        c = self.apple_centre(aid)
        bx = self.scene.station.box
        if self.over_box(c, st.radius_m):
            st.in_box = True
            n = sum(1 for s in self.apples.values() if s.in_box) - 1
            c0 = np.asarray(bx.centre_m)
            hx, hy = bx.inner_half_m
            slot = np.array([((n % 3) - 1) * (hx - st.radius_m) * 0.8, ((n // 3 % 3) - 1) * (hy - st.radius_m) * 0.8,
                             st.radius_m + 0.001 + 0.09 * (n // 9)])
            self._set_apple_pos(aid, c0 + slot)
            mujoco.mj_kinematics(self.model, self.data)
            return f"released apple {aid} into the box (placed)"
        st.dropped = True
        self._set_apple_pos(aid, np.array([c[0], c[1], st.radius_m]))
        mujoco.mj_kinematics(self.model, self.data)
        return f"released apple {aid} outside the box (dropped)"

    # ------------------------------------------------------------------ wind
    def apply_wind(self, t_s: float) -> None:
        """Sway each tree's geoms (and the apples still on it) about its trunk base, if wind is on."""
        wind = self.scene.wind
        if not wind.enabled:
            return
        by_tree = self._tree_geoms()
        for k, (base, gids, apple_ids) in enumerate(by_tree):
            ang = wind.amplitude_rad * math.sin(2 * math.pi * wind.frequency_hz * t_s + 1.7 * k)
            R = frames.rot_x(ang) @ frames.rot_y(0.5 * ang)
            self.model.geom_pos[gids] = (self._geom_pos0[gids] - base) @ R.T + base
            w0, x0, y0, z0 = frames.quat_xyzw_to_wxyz(frames.matrix_to_quat_xyzw(R))
            q = self._geom_quat0[gids]  # MuJoCo (w, x, y, z); rotate each by R: qR * q
            w1, x1, y1, z1 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
            self.model.geom_quat[gids] = np.stack([
                w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
                w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
                w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1], axis=1)
            for aid in apple_ids:
                if not self.apples[aid].picked:
                    self._set_apple_pos(aid, R @ (self._apple_pos0[aid] - base) + base)
        mujoco.mj_kinematics(self.model, self.data)

    def _tree_geoms(self) -> list[tuple[np.ndarray, np.ndarray, list[int]]]:
        cached: list[tuple[np.ndarray, np.ndarray, list[int]]] | None = getattr(self, "_tree_cache", None)
        if cached is not None:
            return cached
        trees: dict[str, np.ndarray] = {}
        for b in self.scene.branches:
            if b.kind == "trunk" and b.parent is None:
                trees[b.tree] = np.array(b.p0_m)
        names = self.built.geoms.name
        gid_of = {n: i for i, n in enumerate(names)}
        bases = list(trees.items())
        out: list[tuple[np.ndarray, list[int], list[int]]] = []
        for tree, base in bases:
            gids = [gid_of[b.name] for b in self.scene.branches if b.tree == tree]
            out.append((base, gids, []))

        # leaves, petioles and apples go with the nearest trunk (in x)
        def nearest(p: np.ndarray) -> int:
            return int(np.argmin([abs(p[0] - base[0]) for _, base in bases])) if bases else -1
        for leaf in self.scene.leaves:
            k = nearest(np.array(leaf.centre_m))
            if k >= 0:
                out[k][1].append(gid_of[leaf.name])
        for a in self.scene.apples:
            k = nearest(np.array(a.centre_m))
            if k >= 0:
                out[k][1].append(gid_of[f"petiole_{a.apple_id}"])
                out[k][2].append(a.apple_id)
        self._tree_cache = [(b, np.array(g, int), aids) for b, g, aids in out]
        return self._tree_cache

    # ------------------------------------------------------------------ reports
    def state(self) -> SimState:
        return SimState(sim_time_s=self.sim_time_s, joints_rad=self.q_rad, gripper_width_m=self.gripper_width_m,
                        grasped_apple_id=self.grasped_apple_id, scene_id=self.scene.scene_id)

    def ground_truth(self) -> SimGroundTruth:
        apples = []
        for a in self.scene.apples:
            st = self.apples[a.apple_id]
            apples.append(SimApple(apple_id=a.apple_id, centre_world_m=self.apple_centre(a.apple_id),
                                   radius_m=a.radius_m, reachable=bool(self.reachable.get(a.apple_id, False)),
                                   picked=st.picked, in_box=st.in_box, colour=a.colour))
        return SimGroundTruth(scene_id=self.scene.scene_id, seed=self.scene.seed, apples=apples,
                              sim_time_s=self.sim_time_s)
