"""The camera service as its own process: publishing, fresh captures, errors, record -> replay, sim driver.

Every test uses its own robot_id, so parallel tests never hear each other.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pomona.common.codec import encode
from pomona.common.keys import KeySpace
from pomona.common.messages import CaptureRequest, RgbdFrame, SimRenderReply, SimRequest
from pomona.common.transport import (
    LivenessWatcher,
    QueryTimeout,
    RemoteError,
    ServiceError,
    open_session,
    query,
    serve,
)
from pomona.services.camera import fixtures, folder
from pomona.services.camera.drivers import CameraError, FrameTimeout
from pomona.services.camera.drivers.sim import SimDriver

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
_ids = itertools.count()


def _robot_id() -> str:
    return f"tcam{os.getpid()}n{next(_ids)}"


@pytest.fixture(scope="module")
def session():
    s = open_session()
    yield s
    s.close()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("recorded")
    return out, fixtures.write_synthetic_folder(out, 4, seed=11)


class CameraProcess:
    def __init__(self, session, *args: str, robot_id: str | None = None) -> None:
        self.robot_id = robot_id or _robot_id()
        self.ks = KeySpace(self.robot_id)
        self._result: tuple[int, str] | None = None
        self.proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "camera", "--robot-id", self.robot_id,
                                      *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.watcher = LivenessWatcher(session, self.ks)
        try:
            self.watcher.wait_for(["camera"], 30.0)
        except QueryTimeout:
            self.stop()
            raise

    def stop(self) -> tuple[int, str]:
        if self._result is not None:
            return self._result
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        self.watcher.undeclare()
        self._result = (self.proc.returncode, out)
        return self._result


@pytest.fixture
def replay_camera(session, recorded):
    cam = CameraProcess(session, "--driver", "replay", "--path", str(recorded[0]), "--rate", "30")
    yield cam
    cam.stop()


# --------------------------------------------------------------------------- captures


def test_capture_returns_a_frame_taken_after_the_query(session, replay_camera, recorded):
    ks = replay_camera.ks
    for _ in range(3):
        sent = time.time_ns()
        frame = query(session, ks.camera_capture, CaptureRequest(timeout_s=2.0), RgbdFrame, 5.0)
        assert frame.stamp_ns > sent
        assert frame.source == "replay" and frame.frame_id == "camera_color_optical_frame"
        assert any(np.array_equal(frame.depth, w.depth) for w in recorded[1])
    # not_before_ns in the future: the answer waits for a frame after it
    not_before = time.time_ns() + 300_000_000
    frame = query(session, ks.camera_capture, CaptureRequest(not_before_ns=not_before), RgbdFrame, 5.0)
    assert frame.stamp_ns > not_before
    # compressed on request; PNG depth is lossless
    frame = query(session, ks.camera_capture, CaptureRequest(compress=True), RgbdFrame, 5.0)
    assert any(np.array_equal(frame.depth, w.depth) for w in recorded[1])


def test_a_capture_wakes_a_slow_stream_at_once(session, recorded):
    # a 0.2 Hz stream (the period is 5 s): every capture must still be answered within its 2 s timeout,
    # because a pending capture wakes the frame loop instead of waiting for the next published frame
    cam = CameraProcess(session, "--driver", "replay", "--path", str(recorded[0]), "--rate", "0.2")
    try:
        time.sleep(0.5)  # let the loop publish its first frame and go to sleep
        for _ in range(3):
            sent = time.time_ns()
            frame = query(session, cam.ks.camera_capture, CaptureRequest(timeout_s=2.0), RgbdFrame, 5.0)
            assert frame.stamp_ns > sent
    finally:
        rc, out = cam.stop()
    assert rc == 0, out


def test_bad_capture_queries_get_error_replies_and_the_service_keeps_serving(session, replay_camera):
    ks = replay_camera.ks
    with pytest.raises(RemoteError, match="bad_request") as err:
        query(session, ks.camera_capture, CaptureRequest(timeout_s=-1.0), RgbdFrame, 5.0)
    assert "timeout_s must be in (0, 60]" in str(err.value)
    with pytest.raises(RemoteError, match="bad_request: field '_schema': expected 'CaptureRequest'"):
        query(session, ks.camera_capture, SimRequest(action="render"), RgbdFrame, 5.0)
    replies = list(session.get(ks.camera_capture, payload=b"\xc1 not msgpack", timeout=5.0))
    assert len(replies) == 1 and b"bad_request" in replies[0].ok.payload.to_bytes()
    with pytest.raises(RemoteError, match="timeout: no frame captured after"):
        query(session, ks.camera_capture, CaptureRequest(not_before_ns=time.time_ns() + 10**10, timeout_s=0.3),
              RgbdFrame, 5.0)
    sent = time.time_ns()
    assert query(session, ks.camera_capture, CaptureRequest(), RgbdFrame, 5.0).stamp_ns > sent
    rc, out = replay_camera.stop()
    assert rc == 0, out
    assert "captures answered" in out


# --------------------------------------------------------------------------- a subscriber that knows only the docs

SUBSCRIBER = textwrap.dedent('''
    import json, struct, sys, threading
    import msgpack, zenoh

    key, want = sys.argv[1], int(sys.argv[2])
    out, done = [], threading.Event()

    def on_sample(sample):
        m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        if m.get("_schema") != "RgbdFrame" or len(out) >= want:
            return
        color, depth, intr = m["color"], m["depth"], m["intrinsics"]
        h, w, c = color["shape"]
        assert color["dtype"] == "|u1" and len(color["data"]) == h * w * c
        assert depth["dtype"] == "<u2" and depth["shape"] == [h, w] and len(depth["data"]) == 2 * h * w
        centre = struct.unpack_from("<H", depth["data"], 2 * ((h // 2) * w + w // 2))[0]
        pose = m["camera_pose_world"]
        out.append({"seq": m["seq"], "stamp_ns": m["stamp_ns"], "frame_id": m["frame_id"],
                    "source": m["source"], "shape": [h, w, c], "fx": intr["fx"], "cx": intr["cx"],
                    "depth_scale_m": m["depth_scale_m"], "depth_centre": centre,
                    "rgb_0_0": list(color["data"][:3]),
                    "position_m": None if pose is None else
                        list(struct.unpack("<3d", pose["position_m"]["data"]))})
        if len(out) >= want:
            done.set()

    conf = zenoh.Config()
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(key, on_sample)
        ok = done.wait(30)
        sub.undeclare()
    print(json.dumps(out))
    sys.exit(0 if ok else 1)
''')


def _camera_frame_key_from_docs(robot_id: str) -> str:
    keys_md = REPO / "docs" / "KEYS.md"
    if not keys_md.is_file():
        pytest.skip("docs/KEYS.md is not written yet")
    templates = set(re.findall(r"pomona/<robot_id>/[A-Za-z0-9_@/<>*-]+", keys_md.read_text()))
    frame_keys = sorted(k for k in templates if k.endswith("/camera/frame"))
    assert frame_keys, "docs/KEYS.md does not list the camera frame key"
    return frame_keys[0].replace("<robot_id>", robot_id)


def test_plain_zenoh_msgpack_subscriber_decodes_published_frames(session, replay_camera, recorded):
    key = _camera_frame_key_from_docs(replay_camera.robot_id)
    assert key == replay_camera.ks.camera_frame
    script = SUBSCRIBER
    assert "pomona" not in script
    res = subprocess.run([sys.executable, "-c", script, key, "3"], capture_output=True, text=True, timeout=60,
                         cwd="/")
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert len(got) == 3
    written = recorded[1]
    centre_values = {int(w.depth[240, 320]) for w in written}
    for g in got:
        assert g["frame_id"] == "camera_color_optical_frame" and g["source"] == "replay"
        assert g["shape"] == [480, 640, 3] and g["depth_scale_m"] == 0.001
        assert g["fx"] == fixtures.D435I_LIKE.fx and g["cx"] == fixtures.D435I_LIKE.cx
        assert g["depth_centre"] in centre_values
        match = [w for w in written if g["rgb_0_0"] == w.color[0, 0].tolist()]
        assert match and g["position_m"] == match[0].camera_pose_world.position_m.tolist()
    assert [g["seq"] for g in got] == sorted(g["seq"] for g in got)


# --------------------------------------------------------------------------- record -> replay


def test_record_then_replay_round_trip(session, replay_camera, recorded, tmp_path):
    out = tmp_path / "rec"
    res = subprocess.run([sys.executable, "-m", "pomona.cli", "record", "--out", str(out), "--count", "5",
                          "--robot-id", replay_camera.robot_id], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["written"] == 5
    back = list(folder.read_folder(out))
    assert len(back) == 5
    originals = recorded[1]
    for f in back:
        same = [w for w in originals if np.array_equal(w.depth, f.depth)]
        assert same, "a recorded frame matches none of the frames the camera replayed"
        assert np.array_equal(same[0].color, f.color) and same[0].intrinsics == f.intrinsics
        assert same[0].camera_pose_world == f.camera_pose_world
        assert f.source == "replay"
    assert [f.seq for f in back] == sorted(f.seq for f in back)
    # and the recording replays
    from pomona.services.camera.drivers.replay import ReplayDriver

    with ReplayDriver(out) as drv:
        again = [drv.read(1.0) for _ in range(5)]
    assert all(np.array_equal(a.depth, b.depth) for a, b in zip(back, again, strict=True))


# --------------------------------------------------------------------------- the sim driver's protocol


class FakeTwin:
    """Answers ks.sim_render with the twin's schemas (SimRequest -> SimRenderReply) from this test."""

    def __init__(self, session, ks: KeySpace, render_s: float = 0.05) -> None:
        self.renders = 0
        self.render_s = render_s
        self.lock = threading.Lock()
        self.q = serve(session, ks.sim_render, SimRequest, self._render, threaded=True)

    def _render(self, req: SimRequest):
        if req.action != "render":
            raise ServiceError(f"action must be 'render', got {req.action!r}")
        time.sleep(self.render_s)
        with self.lock:
            self.renders += 1
            n = self.renders
        frame = fixtures.synthetic_frame(1000 + n, seed=5, source="twin")
        return SimRenderReply(frame=frame, sim_time_s=0.01 * n)

    def close(self) -> None:
        self.q.undeclare()


