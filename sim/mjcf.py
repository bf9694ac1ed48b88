"""Build the MuJoCo model (MJCF XML) of a :class:`~pomona.sim.scene.Scene` plus the Gen3 Lite.

The arm comes from ``common/robot_description.py`` alone: one body per link, hinge joints
about each child's +z, the fitted capsules, the gripper-body box, the D435 box, two finger
envelope boxes of ``common/robot.py`` (resized in place as the gripper opens and closes), a
``tool_frame`` site and a MuJoCo camera at ``camera_color_optical_frame``. MuJoCo cameras
look along their -z with y up; the optical frame looks along +z with y down, so the camera
is the optical frame turned by pi about its x axis.

Every geom is named and tagged (:class:`GeomTable`) with its pixel class, its object kind
(trunk, branch, pole, wire, leaf, petiole, apple, ...), whether it is a hard obstacle, its
apple id and, for the robot, its link. Apples are mocap bodies, so the world can move them
(picked, carried, dropped) without recompiling.

Collision filtering: robot geoms have contype=1/conaffinity=1, scene geoms contype=2/
conaffinity=1, so the robot collides with the scene and with itself (minus the adjacent
pairs of ``DISABLED_COLLISION_PAIRS``), and scene geoms never collide with each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.messages import PixelClass
from pomona.common.robot import finger_boxes_local

from .scene import OBJECT_CLASSES, Scene, pole_class

CAMERA_NAME = "d435_color"
TOOL_SITE = "tool_frame"
OPTICAL_SITE = "camera_color_optical_frame"
FINGER_GEOMS = ("left_finger_box", "right_finger_box")
FINGER_LINKS = ("left_finger", "right_finger")
ROBOT_LINKS = ("base_link", *(j.child for j in rd.ARM_JOINTS), "gripper_base_link", "camera_link", *FINGER_LINKS)


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _quat_wxyz_from_rpy(rpy) -> str:
    return _f(frames.quat_xyzw_to_wxyz(frames.matrix_to_quat_xyzw(frames.rpy_to_matrix(rpy))))


def camera_fovy_deg(height: int, fy_px: float) -> float:
    return math.degrees(2.0 * math.atan(0.5 * height / fy_px))


@dataclass
class GeomTable:
    """Per-geom tags, indexed by MuJoCo geom id."""

    pixel_class: np.ndarray  # uint8 PixelClass
    apple_id: np.ndarray  # int32, -1 for non-apples
    hard: np.ndarray  # bool
    kind: list[str]  # trunk | branch | pole | wire | leaf | petiole | apple | ground | far_tree | platform | box | robot
    link: list[str]  # robot link name, "" for scene geoms
    name: list[str]

    @property
    def is_robot(self) -> np.ndarray:
        return np.array([k == "robot" for k in self.kind])


@dataclass
class BuiltModel:
    model: mujoco.MjModel
    geoms: GeomTable
    xml: str
    apple_mocap: dict[int, int]  # apple_id -> mocap index
    finger_geoms: tuple[int, int]
    arm_qpos_adr: np.ndarray  # qpos address of joint_1..joint_6
    tool_site: int
    camera_id: int


class _Xml:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.tags: dict[str, tuple[str, str, int]] = {}  # geom name -> (kind, link, apple_id)

    def add(self, s: str) -> None:
        self.lines.append(s)

    def geom(self, name: str, kind: str, attrs: str, *, link: str = "", apple_id: int = -1,
             robot: bool = False) -> None:
        ct = "1" if robot else "2"
        self.tags[name] = (kind, link, apple_id)
        self.add(f'<geom name="{name}" {attrs} contype="{ct}" conaffinity="1"/>')


def _robot_xml(x: _Xml, scene: Scene) -> None:
    st = scene.station
    x.add(f'<body name="base_link" pos="{_f(st.base_m)}" quat="{_quat_wxyz_from_rpy((0, 0, st.base_yaw_rad))}">')
    caps = {c.link: c for c in rd.CAPSULES}
    arm_rgba = 'rgba="0.80 0.80 0.82 1"'

    def capsule(link: str) -> None:
        c = caps[link]
        x.geom(f"{link}_capsule", "robot", f'type="capsule" fromto="{_f(c.p0)} {_f(c.p1)}" size="{c.radius_m}" {arm_rgba}',
               link=link, robot=True)

    capsule("base_link")
    depth = 1
    for j in rd.ARM_JOINTS:
        x.add(f'<body name="{j.child}" pos="{_f(j.xyz)}" quat="{_quat_wxyz_from_rpy(j.rpy)}">')
        x.add(f'<joint name="{j.name}" type="hinge" axis="0 0 1" range="{j.lower_rad} {j.upper_rad}" limited="true"/>')
        if j.child in caps:
            capsule(j.child)
        depth += 1
    fixed = {f.name: f for f in rd.FIXED_FRAMES}
    # end_effector_link -> dummy_link -> gripper_base_link (identity), tool_frame, camera_link -> optical
    g = fixed["gripper_base_link"]
    d = fixed["dummy_link"]
    if any(v != 0 for v in (*g.xyz, *g.rpy, *d.xyz, *d.rpy)):
        raise ValueError("mjcf expects dummy_link and gripper_base_link at the end_effector_link origin")
    x.add('<body name="gripper_base_link">')
    b = rd.GRIPPER_BODY_BOX
    x.geom("gripper_body_box", "robot", f'type="box" pos="{_f(b.centre)}" size="{_f(b.half_extents)}" '
           f'quat="{_quat_wxyz_from_rpy(b.rpy)}" rgba="0.2 0.2 0.22 1"', link="gripper_base_link", robot=True)
    t = fixed["tool_frame"]
    x.add(f'<site name="{TOOL_SITE}" pos="{_f(t.xyz)}" quat="{_quat_wxyz_from_rpy(t.rpy)}" size="0.004" rgba="1 0 0 0"/>')
    c = fixed["camera_link"]
    x.add(f'<body name="camera_link" pos="{_f(c.xyz)}" quat="{_quat_wxyz_from_rpy(c.rpy)}">')
    cb = rd.CAMERA_BOX
    x.geom("camera_box", "robot", f'type="box" pos="{_f(cb.centre)}" size="{_f(cb.half_extents)}" rgba="0.15 0.15 0.15 1"',
           link="camera_link", robot=True)
    o = fixed["camera_color_optical_frame"]
    x.add(f'<body name="{OPTICAL_SITE}" pos="{_f(o.xyz)}" quat="{_quat_wxyz_from_rpy(o.rpy)}">')
    x.add(f'<site name="{OPTICAL_SITE}" size="0.002" rgba="0 0 1 0"/>')
    fovy = camera_fovy_deg(scene.sensor.height, scene.sensor.fy_px)
    # MuJoCo camera = optical frame rotated by pi about x (looks along -z, y up).
    x.add(f'<camera name="{CAMERA_NAME}" quat="0 1 0 0" fovy="{fovy:.6f}"/>')
    x.add("</body></body>")  # optical, camera_link
    # Finger envelope boxes (common/robot.py, the planner's own), placed for the open gripper;
    # the world resizes them in place when the gripper moves (World.set_gripper_width).
    for box in finger_boxes_local(rd.GRIPPER_OPEN_WIDTH_M):
        ln = box.name.replace("_box", "")
        x.geom(box.name, "robot", f'type="box" pos="{_f(box.T_frame_shape[:3, 3])}" size="{_f(box.half_extents_m)}" '
               'rgba="0.25 0.25 0.27 1"', link=ln, robot=True)
    x.add("</body>")  # gripper_base_link
    x.add("</body>" * (depth))  # arm links + base_link


def build_xml(scene: Scene) -> tuple[str, dict[str, tuple[str, str, int]]]:
    x = _Xml()
    s = scene.sensor
    bg = scene.background
    lt = scene.lighting
    x.add(f'<mujoco model="orchard_{scene.scene_id}">')
    x.add('<compiler angle="radian" autolimits="true"/>')
    x.add('<option timestep="0.002" gravity="0 0 -9.81"/>')
    x.add('<size memory="64M"/>')
    x.add('<statistic extent="10" center="0 0.5 1"/>')
    x.add("<visual>")
    x.add(f'<global offwidth="{s.width}" offheight="{s.height}"/>')
    x.add('<quality shadowsize="2048" offsamples="0" numslices="16" numstacks="10"/>')
    x.add('<map znear="0.002" zfar="6" haze="0.15" shadowclip="4"/>')
    x.add(f'<headlight ambient="{_f(lt.ambient)}" diffuse="{_f(lt.headlight_diffuse)}" specular="0 0 0"/>')
    x.add(f'<rgba haze="{_f(bg.sky_bottom_rgb)} 1"/>')
    x.add("</visual>")
    x.add("<asset>")
    x.add(f'<texture name="sky" type="skybox" builtin="gradient" rgb1="{_f(bg.sky_top_rgb)}" '
          f'rgb2="{_f(bg.sky_bottom_rgb)}" width="256" height="1536"/>')
    x.add(f'<texture name="grass" type="2d" builtin="flat" rgb1="{_f(bg.ground_rgba[:3])}" '
          f'rgb2="{_f(bg.ground_rgba2[:3])}" mark="random" random="0.35" markrgb="{_f(bg.ground_rgba2[:3])}" '
          f'width="512" height="512"/>')
    x.add('<material name="grass" texture="grass" texrepeat="8 8" texuniform="true" specular="0" shininess="0"/>')
    x.add('<material name="matte" specular="0.05" shininess="0.1"/>')
    x.add('<material name="apple" specular="0.35" shininess="0.6"/>')
    x.add("</asset>")
    x.add("<worldbody>")
    for i, li in enumerate(lt.lights):
        kind = 'type="directional"' if li.directional else ""
        x.add(f'<light name="light_{i}" {kind} pos="{_f(li.position_m)}" dir="{_f(li.direction)}" '
              f'diffuse="{_f(li.diffuse)}" specular="{_f(li.specular)}" castshadow="{str(li.cast_shadow).lower()}"/>')
    x.geom("ground", "ground", 'type="plane" size="30 30 0.1" material="grass"')
    for i, ft in enumerate(bg.far_trees):
        x.geom(f"far_tree_{i}", "far_tree", f'type="ellipsoid" pos="{_f(ft.centre_m)}" size="{_f(ft.size_m)}" '
               f'rgba="{_f(ft.rgba)}" material="matte"')
    for p in scene.poles:
        pole_top = (p.base_m[0], p.base_m[1], p.base_m[2] + p.height_m)
        x.geom(p.name, "pole", f'type="cylinder" fromto="{_f(p.base_m)} {_f(pole_top)}" size="{p.radius_m}" '
               f'rgba="{_f(p.rgba)}" material="matte"')
    for w in scene.wires:
        x.geom(w.name, "wire", f'type="capsule" fromto="{_f(w.p0_m)} {_f(w.p1_m)}" size="{w.radius_m}" rgba="{_f(w.rgba)}"')
    for b in scene.branches:
        x.geom(b.name, b.kind, f'type="capsule" fromto="{_f(b.p0_m)} {_f(b.p1_m)}" size="{b.radius_m}" '
               f'rgba="{_f(b.rgba)}" material="matte"')
    for leaf in scene.leaves:
        q = frames.quat_xyzw_to_wxyz(np.asarray(leaf.quat_xyzw, float) / np.linalg.norm(leaf.quat_xyzw))
        x.geom(leaf.name, "leaf", f'type="{leaf.shape}" pos="{_f(leaf.centre_m)}" size="{_f(leaf.size_m)}" '
               f'quat="{_f(q)}" rgba="{_f(leaf.rgba)}" material="matte"')
    for a in scene.apples:
        c_m = np.asarray(a.centre_m)
        top = np.asarray(a.stem_top())
        d = (top - c_m) / np.linalg.norm(top - c_m)
        start = c_m + d * (a.radius_m * 0.9)
        x.geom(f"petiole_{a.apple_id}", "petiole", f'type="cylinder" fromto="{_f(start)} {_f(top)}" '
               f'size="{a.petiole_radius_m}" rgba="0.35 0.30 0.15 1"', apple_id=-1)
    # station: platform, box
    st = scene.station
    ph = st.base_m[2]
    cx, cy = st.platform_centre_xy_m
    x.add(f'<body name="platform" pos="{cx} {cy} {ph / 2}">')
    if ph > 0.005:  # a base on the ground has no platform
        x.geom("platform", "platform", f'type="box" size="{st.platform_half_m[0]} {st.platform_half_m[1]} {ph / 2}" '
               f'rgba="{_f(st.platform_rgba)}" material="matte"')
    x.add("</body>")
    bx = st.box
    bxc = np.asarray(bx.centre_m)
    hx, hy = bx.inner_half_m
    t, hh = bx.wall_thickness_m, bx.wall_height_m / 2
    rgba = f'rgba="{_f(bx.rgba)}" material="matte"'
    parts = {
        "box_floor": ((0, 0, -t / 2), (hx + t, hy + t, t / 2)),
        "box_wall_xp": ((hx + t / 2, 0, hh), (t / 2, hy + t, hh)),
        "box_wall_xn": ((-hx - t / 2, 0, hh), (t / 2, hy + t, hh)),
        "box_wall_yp": ((0, hy + t / 2, hh), (hx, t / 2, hh)),
        "box_wall_yn": ((0, -hy - t / 2, hh), (hx, t / 2, hh)),
    }
    for name, (off, half) in parts.items():
        x.geom(name, "box", f'type="box" pos="{_f(bxc + np.asarray(off))}" size="{_f(half)}" {rgba}')
    for a in scene.apples:
        x.add(f'<body name="{a.name}" mocap="true" pos="{_f(a.centre_m)}">')
        x.geom(a.name, "apple", f'type="sphere" size="{a.radius_m}" rgba="{_f(a.colour_rgba())}" material="apple"',
               apple_id=a.apple_id)
        x.add("</body>")
    _robot_xml(x, scene)
    x.add("</worldbody>")
    x.add("<contact>")
    for a, b in rd.DISABLED_COLLISION_PAIRS:
        x.add(f'<exclude body1="{a}" body2="{b}"/>')
    x.add('<exclude body1="base_link" body2="platform"/>')
    x.add("</contact>")
    x.add("</mujoco>")
    return "\n".join(x.lines), x.tags


def build_arm_xml(scene: Scene) -> str:
    """The arm alone (same bodies, joints, geoms and sites as in :func:`build_xml`, no scene).

    Its forward kinematics is bitwise the full model's for the robot bodies and geoms (same
    compiled frames, same operations), at a fraction of the cost: the judge uses it to move the
    robot between collision checks without recomputing thousands of static scene geoms, and its
    collision pass (same excluded pairs) to bound the arm's distance to itself."""
    x = _Xml()
    x.add(f'<mujoco model="arm_{scene.scene_id}">')
    x.add('<compiler angle="radian" autolimits="true"/>')
    x.add("<worldbody>")
    _robot_xml(x, scene)
    x.add("</worldbody>")
    x.add("<contact>")
    for a, b in rd.DISABLED_COLLISION_PAIRS:
        x.add(f'<exclude body1="{a}" body2="{b}"/>')
    x.add("</contact>")
    x.add("</mujoco>")
    return "\n".join(x.lines)


