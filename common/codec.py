"""Generic msgpack encoding and validating decoding of the typed messages in ``messages``.

Every message is a dataclass subclassing :class:`Message`. The codec walks its type
hints, so adding a schema means writing a dataclass and nothing else.

Wire format (msgpack map)::

    {"_schema": "<SCHEMA name>", "_v": <VERSION int>, "<field>": <value>, ...}

* ``float``/``int``/``str``/``bool``/``bytes``: msgpack natives (floats are float64).
* ``numpy.ndarray``: ``{"dtype": "<u2", "shape": [480, 640], "data": <raw bytes>}``,
  little-endian, C order. Colour images may instead carry ``"enc": "jpeg"`` and depth
  ``"enc": "png"`` (lossless 16-bit) when the sender asks for compression.
* nested messages: their own map (with ``_schema``); ``list[...]``, ``dict[str, ...]``,
  ``X | None`` and ``enum.Enum`` (by value) are supported.

Decoding checks every field: presence, type, array dtype, shape, element count and
finite values, and raises :class:`MessageError` naming the field path and what was
expected. No other exception escapes :func:`decode`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""Largest payload :func:`decode` accepts (a 640x480 RGB-D frame is about 1.5 MB raw)."""

MAX_ARRAY_ELEMENTS = 16 * 1024 * 1024
MAX_LIST_LENGTH = 1_000_000
MAX_STRING_LENGTH = 1_000_000


class MessageError(ValueError):
    """Raised for any payload that does not decode to the expected schema.

    ``field`` is a dotted path (``"depth.shape"``, ``"apples[3].radius_m"``) and
    ``expected`` says what was wanted there.
    """

    def __init__(self, field: str, expected: str, got: str = "") -> None:
        self.field = field
        self.expected = expected
        self.got = got
        msg = f"field {field!r}: expected {expected}"
        if got:
            msg += f", got {got}"
        super().__init__(msg)


@dataclass(frozen=True)
class ArraySpec:
    """Constraints for an ``np.ndarray`` field: allowed dtypes and shape (``None`` = any size)."""

    dtypes: tuple[str, ...]
    shape: tuple[int | None, ...] | None = None
    finite: bool = True
    max_elements: int = MAX_ARRAY_ELEMENTS

    def describe(self) -> str:
        shape = "any shape" if self.shape is None else "shape (" + ", ".join(
            "N" if s is None else str(s) for s in self.shape) + ")"
        return f"ndarray of dtype {'|'.join(self.dtypes)} with {shape}"


def array_field(dtypes: str | tuple[str, ...], shape: tuple[int | None, ...] | None = None, *,
                finite: bool = True, default: Any = dataclasses.MISSING) -> Any:
    """Declare an ndarray field with its dtype and shape constraints."""
    if isinstance(dtypes, str):
        dtypes = (dtypes,)
    spec = ArraySpec(tuple(np.dtype(d).str for d in dtypes), shape, finite)
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata={"array": spec})
    if default is None:
        return dataclasses.field(default=None, metadata={"array": spec})
    return dataclasses.field(default_factory=lambda: np.array(default), metadata={"array": spec})


def _arrays_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, Message) and isinstance(b, Message):
        return a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_arrays_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_arrays_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


