"""The codec's error contract: bad bytes raise only MessageError, naming the field."""

from __future__ import annotations

import contextlib
import math

import cv2
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from msgfactory import diff, message_strategy, seeded_message
from pomona.common import codec
from pomona.common import messages as m
from pomona.common.codec import SCHEMAS, MessageError, decode, encode, peek_schema

ALL = sorted(SCHEMAS)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def wire(msg: codec.Message) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(raw: object) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


def frame(h: int = 4, w: int = 5) -> m.RgbdFrame:
    rng = np.random.default_rng(0)
    return m.RgbdFrame(
        stamp_ns=1, seq=2, frame_id="camera_color_optical_frame",
        color=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth=rng.integers(0, 65536, (h, w), dtype=np.uint16),
        intrinsics=m.CameraIntrinsics(width=w, height=h, fx=600.0, fy=600.0, cx=w / 2, cy=h / 2),
        camera_pose_world=m.Pose(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.0, 1.0])))


def error_of(payload: bytes, cls: type[codec.Message]) -> MessageError:
    with pytest.raises(MessageError) as info:
        decode(payload, cls)
    return info.value


# --------------------------------------------------------------------------- fuzzing

@FUZZ
@given(st.binary(max_size=512), st.sampled_from(ALL))
def test_random_bytes_raise_only_message_error(data: bytes, schema: str) -> None:
    with contextlib.suppress(MessageError):
        decode(data, SCHEMAS[schema])


@FUZZ
@given(st.data())
def test_truncated_encodings_raise_only_message_error(data: st.DataObject) -> None:
    schema = data.draw(st.sampled_from(ALL))
    payload = encode(data.draw(message_strategy(SCHEMAS[schema])), compress_images=data.draw(st.booleans()))
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(MessageError):
        decode(payload[:cut], SCHEMAS[schema])


_leaf = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=6)
         | st.binary(max_size=12))
_msgpack_values = st.recursive(_leaf, lambda kids: st.lists(kids, max_size=4)
                               | st.dictionaries(st.text(max_size=6) | st.integers(-(2**63), 2**64 - 1), kids, max_size=4),
                               max_leaves=12)


def _paths(raw: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(raw, dict):
        for k, v in raw.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(raw, list):
        for i, v in enumerate(raw):
            out += _paths(v, (*prefix, i))
    return out


@FUZZ
@given(st.data())
def test_mutated_fields_raise_only_message_error(data: st.DataObject) -> None:
    """Replace any node of a valid wire map by any msgpack value: it decodes or raises MessageError."""
    schema = data.draw(st.sampled_from(ALL))
    raw = wire(data.draw(message_strategy(SCHEMAS[schema])))
    path = data.draw(st.sampled_from(_paths(raw)[1:] or [()]))
    if not path:
        return
    node = raw
    for p in path[:-1]:
        node = node[p]
    if data.draw(st.booleans()) and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = data.draw(_msgpack_values)
    try:
        decode(pack(raw), SCHEMAS[schema])
    except MessageError as exc:
        assert exc.field and exc.expected


# --------------------------------------------------------------------------- field-named errors

def test_wrong_dtype_names_the_field() -> None:
    raw = wire(frame())
    raw["depth"]["dtype"] = "<f4"
    err = error_of(pack(raw), m.RgbdFrame)
    assert err.field == "depth.dtype" and "<u2" in err.expected and "<f4" in err.got


def test_wrong_shape_names_the_field() -> None:
    raw = wire(frame())
    raw["color"]["shape"] = [4, 5, 4]
    raw["color"]["data"] = b"\0" * 80
    err = error_of(pack(raw), m.RgbdFrame)
    assert err.field == "color.shape" and "(N, N, 3)" in err.expected


def test_data_length_must_match_shape() -> None:
    raw = wire(frame())
    raw["depth"]["data"] = raw["depth"]["data"][:-2]
    assert error_of(pack(raw), m.RgbdFrame).field == "depth.data"


def test_inconsistent_message_is_refused_by_its_invariants() -> None:
    raw = wire(frame())
    raw["intrinsics"]["width"] = 6
    err = error_of(pack(raw), m.RgbdFrame)
    assert err.field == "RgbdFrame" and "intrinsics say" in err.got


def test_nan_in_array_and_float_is_refused() -> None:
    raw = wire(m.Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])))
    raw["position_m"]["data"] = np.array([0.0, math.nan, 0.0]).tobytes()
    err = error_of(pack(raw), m.Pose)
    assert err.field == "position_m" and "finite" in err.expected
    raw = wire(m.GripperState(stamp_ns=0, position=0.5, width_m=0.02))
    raw["width_m"] = math.inf
    assert error_of(pack(raw), m.GripperState).field == "width_m"


def test_nested_paths_are_named() -> None:
    msg = m.AppleList(stamp_ns=0, seq=0, apples=[
        m.AppleDetection(apple_id=i, centre_world_m=np.zeros(3), orientation_world_xyzw=np.array([0, 0, 0, 1.0]))
        for i in range(3)])
    raw = wire(msg)
    raw["apples"][1]["radius_m"] = "big"
    err = error_of(pack(raw), m.AppleList)
    assert err.field == "apples[1].radius_m" and err.expected == "a float"


def test_missing_required_field_and_defaults() -> None:
    raw = wire(m.JointState(stamp_ns=5, names=["a"], position_rad=np.zeros(1), velocity_rad_s=np.zeros(1),
                            effort=np.zeros(1)))
    del raw["stamp_ns"]
    err = error_of(pack(raw), m.JointState)
    assert err.field == "stamp_ns" and "required" in err.expected
    raw = wire(m.ErrorReply(code="busy", message="later", request_schema="X"))
    del raw["request_schema"]  # has a default: absent is fine
    assert decode(pack(raw), m.ErrorReply).request_schema == ""


