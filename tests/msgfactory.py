"""Build a random instance of any registered schema from its type hints.

One generic builder walks a schema's dataclass fields and type hints, drawing values from
a :class:`Drawer`. Two drawers share it:

* :func:`message_strategy` (hypothesis), for the property tests;
* :func:`seeded_message` (``numpy.random.Generator``), so two processes regenerate the very
  same message from the same seed (tests/test_two_process.py).

Schemas whose ``__post_init__`` checks invariants get targeted values through
``FIELD_RULES`` (keyed by ``(SCHEMA, field)``) and ``FIRST`` (fields drawn before the others
because later rules read them). A schema the builder cannot satisfy raises
:class:`CannotGenerateError`, so its test fails instead of being skipped.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
import zlib
from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pomona.common import messages as msgs
from pomona.common.codec import SCHEMAS, Message

T = TypeVar("T")
INT_MIN, INT_MAX = -(2**63), 2**64 - 1  # what msgpack carries


class CannotGenerateError(TypeError):
    pass


class Drawer(Protocol):
    def integer(self, lo: int, hi: int) -> int: ...
    def real(self, lo: float | None = None, hi: float | None = None) -> float: ...
    def boolean(self) -> bool: ...
    def text(self, max_len: int = 8) -> str: ...
    def binary(self, max_len: int = 16) -> bytes: ...
    def choice(self, options: Sequence[T]) -> T: ...
    def array(self, dtype: np.dtype, shape: tuple[int, ...], lo: float | None = None,
              hi: float | None = None) -> np.ndarray: ...


class HypothesisDrawer:
    def __init__(self, draw: Callable[[st.SearchStrategy[Any]], Any]) -> None:
        self.draw = draw

    def integer(self, lo: int, hi: int) -> int:
        return self.draw(st.integers(lo, hi))

    def real(self, lo: float | None = None, hi: float | None = None) -> float:
        return self.draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))

    def boolean(self) -> bool:
        return self.draw(st.booleans())

    def text(self, max_len: int = 8) -> str:
        return self.draw(st.text(max_size=max_len))

    def binary(self, max_len: int = 16) -> bytes:
        return self.draw(st.binary(max_size=max_len))

    def choice(self, options: Sequence[T]) -> T:
        return self.draw(st.sampled_from(list(options)))

    def array(self, dtype: np.dtype, shape: tuple[int, ...], lo: float | None = None,
              hi: float | None = None) -> np.ndarray:
        if dtype.kind == "f":
            elements = st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=dtype.itemsize * 8)
        elif lo is not None or hi is not None:
            info = np.iinfo(dtype)
            elements = st.integers(int(info.min if lo is None else lo), int(info.max if hi is None else hi))
        else:
            elements = None
        return self.draw(hnp.arrays(dtype, shape, elements=elements))


class RngDrawer:
    """The same draws from a seeded numpy generator (deterministic across processes)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def integer(self, lo: int, hi: int) -> int:
        lo, hi = max(lo, -(2**62)), min(hi, 2**62)
        return int(self.rng.integers(lo, hi, endpoint=True))

    def real(self, lo: float | None = None, hi: float | None = None) -> float:
        lo = -1e6 if lo is None else lo
        hi = 1e6 if hi is None else hi
        return float(self.rng.uniform(lo, hi))

    def boolean(self) -> bool:
        return bool(self.rng.integers(0, 2))

    def text(self, max_len: int = 8) -> str:
        alphabet = "abcXYZ019_ -éß€漢🍎"
        n = int(self.rng.integers(0, max_len + 1))
        return "".join(alphabet[int(i)] for i in self.rng.integers(0, len(alphabet), n))

    def binary(self, max_len: int = 16) -> bytes:
        return self.rng.bytes(int(self.rng.integers(0, max_len + 1)))

    def choice(self, options: Sequence[T]) -> T:
        return options[int(self.rng.integers(0, len(options)))]

    def array(self, dtype: np.dtype, shape: tuple[int, ...], lo: float | None = None,
              hi: float | None = None) -> np.ndarray:
        if dtype.kind == "f":
            return self.rng.uniform(-1e3 if lo is None else lo, 1e3 if hi is None else hi,
                                    shape).astype(dtype)
        info = np.iinfo(dtype)
        lo_i = int(info.min if lo is None else lo)
        hi_i = int(info.max if hi is None else hi)
        return self.rng.integers(lo_i, hi_i, shape, endpoint=True, dtype=dtype)


# --------------------------------------------------------------------------- targeted rules

Rule = Callable[[Drawer, dict[str, Any], "Builder"], Any]


def _unit_quaternion(d: Drawer, _kw: dict[str, Any], _b: Builder) -> np.ndarray:
    q = d.array(np.dtype("<f8"), (4,), -1.0, 1.0)
    n = float(np.linalg.norm(q))
    return np.array([0.0, 0.0, 0.0, 1.0]) if n < 1e-3 else q / n


def _positive(hi: float) -> Rule:
    return lambda d, _kw, _b: d.real(1e-3, hi)


def _choice(*options: Any) -> Rule:
    return lambda d, _kw, _b: d.choice(options)