class Message:
    """Base class of every schema. Subclasses are dataclasses with ``SCHEMA`` and ``VERSION``."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    # True for a stream in which only the newest sample matters (camera frames, joint states):
    # a publisher drops it when the link is congested rather than wait. Every other message is
    # an event (an FSM transition, an attempt record, a trajectory) and is never dropped: its
    # publisher waits for room (zenoh congestion control BLOCK). See transport.TypedPublisher.
    DROP_WHEN_CONGESTED: ClassVar[bool] = False
    # Which of zenoh's transmit queues the message waits in (one of TRAFFIC_CLASSES); a queue is
    # sent only when every more urgent one is empty. "control" overtakes everything (heartbeats,
    # stop), "bulk" waits for everything (camera frames). Most messages are "normal", and they
    # keep their order among themselves. See transport.priority_for.
    TRAFFIC: ClassVar[str] = "normal"

    def __eq__(self, other: object) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        return all(_arrays_equal(getattr(self, f.name), getattr(other, f.name))
                   for f in dataclasses.fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]

    def encode(self, *, compress_images: bool = False) -> bytes:
        return encode(self, compress_images=compress_images)

    @classmethod
    def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
        return decode(data, cls)


M = TypeVar("M", bound=Message)

SCHEMAS: dict[str, type[Message]] = {}


TRAFFIC_CLASSES = ("control", "normal", "bulk")  # most urgent first (Message.TRAFFIC)


@typing.dataclass_transform(eq_default=False)
def register(cls: type[M]) -> type[M]:
    """Class decorator: make ``cls`` a dataclass and register it by its ``SCHEMA`` name."""
    if not cls.SCHEMA:
        raise TypeError(f"{cls.__name__} needs a SCHEMA name")
    if cls.SCHEMA in SCHEMAS:
        raise TypeError(f"schema name {cls.SCHEMA!r} is used twice")
    if cls.TRAFFIC not in TRAFFIC_CLASSES:
        raise TypeError(f"{cls.__name__}.TRAFFIC: expected one of {TRAFFIC_CLASSES}, got {cls.TRAFFIC!r}")
    dc = dataclass(eq=False)(cls)
    SCHEMAS[cls.SCHEMA] = dc
    return dc


# --------------------------------------------------------------------------- encoding

def _encode_array(arr: np.ndarray, spec: ArraySpec | None, compress_images: bool) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    if (compress_images and spec is not None and arr.ndim in (2, 3) and arr.size > 0
            and max(arr.shape[:2]) <= _MAX_IMAGE_SIDE):
        import cv2

        if arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3:
            ok, buf = cv2.imencode(".jpg", arr[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            if ok:
                return {"dtype": arr.dtype.str, "shape": list(arr.shape), "enc": "jpeg", "data": buf.tobytes()}
        if arr.dtype == np.uint16 and arr.ndim == 2:
            ok, buf = cv2.imencode(".png", arr)
            if ok:
                return {"dtype": arr.dtype.str, "shape": list(arr.shape), "enc": "png", "data": buf.tobytes()}
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


_MAX_IMAGE_SIDE = 65500  # JPEG's limit; larger (or empty) images travel raw


def _image_header_size(enc: str, data: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG IHDR or a JPEG SOFn header, or None if not found.

    Read before decoding, so a small payload cannot make OpenCV allocate a huge image.
    """
    if enc == "png":
        if len(data) >= 24 and data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
        return None
    i = 2 if data[:2] == b"\xff\xd8" else len(data)
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if 0xD0 <= marker <= 0xD9 or marker == 0x01:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        if length < 2:
            return None
        i += 2 + length
    return None


def _to_wire(value: Any, spec: ArraySpec | None, compress_images: bool) -> Any:
    if isinstance(value, Message):
        return _message_to_wire(value, compress_images)
    if isinstance(value, np.ndarray):
        return _encode_array(value, spec, compress_images)
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (list, tuple)):
        return [_to_wire(v, spec, compress_images) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v, spec, compress_images) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _message_to_wire(msg: Message, compress_images: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"_schema": msg.SCHEMA, "_v": msg.VERSION}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        out[f.name] = _to_wire(getattr(msg, f.name), f.metadata.get("array"), compress_images)
    return out


def encode(msg: Message, *, compress_images: bool = False) -> bytes:
    """Encode a message to msgpack bytes (optionally JPEG colour / PNG depth)."""
    if not isinstance(msg, Message):
        raise TypeError(f"encode() takes a Message, got {type(msg).__name__}")
    try:
        return msgpack.packb(_message_to_wire(msg, compress_images), use_bin_type=True)
    except OverflowError:
        raise ValueError(f"{msg.SCHEMA}: an int field is outside msgpack's range -2**63 .. 2**64-1") from None


# --------------------------------------------------------------------------- decoding