def test_sim_driver_against_a_fake_twin(session):
    ks = KeySpace(_robot_id())
    twin = FakeTwin(session, ks)
    try:
        drv = SimDriver(session, ks)
        with drv:
            a = drv.read(5.0)
            t = time.time_ns()
            b = drv.capture_after(t, 5.0)
        assert (a.seq, b.seq) == (0, 1) and a.source == b.source == "sim"
        assert b.stamp_ns > t
        assert a.camera_pose_world is not None  # the twin's pose comes through
        assert np.array_equal(a.depth, fixtures.synthetic_frame(1001, seed=5).depth)
    finally:
        twin.close()


def test_sim_driver_without_a_twin_says_so(session):
    ks = KeySpace(_robot_id())
    with SimDriver(session, ks, render_timeout_s=0.3) as drv, pytest.raises(FrameTimeout, match="pomona sim"):
        drv.read(5.0)


def test_sim_driver_reports_twin_errors(session):
    ks = KeySpace(_robot_id())

    def broken(req: SimRequest):
        raise ServiceError("no scene loaded", "unavailable")

    q = serve(session, ks.sim_render, SimRequest, broken)
    try:
        with SimDriver(session, ks) as drv, pytest.raises(CameraError, match="no scene loaded"):
            drv.read(5.0)
    finally:
        q.undeclare()


