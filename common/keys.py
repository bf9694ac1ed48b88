"""The zenoh key space: every key expression is built here, from a robot namespace.

All keys live under ``pomona/<robot_id>/``. The twin's keys sit under the verbatim chunk
``@sim`` (``pomona/<robot_id>/@sim/...``): zenoh wildcards never match a chunk that
starts with ``@``, so a dashboard subscribed to ``pomona/<robot_id>/**`` never sees
simulator traffic and a real robot never answers it. docs/KEYS.md documents every key;
``tests/test_keys.py`` fails when a key here is missing there.

Services never spell a key by hand: they call ``KeySpace(robot_id).<name>``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .messages import PixelClass

ROOT = "pomona"
_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

SERVICES: tuple[str, ...] = ("sim", "camera", "perception", "planner", "arm", "orchestrator", "viz")


def _check_chunk(kind: str, value: str) -> str:
    if not _ID_RE.match(value):
        raise ValueError(f"{kind} must be 1-64 characters of [A-Za-z0-9_-], got {value!r}")
    return value


@dataclass(frozen=True)
class KeySpace:
    """Key expressions of one robot. ``KeySpace("orchard1").camera_frame`` -> ``pomona/orchard1/camera/frame``."""

    robot_id: str = "default"

    def __post_init__(self) -> None:
        _check_chunk("robot_id", self.robot_id)

    def _k(self, *chunks: str) -> str:
        return "/".join((ROOT, self.robot_id, *chunks))

    @property
    def prefix(self) -> str:
        return self._k()

    @property
    def everything(self) -> str:
        """Every robot key (never the @sim ones)."""
        return self._k("**")

    # camera
    @property
    def camera_frame(self) -> str:
        return self._k("camera", "frame")

    @property
    def camera_capture(self) -> str:
        return self._k("camera", "capture")

    # perception
    @property
    def perception_update_scene(self) -> str:
        return self._k("perception", "update_scene")

    @property
    def perception_apple_pose(self) -> str:
        return self._k("perception", "apple_pose")

    def perception_cloud(self, cls: PixelClass | str) -> str:
        name = cls.name.lower() if isinstance(cls, PixelClass) else _check_chunk("cloud class", cls)
        return self._k("perception", "cloud", name)

    @property
    def perception_clouds(self) -> str:
        """Wildcard matching every per-class cloud."""
        return self._k("perception", "cloud", "*")

    @property
    def perception_apples(self) -> str:
        return self._k("perception", "apples")

    @property
    def perception_labels(self) -> str:
        return self._k("perception", "labels")

    @property
    def perception_summary(self) -> str:
        return self._k("perception", "summary")

    # planner
    @property
    def planner_plan(self) -> str:
        return self._k("planner", "plan")

    @property
    def planner_scene(self) -> str:
        return self._k("planner", "scene")

    @property
    def planner_trajectory(self) -> str:
        return self._k("planner", "trajectory")

    # arm
    @property
    def arm_joint_state(self) -> str:
        return self._k("arm", "joint_state")

    @property
    def arm_gripper_state(self) -> str:
        return self._k("arm", "gripper_state")

    @property
    def arm_execute(self) -> str:
        return self._k("arm", "execute")

    @property
    def arm_gripper(self) -> str:
        return self._k("arm", "gripper")

    @property
    def arm_stop(self) -> str:
        return self._k("arm", "stop")

    @property
    def arm_heartbeat(self) -> str:
        return self._k("arm", "heartbeat")

    # orchestrator
    @property
    def orchestrator_state(self) -> str:
        return self._k("orchestrator", "state")

    @property
    def orchestrator_event(self) -> str:
        return self._k("orchestrator", "event")

    @property
    def orchestrator_attempt(self) -> str:
        return self._k("orchestrator", "attempt")

    @property
    def orchestrator_command(self) -> str:
        return self._k("orchestrator", "command")

    # liveliness
    def health(self, service: str) -> str:
        return self._k("health", _check_chunk("service", service))

    @property
    def health_all(self) -> str:
        return self._k("health", "*")

    # the digital twin (verbatim @sim chunk: never matched by robot wildcards)
    @property
    def sim_render(self) -> str:
        return self._k("@sim", "render")

    @property
    def sim_execute(self) -> str:
        return self._k("@sim", "execute")

    @property
    def sim_gripper(self) -> str:
        return self._k("@sim", "gripper")

    @property
    def sim_state(self) -> str:
        return self._k("@sim", "state")

    @property
    def sim_ground_truth(self) -> str:
        return self._k("@sim", "ground_truth")

    @property
    def sim_reset(self) -> str:
        return self._k("@sim", "reset")


def documented_key_templates() -> list[str]:
    """Every concrete key of ``KeySpace("<robot_id>")``, as written in docs/KEYS.md."""
    ks = KeySpace("ROBOT")
    out: list[str] = []
    for name in dir(KeySpace):
        if name.startswith("_") or name in ("robot_id", "prefix", "everything"):
            continue
        attr = getattr(KeySpace, name)
        if isinstance(attr, property):
            out.append(getattr(ks, name))
    out += [ks.perception_cloud(c) for c in PixelClass]
    out += [ks.health(s) for s in SERVICES]
    return sorted(k.replace("ROBOT", "<robot_id>") for k in out)
