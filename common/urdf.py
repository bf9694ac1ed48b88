"""Emit the Gen3 Lite description as a URDF string (kinematics, limits and the simple collision
shapes), for tools that want a URDF (viewers, MoveIt, pinocchio's parser).

:mod:`robot` builds the same model directly in code; ``tests/test_robot.py`` parses this URDF
with pinocchio and checks that both give the same forward kinematics. Capsules are written as
``<cylinder>`` plus two ``<sphere>`` collision elements (URDF has no capsule).
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from . import frames
from . import robot_description as rd
from .robot import ARM_LINKS, BoxShape, CapsuleShape, collision_shapes_local


def _v(x: object) -> str:
    return " ".join(repr(float(c)) for c in np.asarray(x, dtype=float))


def _origin(T: np.ndarray) -> str:
    return f'<origin xyz="{_v(T[:3, 3])}" rpy="{_v(frames.matrix_to_rpy(T[:3, :3]))}"/>'


def gen3_lite_urdf(gripper_width_m: float = rd.GRIPPER_OPEN_WIDTH_M, name: str = "gen3_lite") -> str:
    """The URDF text. Collision boxes of the fingers are for the opening ``gripper_width_m``."""
    links = list(ARM_LINKS) + [f.name for f in rd.FIXED_FRAMES]
    collisions: dict[str, list[str]] = {n: [] for n in links}
    for s in collision_shapes_local(gripper_width_m):
        T = s.T_frame_shape
        if isinstance(s, CapsuleShape):
            p0, p1 = s.endpoints()
            collisions[s.link].append(
                f'<collision name={quoteattr(s.name)}>{_origin(T)}'
                f'<geometry><cylinder radius="{s.radius_m!r}" length="{2 * s.half_length_m!r}"/></geometry></collision>')
            for k, p in enumerate((p0, p1)):
                collisions[s.link].append(
                    f'<collision name={quoteattr(f"{s.name}_end{k}")}><origin xyz="{_v(p)}" rpy="0 0 0"/>'
                    f'<geometry><sphere radius="{s.radius_m!r}"/></geometry></collision>')
        elif isinstance(s, BoxShape):
            collisions[s.link].append(
                f'<collision name={quoteattr(s.name)}>{_origin(T)}'
                f'<geometry><box size="{_v(2 * s.half_extents_m)}"/></geometry></collision>')
    out = [f'<?xml version="1.0"?>\n<robot name={quoteattr(name)}>']
    for n in links:
        out.append(f"  <link name={quoteattr(n)}>" + "".join(collisions[n]) + "</link>")
    for j in rd.ARM_JOINTS:
        out.append(
            f'  <joint name={quoteattr(j.name)} type="revolute"><parent link={quoteattr(j.parent)}/>'
            f'<child link={quoteattr(j.child)}/><origin xyz="{_v(j.xyz)}" rpy="{_v(j.rpy)}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{j.lower_rad!r}" upper="{j.upper_rad!r}" velocity="{j.velocity_rad_s!r}" '
            f'effort="{j.effort!r}"/></joint>')
    for f in rd.FIXED_FRAMES:
        out.append(
            f'  <joint name={quoteattr(f.name + "_joint")} type="fixed"><parent link={quoteattr(f.parent)}/>'
            f'<child link={quoteattr(f.name)}/><origin xyz="{_v(f.xyz)}" rpy="{_v(f.rpy)}"/></joint>')
    out.append("</robot>\n")
    return "\n".join(out)