def _type_name(v: Any) -> str:
    return type(v).__name__


def _decode_array(raw: Any, spec: ArraySpec, path: str) -> np.ndarray:
    if not isinstance(raw, dict):
        raise MessageError(path, spec.describe(), _type_name(raw))
    for key in ("dtype", "shape", "data"):
        if key not in raw:
            raise MessageError(f"{path}.{key}", f"key {key!r} of an encoded array")
    dtype_s, shape, data = raw["dtype"], raw["shape"], raw["data"]
    if not isinstance(dtype_s, str) or dtype_s not in spec.dtypes:
        raise MessageError(f"{path}.dtype", f"one of {list(spec.dtypes)}", repr(dtype_s)[:40])
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                              for s in shape):
        raise MessageError(f"{path}.shape", "a list of non-negative ints", repr(shape)[:60])
    if spec.shape is not None and (len(shape) != len(spec.shape) or any(
            w is not None and w != s for w, s in zip(spec.shape, shape, strict=True))):
        raise MessageError(f"{path}.shape", spec.describe(), str(tuple(shape)))
    n = math.prod(shape)
    if n > spec.max_elements:
        raise MessageError(f"{path}.shape", f"at most {spec.max_elements} elements", str(n))
    if not isinstance(data, bytes):
        raise MessageError(f"{path}.data", "bytes", _type_name(data))
    dtype = np.dtype(dtype_s)
    enc = raw.get("enc")
    if enc is None:
        if len(data) != n * dtype.itemsize:
            raise MessageError(f"{path}.data", f"{n * dtype.itemsize} bytes for shape {tuple(shape)}",
                               f"{len(data)} bytes")
        arr = np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    elif enc in ("jpeg", "png"):
        import cv2

        header = _image_header_size(enc, data)
        if header is None or list(header) != list(shape[:2]):
            raise MessageError(f"{path}.data", f"a {enc} image of size {tuple(shape[:2])}",
                               "no readable header" if header is None else f"header says {header}")
        buf = np.frombuffer(data, dtype=np.uint8)
        try:
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        except cv2.error:
            img = None
        if img is None:
            raise MessageError(f"{path}.data", f"a valid {enc} image", "undecodable bytes")
        if enc == "jpeg" and img.ndim == 3:
            img = np.ascontiguousarray(img[:, :, ::-1])
        if img.dtype != dtype or list(img.shape) != shape:
            raise MessageError(f"{path}.data", f"{enc} image of {dtype_s} {tuple(shape)}",
                               f"{img.dtype.str} {img.shape}")
        arr = img
    else:
        raise MessageError(f"{path}.enc", "absent, 'jpeg' or 'png'", repr(enc)[:40])
    if spec.finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise MessageError(path, "finite values only", "NaN or inf")
    return arr


