"""Camera drivers without zenoh services: the recorded folder, replay, and the real pyrealsense2 SDK.

The RealSense path is tested against the real SDK without a device: pyrealsense2 itself
records a software device (known frames and intrinsics) to a rosbag2 file, which is then
played back through both the ``replay`` and the ``realsense`` driver code paths.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from pomona.common.messages import CameraIntrinsics
from pomona.services.camera import fixtures, folder
from pomona.services.camera.drivers import FRAME_ID, CameraNotFound, EndOfStream, frame_age_s
from pomona.services.camera.drivers.realsense import RealsenseDriver, StreamRequest
from pomona.services.camera.drivers.replay import ReplayDriver


def _assert_same_frame(a, b, *, stamps: bool = True) -> None:
    assert np.array_equal(a.color, b.color)
    assert np.array_equal(a.depth, b.depth)
    assert a.intrinsics == b.intrinsics
    assert a.depth_scale_m == b.depth_scale_m
    assert a.camera_pose_world == b.camera_pose_world
    if stamps:
        assert a.stamp_ns == b.stamp_ns


# --------------------------------------------------------------------------- recorded folder


def test_folder_round_trip_is_lossless(tmp_path):
    written = fixtures.write_synthetic_folder(tmp_path, 3, seed=7)
    no_pose = fixtures.synthetic_frame(3, seed=7, with_pose=False)
    folder.write_frame(tmp_path, no_pose, 3)
    back = list(folder.read_folder(tmp_path))
    assert len(back) == 4
    for a, b in zip([*written, no_pose], back, strict=True):
        _assert_same_frame(a, b)
        assert (a.seq, a.frame_id, a.source) == (b.seq, b.frame_id, b.source)
    assert back[3].camera_pose_world is None
    meta = json.loads((tmp_path / "000001.json").read_text())
    assert meta["intrinsics"]["fx"] == fixtures.D435I_LIKE.fx
    assert meta["color"] == "000001_color.png"


def test_folder_errors_name_the_file_and_field(tmp_path):
    with pytest.raises(folder.RecordingError, match=r"no recording\.json"):
        folder.frame_paths(tmp_path)
    fixtures.write_synthetic_folder(tmp_path, 1)
    meta_path = tmp_path / "000000.json"
    meta = json.loads(meta_path.read_text())
    del meta["stamp_ns"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(folder.RecordingError, match=r"000000.json: field 'stamp_ns' is missing"):
        folder.read_frame(meta_path)
    meta["stamp_ns"] = 1
    meta["intrinsics"]["fx"] = -1.0
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(folder.RecordingError, match="focal lengths must be positive"):
        folder.read_frame(meta_path)


# --------------------------------------------------------------------------- replay of a folder


def test_replay_folder_restamps_numbers_and_ends(tmp_path):
    written = fixtures.write_synthetic_folder(tmp_path, 3)
    t0 = time.time_ns()
    with ReplayDriver(tmp_path) as drv:
        got = [drv.read(1.0) for _ in range(3)]
        with pytest.raises(EndOfStream, match="after 3 frames"):
            drv.read(1.0)
    for i, (a, b) in enumerate(zip(written, got, strict=True)):
        _assert_same_frame(a, b, stamps=False)
        assert b.seq == i and b.source == "replay" and b.frame_id == FRAME_ID
        assert b.stamp_ns > t0 and frame_age_s(b) < 5.0
    assert got[0].stamp_ns < got[1].stamp_ns < got[2].stamp_ns


def test_replay_folder_loops_and_keeps_recorded_stamps(tmp_path):
    written = fixtures.write_synthetic_folder(tmp_path, 2)
    with ReplayDriver(tmp_path, loop=True, restamp=False) as drv:
        got = [drv.read(1.0) for _ in range(5)]
    assert [f.seq for f in got] == [0, 1, 2, 3, 4]
    assert [f.stamp_ns for f in got] == [written[i % 2].stamp_ns for i in range(5)]


def test_replay_capture_after_gives_a_later_frame(tmp_path):
    fixtures.write_synthetic_folder(tmp_path, 2)
    with ReplayDriver(tmp_path, loop=True) as drv:
        t = time.time_ns()
        assert drv.capture_after(t, timeout_s=1.0).stamp_ns > t


def test_replay_missing_path_says_what_it_expected(tmp_path):
    with pytest.raises(CameraNotFound, match=r"does not exist; expected a folder written by `pomona record`"):
        ReplayDriver(tmp_path / "nothing").start()
    with pytest.raises(folder.RecordingError, match="not a recorded folder"):
        ReplayDriver(tmp_path).start()


# --------------------------------------------------------------------------- the real RealSense SDK


@pytest.fixture(scope="module")
def sdk_recording(tmp_path_factory):
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and libusb-1.0-0) needed")
    path = tmp_path_factory.mktemp("rs") / "software_device.db3"
    return fixtures.write_sdk_recording(path, count=4, seed=3)


def _read_to_end(drv):
    """Every frame up to EndOfStream, less the black warm-up frames the fixture records first
    (the SDK may drop the first frame of a stream, see fixtures.write_sdk_recording)."""
    got = []
    with pytest.raises(EndOfStream):
        while True:
            got.append(drv.read(2.0))
    assert [f.seq for f in got] == list(range(len(got)))
    warmups = [f for f in got if not f.color.any() and not f.depth.any()]
    assert len(warmups) <= fixtures.WARMUP_FRAMES
    return [f for f in got if f.color.any() or f.depth.any()]


def _recorded_index(frame, rec) -> int:
    matches = [k for k, c in enumerate(rec.colors) if np.array_equal(frame.color, c)]
    assert len(matches) == 1, "every frame must be one of the recorded colour frames"
    return matches[0]


def _check_sdk_frames(frames_, rec, source, *, every: bool = True):
    """Each frame is a recorded colour frame with its own depth; ``every``: all of them, in order
    (else an increasing subsequence, as a live-like pipeline may skip frames)."""
    ks = [_recorded_index(f, rec) for f in frames_]
    if every:
        assert ks == list(range(len(rec.depths))), "every known frame must come back, in order"
    else:
        assert ks and ks == sorted(set(ks)), "frames must come back in order, without repeats"
    for k, f in zip(ks, frames_, strict=True):
        assert f.source == source
        assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
        assert f.depth.shape == (480, 640) and f.depth.dtype == np.uint16
        intr = f.intrinsics
        want = rec.color_intrinsics
        assert (intr.width, intr.height) == (want.width, want.height)
        # the SDK stores intrinsics as float32
        np.testing.assert_allclose([intr.fx, intr.fy, intr.cx, intr.cy], [want.fx, want.fy, want.cx, want.cy],
                                   rtol=1e-6)
        assert intr.model == "brown_conrady"
        assert f.depth_scale_m == pytest.approx(rec.depth_units_m, rel=1e-6)
        assert np.array_equal(f.color, rec.colors[k]), "colour must come back bit-exact (rgb8)"
        # rs.align reprojects depth into the colour image (same intrinsics, identity extrinsics):
        # values must match the injected depth; rounding in the SDK leaves a few holes (0).
        valid = (f.depth > 0) & (rec.depths[k] > 0)
        assert valid.mean() > 0.9
        err = np.abs(f.depth[valid].astype(int) - rec.depths[k][valid].astype(int))
        assert np.quantile(err, 0.99) <= 3, "aligned depth differs from the injected depth"
        assert f.camera_pose_world is None


def test_sdk_recording_through_replay_driver(sdk_recording):
    with ReplayDriver(sdk_recording.path, restamp=False) as drv:
        got = _read_to_end(drv)
    _check_sdk_frames(got, sdk_recording, "replay")
    # restamp=False keeps the recording's own timestamps (ms -> ns)
    np.testing.assert_allclose([f.stamp_ns for f in got], [t * 1e6 for t in sdk_recording.timestamps_ms],
                               rtol=0, atol=1e3)


def test_sdk_recording_through_realsense_driver(sdk_recording):
    drv = RealsenseDriver(request=StreamRequest(640, 480, 30), device_file=str(sdk_recording.path))
    t0 = time.time_ns()
    with drv:
        assert drv._rs.device_serial == sdk_recording.serial
        got = _read_to_end(drv)
    # the live code path: its pipeline may skip a pair, but never pairs colour k with depth k+1
    _check_sdk_frames(got, sdk_recording, "realsense", every=False)
    # a recorded hardware-clock stamp is not host time: frames are stamped on arrival
    assert all(f.stamp_ns > t0 for f in got)


def test_sdk_replay_gives_every_frame_to_a_slow_reader(tmp_path):
    pytest.importorskip("pyrealsense2")
    rec = fixtures.write_sdk_recording(tmp_path / "long.db3", count=12, seed=5)
    got = []
    with ReplayDriver(rec.path) as drv:
        with pytest.raises(EndOfStream):
            while True:
                got.append(drv.read(2.0))
                time.sleep(0.05)  # slower than the SDK reads the file
        unpaired = drv._rs.unpaired_frames
    assert unpaired == 0
    assert len(got) == fixtures.WARMUP_FRAMES + 12, "the warm-up frames come back too"
    _check_sdk_frames(got[fixtures.WARMUP_FRAMES:], rec, "replay")


def test_sdk_replay_pairs_by_timestamp_and_skips_a_colour_frame_without_depth(tmp_path):
    pytest.importorskip("pyrealsense2")
    rec = fixtures.write_sdk_recording(tmp_path / "gap.db3", count=4, seed=9, colour_only=(1,))
    with ReplayDriver(rec.path) as drv:
        got = []
        with pytest.raises(EndOfStream):
            while True:
                got.append(drv.read(2.0))
        unpaired = drv._rs.unpaired_frames
    assert unpaired == 1, "colour 1 has no depth frame"
    got = got[fixtures.WARMUP_FRAMES:]
    assert [_recorded_index(f, rec) for f in got] == [0, 2, 3]
    _check_sdk_frames(got, rec, "replay", every=False)  # each with its own depth, not depth 2 with colour 1


def test_sdk_replay_loops(tmp_path):
    pytest.importorskip("pyrealsense2")
    rec = fixtures.write_sdk_recording(tmp_path / "loop.db3", count=2, seed=4)
    with ReplayDriver(rec.path, loop=True) as drv:
        ks = [_recorded_index(f, rec) for f in (drv.read(2.0) for _ in range(12)) if f.color.any()]
    assert ks[:4] == [0, 1, 0, 1], "the recording starts again after its last frame"


def test_sdk_align_to_colour_with_different_depth_intrinsics(tmp_path):
    pytest.importorskip("pyrealsense2")
    depth_intr = CameraIntrinsics(width=640, height=480, fx=420.0, fy=420.0, cx=318.0, cy=242.0)
    rec = fixtures.write_sdk_recording(tmp_path / "wide_depth.db3", count=2, depth_intrinsics=depth_intr,
                                       constant_depth_mm=1200)
    with ReplayDriver(rec.path) as drv:
        frames_ = _read_to_end(drv)
    assert len(frames_) == 2
    for k, f in enumerate(frames_):
        # a fronto-parallel plane keeps its depth when reprojected from a wider depth camera
        # sharing the colour camera's optical centre; the wider depth FOV covers the colour image
        values = np.unique(f.depth)
        assert set(values.tolist()) <= {0, 1200 + k}
        assert (f.depth == 1200 + k).mean() > 0.9
        np.testing.assert_allclose(f.intrinsics.fx, fixtures.D435I_LIKE.fx, rtol=1e-6)


def test_realsense_missing_device_says_what_it_looked_for():
    pytest.importorskip("pyrealsense2")
    import pyrealsense2 as rs

    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense device is connected")
    with pytest.raises(CameraNotFound) as err:
        RealsenseDriver(serial="0123456789", request=StreamRequest(640, 480, 30)).start()
    msg = str(err.value)
    assert "serial 0123456789" in msg and "640x480 @ 30 fps" in msg and "connected RealSense devices: none" in msg


def test_realsense_unavailable_stream_mode_is_a_clear_error(sdk_recording):
    drv = RealsenseDriver(request=StreamRequest(1280, 720, 30), device_file=str(sdk_recording.path))
    with pytest.raises(CameraNotFound, match=r"cannot start recording .* with 1280x720 @ 30 fps colour rgb8"):
        drv.start()