def test_camera_service_with_sim_driver_against_a_fake_twin(session):
    robot_id = _robot_id()
    twin = FakeTwin(session, KeySpace(robot_id), render_s=0.1)
    cam = CameraProcess(session, "--driver", "sim", robot_id=robot_id)
    try:
        sent = time.time_ns()
        frame = query(session, cam.ks.camera_capture, CaptureRequest(timeout_s=5.0), RgbdFrame, 10.0)
        assert frame.stamp_ns > sent and frame.source == "sim"
    finally:
        rc, out = cam.stop()
        twin.close()
    assert rc == 0, out


def test_replay_service_of_missing_path_exits_with_a_clear_error(tmp_path):
    res = subprocess.run([sys.executable, "-m", "pomona.cli", "camera", "--driver", "replay", "--path",
                          str(tmp_path / "none"), "--robot-id", _robot_id()], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert "does not exist; expected a folder written by `pomona record`" in res.stderr


def test_encode_of_a_capture_request_is_what_the_service_decodes():
    # the schema the docs promise for ks.camera_capture
    assert encode(CaptureRequest()) == CaptureRequest().encode()


def test_realsense_service_without_a_device_exits_with_what_it_looked_for():
    pytest.importorskip("pyrealsense2")
    import pyrealsense2 as rs

    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense device is connected")
    res = subprocess.run([sys.executable, "-m", "pomona.cli", "camera", "--driver", "realsense", "--serial",
                          "846112070123", "--robot-id", _robot_id()], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "no RealSense device with serial 846112070123 streaming 640x480 @ 30 fps colour rgb8 + depth z16" \
        in res.stderr


def test_realsense_service_on_a_recorded_device_publishes_and_captures(session, tmp_path):
    pytest.importorskip("pyrealsense2")
    rec = fixtures.write_sdk_recording(tmp_path / "dev.db3", count=30)
    cam = CameraProcess(session, "--driver", "realsense", "--path", str(rec.path))
    try:
        sent = time.time_ns()
        frame = query(session, cam.ks.camera_capture, CaptureRequest(), RgbdFrame, 5.0)
        assert frame.stamp_ns > sent and frame.source == "realsense"
        # one of the recorded frames (or one of the black warm-up frames the fixture records first)
        assert any(np.array_equal(frame.color, c) for c in rec.colors) or not frame.color.any()
    finally:
        cam.stop()


def test_camera_service_without_a_twin_answers_captures_with_a_timeout_error(session):
    cam = CameraProcess(session, "--driver", "sim")
    try:
        t0 = time.monotonic()
        with pytest.raises(RemoteError, match="timeout: no frame captured after"):
            query(session, cam.ks.camera_capture, CaptureRequest(timeout_s=0.5), RgbdFrame, 5.0)
        assert time.monotonic() - t0 < 3.0
    finally:
        rc, out = cam.stop()
    assert rc == 0, out
    assert out.count("the twin did not answer") == 1, "the warning must not repeat in a tight loop"


# --------------------------------------------------------------------------- with the real twin


def test_camera_with_the_real_twin(session):
    pytest.importorskip("pomona.sim.server")
    robot_id = _robot_id()
    ks = KeySpace(robot_id)
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "osmesa")
    watcher = LivenessWatcher(session, ks)
    sim = subprocess.Popen([sys.executable, "-m", "pomona.cli", "sim", "--robot-id", robot_id, "--seed", "3",
                            "--no-reachability"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    cam = None
    try:
        watcher.wait_for(["sim"], 120.0)
        cam = CameraProcess(session, "--driver", "sim", "--rate", "5", robot_id=robot_id)
        sent = time.time_ns()
        frame = query(session, ks.camera_capture, CaptureRequest(timeout_s=30.0), RgbdFrame, 40.0)
        assert frame.stamp_ns > sent
        assert frame.source == "sim" and frame.color.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
        assert frame.camera_pose_world is not None and frame.intrinsics.fx > 0
        assert (frame.depth > 0).mean() > 0.2, "the twin's depth image is mostly empty"
        # a subscriber that knows only zenoh, msgpack and the key decodes the twin's frames
        key = _camera_frame_key_from_docs(robot_id)
        res = subprocess.run([sys.executable, "-c", SUBSCRIBER, key, "2"], capture_output=True, text=True,
                             timeout=90, cwd="/")
        assert res.returncode == 0, res.stderr
        got = json.loads(res.stdout)
        assert [g["source"] for g in got] == ["sim", "sim"] and got[0]["shape"] == [480, 640, 3]
        assert got[0]["position_m"] is not None
    finally:
        if cam is not None:
            rc, out = cam.stop()
        sim.send_signal(signal.SIGTERM)
        try:
            sim.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.communicate()
        watcher.undeclare()
    assert rc == 0, out