def _image(channels: int | None, dtype: str) -> Rule:
    def rule(d: Drawer, kw: dict[str, Any], _b: Builder) -> np.ndarray:
        intr = kw["intrinsics"]
        shape = (intr.height, intr.width) + ((channels,) if channels else ())
        return d.array(np.dtype(dtype), shape)
    return rule


def _rows(dtype: str, count: Callable[[dict[str, Any]], int], cols: Callable[[dict[str, Any]], tuple[int, ...]]
          = lambda kw: (), lo: float | None = None, hi: float | None = None) -> Rule:
    return lambda d, kw, _b: d.array(np.dtype(dtype), (count(kw), *cols(kw)), lo, hi)


def _times(d: Drawer, kw: dict[str, Any], _b: Builder) -> np.ndarray:
    n = d.integer(2, 5)
    steps = [d.real(1e-3, 10.0) for _ in range(n - 1)]
    return np.concatenate([[0.0], np.cumsum(steps)])


def _n_times(kw: dict[str, Any]) -> int:
    return kw["times_s"].shape[0]


def _n_joints(kw: dict[str, Any]) -> tuple[int, ...]:
    return (len(kw["joint_names"]),)


def _needed_if(kind: str, tp_rule: Callable[[Drawer, Builder], Any]) -> Rule:
    def rule(d: Drawer, kw: dict[str, Any], b: Builder) -> Any:
        if kw["target_kind"] == kind or d.boolean():
            return tp_rule(d, b)
        return None
    return rule


FIRST: dict[str, tuple[str, ...]] = {
    "RgbdFrame": ("intrinsics",),
    "JointState": ("names",),
    "JointTrajectory": ("joint_names", "times_s"),
    "LabeledPointCloud": ("xyz_m",),
    "PlanRequest": ("target_kind",),
}

FIELD_RULES: dict[tuple[str, str], Rule] = {
    ("Pose", "quaternion_xyzw"): _unit_quaternion,
    ("CameraIntrinsics", "width"): lambda d, _kw, _b: d.integer(1, 6),
    ("CameraIntrinsics", "height"): lambda d, _kw, _b: d.integer(1, 6),
    ("CameraIntrinsics", "fx"): _positive(1e4),
    ("CameraIntrinsics", "fy"): _positive(1e4),
    ("RgbdFrame", "intrinsics"): lambda d, _kw, b: b.message(msgs.CameraIntrinsics, d),
    ("RgbdFrame", "color"): _image(3, "|u1"),
    ("RgbdFrame", "depth"): _image(None, "<u2"),
    ("RgbdFrame", "depth_scale_m"): _positive(1.0),
    ("JointState", "position_rad"): _rows("<f8", lambda kw: len(kw["names"])),
    ("JointState", "velocity_rad_s"): _rows("<f8", lambda kw: len(kw["names"])),
    ("JointState", "effort"): _rows("<f8", lambda kw: len(kw["names"])),
    ("JointTrajectory", "times_s"): _times,
    ("JointTrajectory", "positions_rad"): _rows("<f8", _n_times, _n_joints),
    ("JointTrajectory", "velocities_rad_s"): _rows("<f8", _n_times, _n_joints),
    ("JointTrajectory", "accelerations_rad_s2"): _rows("<f8", _n_times, _n_joints),
    ("GripperCommand", "action"): _choice("open", "close"),
    ("LabeledPointCloud", "class_id"): _rows("|u1", lambda kw: kw["xyz_m"].shape[0], lo=0, hi=max(msgs.PixelClass)),
    ("LabeledPointCloud", "instance_id"): _rows("<i4", lambda kw: kw["xyz_m"].shape[0]),
    ("PlanRequest", "target_kind"): _choice("apple", "pose", "joints", "box"),
    ("PlanRequest", "apple_id"): _needed_if("apple", lambda d, b: d.integer(-(2**31), 2**31)),
    ("PlanRequest", "pose_world"): _needed_if("pose", lambda d, b: b.message(msgs.Pose, d)),
    ("PlanRequest", "joints_rad"): _needed_if("joints", lambda d, b: d.array(np.dtype("<f8"), (6,))),
    ("PlanRequest", "speed_scale"): lambda d, _kw, _b: d.real(1e-3, 1.0),
    ("PlanRequest", "timeout_s"): _positive(10.0),
    ("OrchestratorCommand", "command"): _choice("start", "pause", "resume", "stop"),
}


# --------------------------------------------------------------------------- the generic builder