def _from_wire(raw: Any, tp: Any, path: str, spec: ArraySpec | None) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if raw is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"unsupported union at {path}: {tp}")
        return _from_wire(raw, inner[0], path, spec)
    if tp is np.ndarray:
        if spec is None:
            raise TypeError(f"ndarray field {path} needs array_field()")
        return _decode_array(raw, spec, path)
    if origin is list:
        if not isinstance(raw, list):
            raise MessageError(path, "a list", _type_name(raw))
        if len(raw) > MAX_LIST_LENGTH:
            raise MessageError(path, f"at most {MAX_LIST_LENGTH} items", str(len(raw)))
        return [_from_wire(v, args[0], f"{path}[{i}]", spec) for i, v in enumerate(raw)]
    if origin is tuple:
        if not isinstance(raw, list):
            raise MessageError(path, f"a list of {len(args)} items", _type_name(raw))
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_wire(v, args[0], f"{path}[{i}]", spec) for i, v in enumerate(raw))
        if len(raw) != len(args):
            raise MessageError(path, f"exactly {len(args)} items", str(len(raw)))
        return tuple(_from_wire(v, a, f"{path}[{i}]", spec) for i, (v, a) in enumerate(zip(raw, args,
                                                                                          strict=True)))
    if origin is dict:
        if not isinstance(raw, dict):
            raise MessageError(path, "a map", _type_name(raw))
        out = {}
        for k, v in raw.items():
            if not isinstance(k, str):
                raise MessageError(path, "string keys", _type_name(k))
            out[k] = _from_wire(v, args[1], f"{path}[{k!r}]", spec)
        return out
    if isinstance(tp, type) and issubclass(tp, Message):
        return _message_from_wire(raw, tp, path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(raw)
        except (ValueError, TypeError):
            raise MessageError(path, f"one of {[e.value for e in tp]}", repr(raw)[:40]) from None
    if tp is bool:
        if not isinstance(raw, bool):
            raise MessageError(path, "a bool", _type_name(raw))
        return raw
    if tp is int:
        if not isinstance(raw, int) or isinstance(raw, bool):
            raise MessageError(path, "an int", _type_name(raw))
        return raw
    if tp is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise MessageError(path, "a float", _type_name(raw))
        value = float(raw)
        if not math.isfinite(value):
            raise MessageError(path, "a finite float", repr(value))
        return value
    if tp is str:
        if not isinstance(raw, str):
            raise MessageError(path, "a string", _type_name(raw))
        if len(raw) > MAX_STRING_LENGTH:
            raise MessageError(path, f"at most {MAX_STRING_LENGTH} characters", str(len(raw)))
        return raw
    if tp is bytes:
        if not isinstance(raw, bytes):
            raise MessageError(path, "bytes", _type_name(raw))
        return raw
    raise TypeError(f"unsupported field type at {path}: {tp!r}")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _message_from_wire(raw: Any, cls: type[M], path: str) -> M:
    where = path or cls.SCHEMA
    if not isinstance(raw, dict):
        raise MessageError(where, f"a map encoding {cls.SCHEMA}", _type_name(raw))
    schema = raw.get("_schema")
    if schema != cls.SCHEMA:
        raise MessageError(f"{path}._schema" if path else "_schema", repr(cls.SCHEMA), repr(schema)[:60])
    version = raw.get("_v")
    if not isinstance(version, int) or isinstance(version, bool) or version != cls.VERSION:
        raise MessageError(f"{path}._v" if path else "_v", f"version {cls.VERSION} of {cls.SCHEMA}",
                           repr(version)[:40])
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        fpath = f"{path}.{f.name}" if path else f.name
        if f.name not in raw:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise MessageError(fpath, "a value (the field is required)", "nothing")
        kwargs[f.name] = _from_wire(raw[f.name], hints[f.name], fpath, f.metadata.get("array"))
    try:
        msg = cls(**kwargs)
    except MessageError:
        raise
    except (TypeError, ValueError) as exc:  # a schema's own __post_init__ check
        raise MessageError(where, "a consistent message", str(exc)) from None
    return msg


def decode(data: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Decode ``data`` as message type ``expected``; raises only :class:`MessageError`."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError("<payload>", "bytes", _type_name(data))
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError("<payload>", f"at most {MAX_MESSAGE_BYTES} bytes", str(len(data)))
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False,
                              max_bin_len=MAX_MESSAGE_BYTES, max_str_len=MAX_STRING_LENGTH,
                              max_array_len=MAX_LIST_LENGTH, max_map_len=MAX_LIST_LENGTH)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError,
            UnicodeDecodeError, OverflowError) as exc:
        raise MessageError("<payload>", f"one msgpack map encoding {expected.SCHEMA}",
                           f"undecodable msgpack ({type(exc).__name__})") from None
    return _message_from_wire(raw, expected, "")


def peek_schema(data: bytes | bytearray | memoryview) -> str:
    """The ``_schema`` name of a payload, for routing and error replies."""
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError,
            UnicodeDecodeError, OverflowError):
        raise MessageError("<payload>", "a msgpack map", "undecodable msgpack") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("_schema"), str):
        raise MessageError("_schema", "a schema name string", _type_name(raw))
    return raw["_schema"]