def test_wrong_schema_and_version() -> None:
    payload = encode(m.StopRequest(reason="x"))
    err = error_of(payload, m.StopReply)
    assert err.field == "_schema" and "'StopReply'" in err.expected and "StopRequest" in err.got
    raw = wire(m.StopRequest(reason="x"))
    raw["_v"] = 2
    err = error_of(pack(raw), m.StopRequest)
    assert err.field == "_v" and "version 1" in err.expected
    raw["_v"] = True
    assert error_of(pack(raw), m.StopRequest).field == "_v"


def test_wrong_scalar_types() -> None:
    raw = wire(m.FsmState(stamp_ns=1, state="HOME"))
    raw["stamp_ns"] = True
    assert error_of(pack(raw), m.FsmState).field == "stamp_ns"
    raw = wire(m.ExecuteReply(request_id="r", status=m.ExecuteStatus.SUCCEEDED))
    raw["status"] = "exploded"
    err = error_of(pack(raw), m.ExecuteReply)
    assert err.field == "status" and "succeeded" in err.expected


def test_oversized_payload_and_arrays() -> None:
    err = error_of(b"\0" * (codec.MAX_MESSAGE_BYTES + 1), m.StopRequest)
    assert err.field == "<payload>" and str(codec.MAX_MESSAGE_BYTES) in err.expected
    raw = wire(frame())
    raw["depth"]["shape"] = [8192, 8192]
    err = error_of(pack(raw), m.RgbdFrame)
    assert err.field == "depth.shape" and "at most" in err.expected
    raw = wire(m.StopRequest(reason=""))
    raw["reason"] = "x" * (codec.MAX_STRING_LENGTH + 1)
    assert error_of(pack(raw), m.StopRequest).field in ("reason", "<payload>")


def test_not_bytes_and_not_a_map() -> None:
    assert error_of("text", m.StopRequest).field == "<payload>"  # type: ignore[arg-type]
    assert error_of(pack([1, 2]), m.StopRequest).field == "StopRequest"
    assert error_of(b"\xc1", m.StopRequest).field == "<payload>"
    with pytest.raises(MessageError):
        peek_schema(pack([1]))
    with pytest.raises(TypeError):
        encode({"_schema": "StopRequest"})  # type: ignore[arg-type]


def test_encode_refuses_ints_msgpack_cannot_carry() -> None:
    with pytest.raises(ValueError, match="FsmState"):
        encode(m.FsmState(stamp_ns=2**64, state="HOME"))


def test_peek_schema() -> None:
    assert peek_schema(encode(m.StopRequest())) == "StopRequest"


# --------------------------------------------------------------------------- images

def _smooth_colour(h: int = 480, w: int = 640) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([127 + 120 * np.sin(x / 37.0), 127 + 120 * np.cos(y / 23.0),
                    127 + 100 * np.sin((x + y) / 51.0)], axis=-1)
    return img.astype(np.uint8)


def test_full_frame_compression_png_exact_jpeg_close() -> None:
    f = frame(480, 640)
    f.color = _smooth_colour()
    y, x = np.mgrid[0:480, 0:640]
    f.depth = (400 + x + 3 * y).astype(np.uint16)
    raw, packed = encode(f), encode(f, compress_images=True)
    assert len(packed) < len(raw) / 4
    back = decode(packed, m.RgbdFrame)
    np.testing.assert_array_equal(back.depth, f.depth)  # PNG is lossless
    err = np.abs(back.color.astype(np.int16) - f.color.astype(np.int16))
    assert err.mean() < 2.0 and np.percentile(err, 99) <= 8, (err.mean(), np.percentile(err, 99))
    assert diff(f, back, jpeg_tol=2.0) == []
    assert decode(raw, m.RgbdFrame) == f


def test_random_depth_png_exact_and_empty_images_travel_raw() -> None:
    f = seeded_message("RgbdFrame", 3)
    assert decode(encode(f, compress_images=True), m.RgbdFrame).depth.tobytes() == f.depth.tobytes()
    li = m.LabelImage(stamp_ns=0, seq=0, class_id=np.zeros((0, 4), np.uint8), instance_id=np.zeros((0, 4), np.uint16))
    assert decode(encode(li, compress_images=True), m.LabelImage) == li


def test_image_header_must_match_declared_shape() -> None:
    """A small PNG or JPEG cannot claim a different (huge) size than its declared shape."""
    big = np.zeros((2000, 2000), np.uint16)
    ok, buf = cv2.imencode(".png", big)
    assert ok
    raw = wire(frame())
    raw["depth"].update(enc="png", data=buf.tobytes())
    err = error_of(pack(raw), m.RgbdFrame)
    assert err.field == "depth.data" and "(2000, 2000)" in err.got
    raw["depth"]["data"] = b"\x89PNG\r\n\x1a\n garbage"
    assert error_of(pack(raw), m.RgbdFrame).field == "depth.data"
    raw = wire(frame())
    raw["color"].update(enc="jpeg", data=b"\xff\xd8\xff\xe0\x00\x10JFIF")
    assert error_of(pack(raw), m.RgbdFrame).field == "color.data"
    raw["color"]["enc"] = "webp"
    assert error_of(pack(raw), m.RgbdFrame).field == "color.enc"