class Builder:
    def __init__(self, max_dim: int = 3, max_items: int = 3, max_depth: int = 3) -> None:
        self.max_dim = max_dim
        self.max_items = max_items
        self.max_depth = max_depth
        self._depth = 0

    def message(self, cls: type[Message], d: Drawer) -> Message:
        self._depth += 1
        try:
            hints = typing.get_type_hints(cls)
            fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
            first = [n for n in FIRST.get(cls.SCHEMA, ()) if n in fields]
            order = first + [n for n in fields if n not in first]
            kw: dict[str, Any] = {}
            for name in order:
                f = fields[name]
                rule = FIELD_RULES.get((cls.SCHEMA, name))
                if rule is not None:
                    kw[name] = rule(d, kw, self)
                    continue
                has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
                if has_default and d.boolean():
                    continue  # exercise the default (and the "field absent on the wire" path)
                kw[name] = self.value(hints[name], f.metadata.get("array"), d, f"{cls.SCHEMA}.{name}")
            try:
                return cls(**kw)
            except (TypeError, ValueError) as exc:
                raise CannotGenerateError(f"{cls.SCHEMA}: generated fields break its invariants ({exc}); "
                                     "add a rule to tests/msgfactory.py FIELD_RULES") from exc
        finally:
            self._depth -= 1

    def value(self, tp: Any, spec: Any, d: Drawer, where: str) -> Any:
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            inner = [a for a in args if a is not type(None)]
            if len(inner) != 1:
                raise CannotGenerateError(f"{where}: unsupported union {tp}")
            if type(None) in args and d.boolean():
                return None
            return self.value(inner[0], spec, d, where)
        if tp is np.ndarray:
            if spec is None:
                raise CannotGenerateError(f"{where}: ndarray without array_field()")
            dims = spec.shape if spec.shape is not None else (None,) * d.integer(0, 3)
            shape = tuple(d.integer(0, self.max_dim) if s is None else s for s in dims)
            return d.array(np.dtype(d.choice(spec.dtypes)), shape)
        if origin is list:
            n = d.integer(0, self.max_items if self._depth < self.max_depth else 0)
            return [self.value(args[0], spec, d, f"{where}[]") for _ in range(n)]
        if origin is tuple:
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(self.value(args[0], spec, d, f"{where}[]") for _ in range(d.integer(0, 3)))
            return tuple(self.value(a, spec, d, f"{where}[]") for a in args)
        if origin is dict:
            n = d.integer(0, self.max_items)
            return {d.text(): self.value(args[1], spec, d, f"{where}{{}}") for _ in range(n)}
        if isinstance(tp, type) and issubclass(tp, Message):
            return self.message(tp, d)
        if isinstance(tp, type) and issubclass(tp, enum.Enum):
            return d.choice(list(tp))
        if tp is bool:
            return d.boolean()
        if tp is int:
            return d.integer(INT_MIN, INT_MAX)
        if tp is float:
            return d.real()
        if tp is str:
            return d.text()
        if tp is bytes:
            return d.binary()
        raise CannotGenerateError(f"{where}: no generator for type {tp!r}")


def message_strategy(cls: type[Message]) -> st.SearchStrategy[Message]:
    """A hypothesis strategy for ``cls`` (any registered schema)."""
    return st.composite(lambda draw: Builder().message(cls, HypothesisDrawer(draw)))()


def seeded_message(schema: str, seed: int) -> Message:
    """The same message in every process for the same ``(schema, seed)``."""
    rng = np.random.default_rng([zlib.crc32(schema.encode()), seed])
    return Builder().message(SCHEMAS[schema], RngDrawer(rng))


# --------------------------------------------------------------------------- comparisons

def is_jpeg_candidate(arr: Any) -> bool:
    """Arrays the codec sends as JPEG when ``compress_images=True``."""
    return (isinstance(arr, np.ndarray) and arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3
            and arr.size > 0)


def diff(a: Any, b: Any, path: str = "", jpeg_tol: float | None = None) -> list[str]:
    """Where ``a`` and ``b`` differ (empty = equal). With ``jpeg_tol``, colour images only need
    the same shape and dtype and a mean absolute error at most ``jpeg_tol``."""
    if isinstance(a, Message) or isinstance(b, Message):
        if type(a) is not type(b):
            return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
        out: list[str] = []
        for f in dataclasses.fields(a):  # type: ignore[arg-type]
            out += diff(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}", jpeg_tol)
        return out
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return [f"{path}: array vs {type(b).__name__}"]
        if a.dtype != b.dtype or a.shape != b.shape:
            return [f"{path}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"]
        if jpeg_tol is not None and is_jpeg_candidate(a):
            err = float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean()) if a.size else 0.0
            return [] if err <= jpeg_tol else [f"{path}: JPEG mean abs error {err:.2f} > {jpeg_tol}"]
        return [] if a.tobytes() == b.tobytes() else [f"{path}: array contents differ"]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b) or type(a) is not type(b):
            return [f"{path}: {type(a).__name__} of {len(a)} vs {type(b).__name__} of {len(b)}"]
        return [e for i, (x, y) in enumerate(zip(a, b, strict=True)) for e in diff(x, y, f"{path}[{i}]", jpeg_tol)]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys differ"]
        return [e for k in a for e in diff(a[k], b[k], f"{path}[{k!r}]", jpeg_tol)]
    if isinstance(a, float) and isinstance(b, float):
        same = (a == b and math.copysign(1, a) == math.copysign(1, b)) or (math.isnan(a) and math.isnan(b))
        return [] if same else [f"{path}: {a!r} vs {b!r}"]
    if type(a) is not type(b) or a != b:
        return [f"{path}: {a!r} vs {b!r}"]
    return []