def build_model(scene: Scene) -> BuiltModel:
    xml, tags = build_xml(scene)
    model = mujoco.MjModel.from_xml_string(xml)
    n = model.ngeom
    pixel_class = np.full(n, PixelClass.BACKGROUND, np.uint8)
    apple_id = np.full(n, -1, np.int32)
    hard = np.zeros(n, bool)
    kind = [""] * n
    link = [""] * n
    names = [""] * n
    pole_cls = {p.name: pole_class(p) for p in scene.poles}
    for gid in range(n):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid)
        if name is None or name not in tags:
            raise ValueError(f"geom {gid} has no tag (name {name!r})")
        k, ln, aid = tags[name]
        cls, is_hard = OBJECT_CLASSES[k]
        if k == "pole":
            cls = pole_cls[name]
        pixel_class[gid] = cls
        apple_id[gid] = aid
        hard[gid] = is_hard
        kind[gid] = k
        link[gid] = ln
        names[gid] = name
    apple_mocap = {}
    for a in scene.apples:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, a.name)
        apple_mocap[a.apple_id] = int(model.body_mocapid[bid])
    fg = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in FINGER_GEOMS)
    aq = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j.name)] for j in rd.ARM_JOINTS])
    return BuiltModel(
        model=model,
        geoms=GeomTable(pixel_class, apple_id, hard, kind, link, names),
        xml=xml,
        apple_mocap=apple_mocap,
        finger_geoms=(fg[0], fg[1]),
        arm_qpos_adr=aq,
        tool_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TOOL_SITE),
        camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME),
    )
