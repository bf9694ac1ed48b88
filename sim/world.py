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

    # ------------------------------------------------------------------ fast judging support
    def arm_probe(self) -> ArmProbe:
        """The helper that moves only the robot for collision checks (built on first use)."""
        probe: ArmProbe | None = getattr(self, "_arm_probe", None)
        if probe is None:
            probe = self._arm_probe = ArmProbe(self)
        return probe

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


class ArmProbe:
    """Robot-only kinematics and clearance tests for the judge (``sim/judge.py``).

    * :meth:`place` sets the arm's joints and writes the robot bodies' and geoms' poses into the
      world's data from a robot-only MuJoCo model (:func:`mjcf.build_arm_xml`): bitwise the poses
      ``mj_kinematics`` of the full model gives them, without recomputing the static scene geoms.
      Sites, cameras and a held apple are left stale: call :meth:`World.set_arm` afterwards.
    * :meth:`raw_contacts` is :meth:`World.contacts` as arrays (robot geom, other geom, dist).
    * :meth:`scene_clearance_m` and :meth:`self_clearance_m` bound from below, up to
      ``PROBE_RANGE_M``, the robot's distance to the scene (distances between the geoms'
      world-frame bounding boxes, from MuJoCo's ``geom_aabb``: each geom lies in its box) and each
      robot-robot pair's distance (each robot geom lies in a capsule around a core segment).
      Pairs MuJoCo never collides (an ``<exclude>``, one welded body, a body and its parent, a
      held apple) do not count.
    * :meth:`step_travel_m` bounds, per joint step, how much a robot-scene distance and a
      robot-robot distance can shrink: a point of robot geom ``g`` is at most ``reach_m[j, g]``
      from joint ``j``'s axis in every configuration (triangle inequality over the chain), so a
      linear joint step ``dq`` moves it at most ``|dq| @ reach_m[:, g]``; two robot geoms move
      relative to each other only through the joints between them.
    """

    PROBE_RANGE_M = 0.10  # clearances are bounded from below up to this
    _SYNCED = ("geom_pos", "geom_quat", "geom_size", "geom_rbound", "geom_aabb")
    CANDIDATE_PAD_M = 0.05  # scene_clearance_m's candidate list is kept until the robot may have moved this far

    def __init__(self, world: World) -> None:
        self.world = world
        m = world.model
        self.arm_model = mujoco.MjModel.from_xml_string(mjcf.build_arm_xml(world.scene))
        self.arm_data = mujoco.MjData(self.arm_model)
        am = self.arm_model
        if am.nq != len(world.built.arm_qpos_adr):
            raise ValueError(f"the arm model has {am.nq} joints, expected {len(world.built.arm_qpos_adr)}")
        self._jids = [mujoco.mj_name2id(am, mujoco.mjtObj.mjOBJ_JOINT, j.name) for j in rd.ARM_JOINTS]
        self._arm_qadr = _index(np.array([am.jnt_qposadr[j] for j in self._jids]))
        self._full_qadr = _index(world.built.arm_qpos_adr)
        body_full = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, am.body(b).name)
                              for b in range(1, am.nbody)])
        self._geom_full = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, am.geom(g).name)
                                    for g in range(am.ngeom)])
        if np.any(body_full < 0) or np.any(self._geom_full < 0):
            raise ValueError("the arm model has bodies or geoms the world model lacks")
        # slices where the ids are contiguous (they are: the arm is the last body tree), else index arrays
        self._body_arm, self._body_full = _index(np.arange(1, am.nbody)), _index(body_full)
        self._geom_arm, self._geom_full_ix = _index(np.arange(am.ngeom)), _index(self._geom_full)
        self.robot_geoms = self._geom_full  # full-model ids, in arm-model order
        self._is_robot = world.built.geoms.is_robot
        self._upstream = self._joints_upstream()  # (joints, arm geoms) bool
        self.self_pairs = self._self_pairs()
        self._sync_key: bytes | None = None
        self._scene_key: tuple | None = None
        # (robot geom, geom) pairs MuJoCo may collide by their bodies (<exclude>, e.g. base_link on its platform)
        excluded = {int(x) for x in m.exclude_signature}
        self._allowed = np.ones((len(self._geom_full), m.ngeom), bool)
        for r, body in enumerate(m.geom_bodyid[self._geom_full].tolist()):
            for other in np.unique(m.geom_bodyid).tolist():
                if ((min(body, other) << 16) + max(body, other)) in excluded:
                    self._allowed[r] &= m.geom_bodyid != other
        self.sync()

    def sync(self) -> None:
        """Copy the robot geoms' frames and bounds from the world model (the fingers move with the opening)."""
        m, am = self.world.model, self.arm_model
        key = b"".join(getattr(m, name)[self._geom_full].tobytes() for name in self._SYNCED)
        if key == self._sync_key:
            return
        for name in self._SYNCED:
            getattr(am, name)[:] = getattr(m, name)[self._geom_full]
        self._sync_key = key
        self._scene_key = None  # the robot's bounds changed: prepare_scene again
        self.reach_m = self._reach()
        cores = [_core_capsule(int(am.geom_type[g]), am.geom_size[g]) for g in range(am.ngeom)]
        self._core_half = np.array([c[0] for c in cores]).reshape(-1, 3)  # segment half-vectors, local
        self._core_radius = np.array([c[1] for c in cores])

    def _joints_upstream(self) -> np.ndarray:
        am = self.arm_model
        up = np.zeros((len(self._jids), am.ngeom), bool)
        for jj, jid in enumerate(self._jids):
            if np.any(am.jnt_pos[jid] != 0):
                raise ValueError(f"{rd.ARM_JOINTS[jj].name}: expected the hinge at its body's origin")
            jbody = int(am.jnt_bodyid[jid])
            for g in range(am.ngeom):
                b = int(am.geom_bodyid[g])
                while b > 0 and b != jbody:
                    b = int(am.body_parentid[b])
                up[jj, g] = b == jbody
        return up

    def _reach(self) -> np.ndarray:
        """reach_m[j, g]: the most any point of robot geom g can be from joint j's axis (0 if j does not move g)."""
        am = self.arm_model
        reach = np.zeros(self._upstream.shape)
        for jj, jid in enumerate(self._jids):
            jbody = int(am.jnt_bodyid[jid])
            for g in np.flatnonzero(self._upstream[jj]):
                b = int(am.geom_bodyid[g])
                chain = 0.0
                while b != jbody:  # from the geom's body up to the joint's body: each origin offset
                    chain += float(np.linalg.norm(am.body_pos[b]))
                    b = int(am.body_parentid[b])
                reach[jj, g] = chain + float(np.linalg.norm(am.geom_pos[g])) + float(am.geom_rbound[g])
        return reach

    def _self_pairs(self) -> np.ndarray:
        """Robot geom pairs (arm-model indices) MuJoCo may collide: not in one welded body, not a
        welded body and its parent's (MuJoCo's parent filter), not excluded."""
        am = self.arm_model
        excluded = {int(s) for s in am.exclude_signature}
        filter_parent = not (self.world.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
        out = []
        for a in range(am.ngeom):
            for b in range(a + 1, am.ngeom):
                ba, bb = int(am.geom_bodyid[a]), int(am.geom_bodyid[b])
                wa, wb = int(am.body_weldid[ba]), int(am.body_weldid[bb])
                if wa == wb:
                    continue
                parent_a, parent_b = (int(am.body_weldid[am.body_parentid[x]]) for x in (wa, wb))
                if filter_parent and wa != 0 and wb != 0 and (wa == parent_b or wb == parent_a):
                    continue
                if ((min(ba, bb) << 16) + max(ba, bb)) in excluded:
                    continue
                out.append((a, b))
        return np.array(out, int).reshape(-1, 2)

    def step_travel_m(self, dq_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For joint steps (rows of ``dq_rad``, linear interpolation): bounds on how much any
        robot-scene distance (steps,) and each :attr:`self_pairs` distance (steps, pairs) can
        shrink during each step."""
        adq = np.abs(np.asarray(dq_rad, float)).reshape(-1, len(self._jids))
        t = adq @ self.reach_m  # (steps, robot geoms): scene geoms are static
        scene = t.max(axis=1) if t.shape[1] else np.zeros(len(t))
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        up = self._upstream
        # only the joints that move one geom of a pair and not the other move them apart
        w_pair = self.reach_m[:, b] * (up[:, b] & ~up[:, a]) + self.reach_m[:, a] * (up[:, a] & ~up[:, b])
        return scene, adq @ w_pair

    def place(self, q_rad: np.ndarray) -> None:
        w, ad = self.world, self.arm_data
        d = w.data
        ad.qpos[self._arm_qadr] = q_rad
        mujoco.mj_kinematics(self.arm_model, ad)
        d.qpos[self._full_qadr] = q_rad
        ba, bf = self._body_arm, self._body_full
        d.xpos[bf] = ad.xpos[ba]
        d.xquat[bf] = ad.xquat[ba]
        d.xmat[bf] = ad.xmat[ba]
        d.xipos[bf] = ad.xipos[ba]
        d.ximat[bf] = ad.ximat[ba]
        ga, gf = self._geom_arm, self._geom_full_ix
        d.geom_xpos[gf] = ad.geom_xpos[ga]
        d.geom_xmat[gf] = ad.geom_xmat[ga]

    def raw_contacts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(robot geom, other geom, dist) of the robot contacts now, as :meth:`World.contacts` lists them."""
        w = self.world
        mujoco.mj_collision(w.model, w.data)
        return self._robot_rows()

    def _robot_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d, w = self.world.data, self.world
        n = d.ncon
        if n == 0:
            e = np.zeros(0, int)
            return e, e, np.zeros(0)
        geom = d.contact.geom[:n]
        dist = d.contact.dist[:n]
        g1, g2 = geom[:, 0], geom[:, 1]
        r1, r2 = self._is_robot[g1], self._is_robot[g2]
        keep = r1 | r2
        rob = np.where(r1, g1, g2)[keep]
        oth = np.where(r1, g2, g1)[keep]
        dist = dist[keep]
        if w.grasped_apple_id is not None:
            k = w.built.geoms.apple_id[oth] != w.grasped_apple_id
            rob, oth, dist = rob[k], oth[k], dist[k]
        return rob, oth, dist

    def prepare_scene(self) -> None:
        """World-frame bounding boxes of the scene geoms a robot contact can involve (all but a held
        apple), for :meth:`scene_clearance_m`; kept while the apples stay where they are. The scene
        must not move otherwise (no wind)."""
        w = self.world
        m, d = w.model, w.data
        self._near_cache: tuple[float, np.ndarray] | None = None
        mocap = d.mocap_pos.copy()
        if w.grasped_apple_id is not None:  # a held apple is no obstacle: its moves do not count
            mocap[w.built.apple_mocap[w.grasped_apple_id]] = 0.0
        key = (w.grasped_apple_id, mocap.tobytes())  # the scene moves only with the apples
        if key == self._scene_key:
            return
        self._scene_key = key
        scene = ~self._is_robot
        if w.grasped_apple_id is not None:
            scene &= w.built.geoms.apple_id != w.grasped_apple_id
        ids = np.flatnonzero(scene)
        lo, hi = _world_aabbs(m, d, ids)
        allowed = self._allowed[:, ids]
        # robot geoms no joint moves (the base) keep one clearance for the whole motion
        moving = self.reach_m.max(axis=0) > 0
        rlo, rhi = _world_aabbs(m, d, self._geom_full)
        self._static_clear_m = self.PROBE_RANGE_M
        for row in np.flatnonzero(~moving):
            g = _box_distance(rlo[row][None], rhi[row][None], lo[allowed[row]], hi[allowed[row]])
            self._static_clear_m = min(self._static_clear_m, float(g.min(initial=np.inf)))
        self._moving = np.flatnonzero(moving)
        # the moving geoms' exclusions, as (row among the moving, scene indices)
        self._excl = [(k, np.flatnonzero(~allowed[r])) for k, r in enumerate(self._moving) if not allowed[r].all()]
        self._scene_lo, self._scene_hi = lo, hi

    def scene_clearance_m(self, travel_m: float | None = None) -> float:
        """A lower bound, now, on the distance from the robot to the scene, capped at
        ``PROBE_RANGE_M``: distances between the geoms' bounding boxes (each geom lies in its
        box). Needs :meth:`prepare_scene` and :meth:`place`.

        ``travel_m``, if given, bounds how far any robot point has moved since :meth:`prepare_scene`
        (non-decreasing between calls): the scene geoms near the robot are then listed with
        ``CANDIDATE_PAD_M`` to spare and that list is reused until the robot may have moved that far."""
        w = self.world
        cap = self.PROBE_RANGE_M
        lo, hi = _world_aabbs(w.model, w.data, self._geom_full[self._moving])
        slo, shi = self._scene_lo, self._scene_hi
        cached = self._near_cache
        if travel_m is not None and cached is not None and travel_m - cached[0] <= self.CANDIDATE_PAD_M:
            near = cached[1]
        else:
            pad = cap + (self.CANDIDATE_PAD_M if travel_m is not None else 0.0)
            ulo, uhi = lo.min(axis=0) - pad, hi.max(axis=0) + pad
            near = np.flatnonzero((slo[:, 0] <= uhi[0]) & (shi[:, 0] >= ulo[0]) & (slo[:, 1] <= uhi[1])
                                  & (shi[:, 1] >= ulo[1]) & (slo[:, 2] <= uhi[2]) & (shi[:, 2] >= ulo[2]))
            self._near_cache = (travel_m, near) if travel_m is not None else None
        scene_m = min(cap, self._static_clear_m)
        if near.size:
            dist = _box_distance(lo[:, None], hi[:, None], slo[near][None], shi[near][None])  # (moving, near)
            for k, cols in self._excl:
                dist[k, np.isin(near, cols)] = np.inf
            scene_m = min(scene_m, float(dist.min()))
        return scene_m

    def self_clearance_m(self) -> np.ndarray:
        """Per pair of :attr:`self_pairs`: a lower bound on its distance (each robot geom lies in a
        capsule around its core segment), capped at ``PROBE_RANGE_M``. Needs :meth:`place`."""
        ad = self.arm_data
        R = ad.geom_xmat.reshape(-1, 3, 3)
        axis_w = np.einsum("gij,gj->gi", R, self._core_half)
        p0, p1 = ad.geom_xpos - axis_w, ad.geom_xpos + axis_w
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        dist = segment_distance(p0[a], p1[a], p0[b], p1[b]) - self._core_radius[a] - self._core_radius[b]
        return np.minimum(np.maximum(dist, 0.0), self.PROBE_RANGE_M)


def _box_distance(lo1: np.ndarray, hi1: np.ndarray, lo2: np.ndarray, hi2: np.ndarray) -> np.ndarray:
    """Euclidean distances between axis-aligned boxes (broadcast over leading axes; 0 if they overlap)."""
    gap = np.maximum(np.maximum(lo2 - hi1, lo1 - hi2), 0.0)
    return np.sqrt(np.einsum("...k,...k->...", gap, gap))


def _core_capsule(geom_type: int, size: np.ndarray) -> tuple[np.ndarray, float]:
    """(half-vector of a segment through the geom's centre, radius): a capsule containing the geom."""
    if geom_type in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
        return np.array([0.0, 0.0, float(size[1])]), float(size[0])
    if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.zeros(3), float(size[0])
    if geom_type in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_ELLIPSOID):  # inside the box of half-sizes
        k = int(np.argmax(size[:3]))
        h = np.zeros(3)
        h[k] = float(size[k])
        return h, float(np.linalg.norm(np.delete(size[:3], k)))
    raise ValueError(f"ArmProbe: no bounding capsule for robot geom type {geom_type}")


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Closest distances between segments p0-p1 and q0-q1 (rows), as in Ericson, *Real-Time
    Collision Detection* 5.1.9 (degenerate segments handled as points)."""
    eps = 1e-12
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    denom = a * e - b * b
    pa, pe = a > eps, e > eps  # p, q are proper segments (else points)
    a1, e1 = np.where(pa, a, 1.0), np.where(pe, e, 1.0)
    den1 = np.where(denom > eps, denom, 1.0)
    # both proper: s on the infinite lines, clamped; t from s; if t leaves [0, 1], clamp it and redo s
    s = np.where(denom > eps, np.clip((b * f - c * e) / den1, 0.0, 1.0), 0.0)
    t = (b * s + f) / e1
    s = np.where(t < 0.0, np.clip(-c / a1, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a1, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # q a point: t = 0, s = the projection of q on p; p a point: s = 0, t = the projection of p on q
    s = np.where(pe, s, np.clip(-c / a1, 0.0, 1.0))
    t = np.where(pe, t, 0.0)
    s = np.where(pa, s, 0.0)
    t = np.where(pa, t, np.where(pe, np.clip(f / e1, 0.0, 1.0), 0.0))
    diff = (p0 + s[:, None] * d1) - (q0 + t[:, None] * d2)
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def _world_aabbs(m: mujoco.MjModel, d: mujoco.MjData, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned boxes (lo, hi) around geoms ``ids``, from MuJoCo's local ``geom_aabb``
    (a plane's is a half-space-sized box below it)."""
    R = d.geom_xmat[ids].reshape(-1, 3, 3)
    box = m.geom_aabb[ids]
    centre = d.geom_xpos[ids] + np.einsum("gij,gj->gi", R, box[:, :3])
    half = np.einsum("gij,gj->gi", np.abs(R), box[:, 3:])
    return centre - half, centre + half


def _index(ids: np.ndarray) -> slice | np.ndarray:
    ids = np.asarray(ids, int)
    if len(ids) and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids))):
        return slice(int(ids[0]), int(ids[0]) + len(ids))
    return ids
