"""The twin's scene model: plain dataclasses, serialised to and from the JSON format of docs/SCENES.md.

A :class:`Scene` lists every object of an orchard row with its class and geometry, plus the
robot station, the background, the lights and the depth sensor's parameters. Scenes come
from :func:`pomona.sim.generate.generate_scene` (procedural, seeded) or from any file in
the format (:func:`load_scene`); both paths give the same dataclasses, and the MuJoCo
model is built from those alone (``mjcf.py``).

Units: metres, radians; positions in the ``world`` frame (z up, +y from the robot towards
the row); quaternions ``(x, y, z, w)``; colours ``rgba`` in 0..1.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pomona.common.messages import PixelClass

FORMAT_NAME = "pomona-scene"
FORMAT_VERSION = 1

Vec3 = tuple[float, float, float]
Rgba = tuple[float, float, float, float]


class SceneError(ValueError):
    """A scene file or dict that does not match the format; ``path`` names the offending field."""

    def __init__(self, path: str, expected: str, got: str = "") -> None:
        self.path = path
        self.expected = expected
        self.got = got
        msg = f"scene field {path!r}: expected {expected}"
        if got:
            msg += f", got {got}"
        super().__init__(msg)


# --------------------------------------------------------------------------- objects


@dataclass(frozen=True)
class Pole:
    """A vertical trellis pole: ``material`` wood -> class BRANCH, iron -> METAL_WIRE; both hard."""

    name: str
    base_m: Vec3
    height_m: float
    radius_m: float
    material: str = "wood"  # wood | iron
    rgba: Rgba = (0.45, 0.33, 0.22, 1.0)


@dataclass(frozen=True)
class Wire:
    """A straight trellis wire from ``p0_m`` to ``p1_m`` (a capsule). Class METAL_WIRE, hard."""

    name: str
    p0_m: Vec3
    p1_m: Vec3
    radius_m: float = 0.001  # bare: 1 mm radius (2 mm wire); coated: 2 mm radius (4 mm)
    coated: bool = False
    rgba: Rgba = (0.55, 0.56, 0.58, 1.0)


@dataclass(frozen=True)
class BranchSegment:
    """One capsule of a tree's skeleton. ``kind`` trunk | branch; class BRANCH, hard.

    ``parent`` names the segment this one grows from (None for a trunk base), so the
    segments of a tree form a tree; ``tree`` names the tree.
    """

    name: str
    tree: str
    p0_m: Vec3
    p1_m: Vec3
    radius_m: float
    kind: str = "branch"
    parent: str | None = None
    rgba: Rgba = (0.36, 0.27, 0.19, 1.0)


@dataclass(frozen=True)
class Leaf:
    """A leaf: a thin ellipsoid (or box) with half-sizes ``size_m`` (length, width, thickness)."""

    name: str
    centre_m: Vec3
    size_m: Vec3
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    shape: str = "ellipsoid"  # ellipsoid | box
    rgba: Rgba = (0.22, 0.45, 0.12, 1.0)


@dataclass(frozen=True)
class Apple:
    """An apple (sphere) hanging from a petiole (a cylinder from its top to ``stem_top_m``)."""

    apple_id: int
    centre_m: Vec3
    radius_m: float
    colour: str = "red"  # red | green | yellow
    rgba: Rgba | None = None  # default: from colour
    stem_top_m: Vec3 | None = None  # default: 2.5 cm above the apple's top
    petiole_radius_m: float = 0.0015

    @property
    def name(self) -> str:
        return f"apple_{self.apple_id}"

    def stem_top(self) -> Vec3:
        if self.stem_top_m is not None:
            return self.stem_top_m
        x, y, z = self.centre_m
        return (x, y, z + self.radius_m + 0.025)

    def colour_rgba(self) -> Rgba:
        if self.rgba is not None:
            return self.rgba
        return APPLE_COLOURS[self.colour]


APPLE_COLOURS: dict[str, Rgba] = {
    "red": (0.70, 0.08, 0.07, 1.0),
    "green": (0.50, 0.72, 0.18, 1.0),
    "yellow": (0.88, 0.78, 0.22, 1.0),
}


@dataclass(frozen=True)
class FarTree:
    """A background blob (ellipsoid) standing for trees of other rows. Class BACKGROUND."""

    centre_m: Vec3
    size_m: Vec3
    rgba: Rgba = (0.15, 0.30, 0.12, 1.0)


@dataclass(frozen=True)
class Background:
    ground_rgba: Rgba = (0.30, 0.45, 0.18, 1.0)
    ground_rgba2: Rgba = (0.22, 0.36, 0.12, 1.0)  # second grass shade (random texture)
    sky_top_rgb: Vec3 = (0.45, 0.62, 0.85)
    sky_bottom_rgb: Vec3 = (0.85, 0.90, 0.95)
    far_trees: list[FarTree] = field(default_factory=list)


@dataclass(frozen=True)
class Light:
    """A light; ``directional`` lights shine along ``direction`` (the sun)."""

    position_m: Vec3 = (0.0, -2.0, 4.0)
    direction: Vec3 = (0.0, 0.4, -1.0)
    diffuse: Vec3 = (0.8, 0.8, 0.8)
    specular: Vec3 = (0.1, 0.1, 0.1)
    directional: bool = True
    cast_shadow: bool = True


@dataclass(frozen=True)
class Lighting:
    ambient: Vec3 = (0.35, 0.35, 0.35)
    headlight_diffuse: Vec3 = (0.15, 0.15, 0.15)
    lights: list[Light] = field(default_factory=lambda: [Light()])


@dataclass(frozen=True)
class CollectionBox:
    """An open-topped box (floor and four walls) that picked apples are dropped into."""

    centre_m: Vec3 = (-0.30, -0.25, 0.55)  # centre of the floor's top face
    inner_half_m: tuple[float, float] = (0.14, 0.11)
    wall_height_m: float = 0.12
    wall_thickness_m: float = 0.01
    rgba: Rgba = (0.25, 0.35, 0.65, 1.0)


@dataclass(frozen=True)
class Station:
    """The robot's place: base pose, platform under it, start pose, and the collection box.

    ``base_m`` is the position of ``base_link`` in world, ``base_yaw_rad`` its rotation about
    world z. The platform is a box from the ground to the base.
    """

    base_m: Vec3 = (0.0, 0.0, 0.55)
    base_yaw_rad: float = math.pi / 2
    start_joints_rad: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    platform_half_m: tuple[float, float] = (0.30, 0.40)
    platform_centre_xy_m: tuple[float, float] = (0.0, -0.15)
    platform_rgba: Rgba = (0.35, 0.35, 0.37, 1.0)
    box: CollectionBox = field(default_factory=CollectionBox)


@dataclass(frozen=True)
class DepthSensor:
    """Colour camera intrinsics (depth is aligned to colour) and the D435i depth noise model."""

    width: int = 640
    height: int = 480
    fy_px: float = 615.0  # fx = fy; principal point at the image centre
    min_range_m: float = 0.28
    max_range_m: float = 6.0
    baseline_m: float = 0.050
    subpixel: float = 0.08  # RMS disparity error (px): sigma_z = z^2 * subpixel / (f * baseline)
    edge_hole_prob: float = 0.5  # chance that a pixel on a depth edge reads 0
    edge_jump_rel: float = 0.04  # a depth edge: neighbouring depths differ by this fraction


@dataclass(frozen=True)
class Wind:
    """Sway of the branches (off by default): each primary branch rotates about its base."""

    enabled: bool = False
    amplitude_rad: float = 0.03
    frequency_hz: float = 0.6


@dataclass(frozen=True)
class Scene:
    scene_id: str
    seed: int = -1  # -1: hand-written
    station: Station = field(default_factory=Station)
    poles: list[Pole] = field(default_factory=list)
    wires: list[Wire] = field(default_factory=list)
    branches: list[BranchSegment] = field(default_factory=list)
    leaves: list[Leaf] = field(default_factory=list)
    apples: list[Apple] = field(default_factory=list)
    background: Background = field(default_factory=Background)
    lighting: Lighting = field(default_factory=Lighting)
    sensor: DepthSensor = field(default_factory=DepthSensor)
    wind: Wind = field(default_factory=Wind)

    def __post_init__(self) -> None:
        validate(self)

    def apple(self, apple_id: int) -> Apple:
        for a in self.apples:
            if a.apple_id == apple_id:
                return a
        raise KeyError(f"scene {self.scene_id!r} has no apple {apple_id}")

    def n_objects(self) -> int:
        return len(self.poles) + len(self.wires) + len(self.branches) + len(self.leaves) + len(self.apples)


# Object type -> (pixel class, hard obstacle?). docs/SCENES.md carries the same table.
def pole_class(p: Pole) -> PixelClass:
    return PixelClass.METAL_WIRE if p.material == "iron" else PixelClass.BRANCH


OBJECT_CLASSES: dict[str, tuple[PixelClass, bool]] = {
    "trunk": (PixelClass.BRANCH, True),
    "branch": (PixelClass.BRANCH, True),
    "pole": (PixelClass.BRANCH, True),  # iron poles: METAL_WIRE
    "wire": (PixelClass.METAL_WIRE, True),
    "leaf": (PixelClass.LEAVES, False),
    "petiole": (PixelClass.LEAVES, False),
    "apple": (PixelClass.APPLE, False),
    "ground": (PixelClass.BACKGROUND, True),
    "far_tree": (PixelClass.BACKGROUND, False),
    "platform": (PixelClass.BACKGROUND, True),
    "box": (PixelClass.BACKGROUND, True),
    "robot": (PixelClass.BACKGROUND, True),
}


# --------------------------------------------------------------------------- validation


def _finite(path: str, v: float) -> None:
    if not math.isfinite(v):
        raise SceneError(path, "a finite number", repr(v))


def validate(scene: Scene) -> None:
    """Check the invariants a dict-level parse cannot: ranges, enums, unique names and ids."""
    names: set[str] = set()

    def unique(path: str, name: str) -> None:
        if name in names:
            raise SceneError(path, "a name unique within the scene", repr(name))
        names.add(name)

    def positive(path: str, v: float) -> None:
        _finite(path, v)
        if not v > 0:
            raise SceneError(path, "a positive number", repr(v))

    for i, p in enumerate(scene.poles):
        unique(f"poles[{i}].name", p.name)
        positive(f"poles[{i}].height_m", p.height_m)
        positive(f"poles[{i}].radius_m", p.radius_m)
        if p.material not in ("wood", "iron"):
            raise SceneError(f"poles[{i}].material", "'wood' or 'iron'", repr(p.material))
    for i, w in enumerate(scene.wires):
        unique(f"wires[{i}].name", w.name)
        positive(f"wires[{i}].radius_m", w.radius_m)
        if math.dist(w.p0_m, w.p1_m) < 1e-6:
            raise SceneError(f"wires[{i}]", "distinct end points p0_m and p1_m")
    seg_names = {b.name for b in scene.branches}
    for i, b in enumerate(scene.branches):
        unique(f"branches[{i}].name", b.name)
        positive(f"branches[{i}].radius_m", b.radius_m)
        if b.kind not in ("trunk", "branch"):
            raise SceneError(f"branches[{i}].kind", "'trunk' or 'branch'", repr(b.kind))
        if b.parent is not None and b.parent not in seg_names:
            raise SceneError(f"branches[{i}].parent", "the name of another branch segment or null", repr(b.parent))
        if math.dist(b.p0_m, b.p1_m) < 1e-6:
            raise SceneError(f"branches[{i}]", "distinct end points p0_m and p1_m")
    for i, leaf in enumerate(scene.leaves):
        unique(f"leaves[{i}].name", leaf.name)
        for k, s in enumerate(leaf.size_m):
            positive(f"leaves[{i}].size_m[{k}]", s)
        if leaf.shape not in ("ellipsoid", "box"):
            raise SceneError(f"leaves[{i}].shape", "'ellipsoid' or 'box'", repr(leaf.shape))
        n = math.sqrt(sum(q * q for q in leaf.quat_xyzw))
        if abs(n - 1.0) > 1e-3:
            raise SceneError(f"leaves[{i}].quat_xyzw", "a unit quaternion (x, y, z, w)", f"norm {n:.4f}")
    ids: set[int] = set()
    for i, a in enumerate(scene.apples):
        if a.apple_id in ids or a.apple_id < 0:
            raise SceneError(f"apples[{i}].apple_id", "a unique non-negative integer", repr(a.apple_id))
        ids.add(a.apple_id)
        unique(f"apples[{i}]", a.name)
        positive(f"apples[{i}].radius_m", a.radius_m)
        positive(f"apples[{i}].petiole_radius_m", a.petiole_radius_m)
        if a.rgba is None and a.colour not in APPLE_COLOURS:
            raise SceneError(f"apples[{i}].colour", f"one of {sorted(APPLE_COLOURS)} (or give rgba)", repr(a.colour))
        if math.dist(a.stem_top(), a.centre_m) <= a.radius_m:
            raise SceneError(f"apples[{i}].stem_top_m", "a point outside the apple")
    sensor = scene.sensor
    if not (0 < sensor.width <= 4096 and 0 < sensor.height <= 4096):
        raise SceneError("sensor", "width and height in 1..4096")
    positive("sensor.fy_px", sensor.fy_px)
    if not 0 <= sensor.min_range_m < sensor.max_range_m:
        raise SceneError("sensor", "0 <= min_range_m < max_range_m")
    if len(scene.station.start_joints_rad) != 6:
        raise SceneError("station.start_joints_rad", "6 joint angles")


# --------------------------------------------------------------------------- (de)serialisation


def to_dict(scene: Scene) -> dict[str, Any]:
    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v  # floats are written exactly (shortest repr), so files round-trip

    out = {"format": FORMAT_NAME, "version": FORMAT_VERSION}
    out.update(conv(scene))
    return out


def to_json(scene: Scene, indent: int | None = None) -> str:
    return json.dumps(to_dict(scene), indent=indent, allow_nan=False)


def save_scene(scene: Scene, path: str | Path) -> None:
    Path(path).write_text(to_json(scene, indent=1) + "\n")


_HINTS_CACHE: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS_CACHE:
        _HINTS_CACHE[cls] = typing.get_type_hints(cls, globalns=globals())
    return _HINTS_CACHE[cls]


def _parse(value: Any, tp: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            if type(None) in args:
                return None
            raise SceneError(path, "a value", "null")
        inner = [a for a in args if a is not type(None)]
        return _parse(value, inner[0], path)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _parse_dataclass(value, tp, path)
    if origin is list:
        if not isinstance(value, list):
            raise SceneError(path, "a list", type(value).__name__)
        return [_parse(v, args[0], f"{path}[{i}]") for i, v in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise SceneError(path, f"a list of {len(args)} numbers", repr(value)[:80])
        return tuple(_parse(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SceneError(path, "a number", repr(value)[:80])
        _finite(path, float(value))
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(path, "an integer", repr(value)[:80])
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise SceneError(path, "true or false", repr(value)[:80])
        return value
    if tp is str:
        if not isinstance(value, str):
            raise SceneError(path, "a string", repr(value)[:80])
        return value
    raise SceneError(path, f"a supported type (internal: {tp!r})")


def _parse_dataclass(value: Any, cls: type, path: str) -> Any:
    if not isinstance(value, dict):
        raise SceneError(path or "<root>", "an object", type(value).__name__)
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(value) - set(fields) - ({"format", "version"} if cls is Scene else set())
    if unknown:
        raise SceneError(f"{path}.{sorted(unknown)[0]}".lstrip("."), f"one of the fields {sorted(fields)}",
                         "an unknown field")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}".lstrip(".")
        if name in value:
            kwargs[name] = _parse(value[name], hints[name], sub)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise SceneError(sub, "a required field", "nothing")
    try:
        return cls(**kwargs)
    except SceneError:
        raise
    except (TypeError, ValueError) as exc:
        raise SceneError(path or "<root>", f"a valid {cls.__name__}", str(exc)) from None


def from_dict(d: Any) -> Scene:
    if not isinstance(d, dict):
        raise SceneError("<root>", "a JSON object", type(d).__name__)
    if d.get("format", FORMAT_NAME) != FORMAT_NAME:
        raise SceneError("format", repr(FORMAT_NAME), repr(d.get("format")))
    if d.get("version", FORMAT_VERSION) != FORMAT_VERSION:
        raise SceneError("version", str(FORMAT_VERSION), repr(d.get("version")))
    return _parse_dataclass(d, Scene, "")


def from_json(text: str) -> Scene:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError("<root>", "valid JSON", str(exc)) from None
    return from_dict(d)


def load_scene(path: str | Path) -> Scene:
    """Read any scene file in the format of docs/SCENES.md (JSON)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"scene file {str(p)!r} does not exist")
    return from_json(p.read_text())
