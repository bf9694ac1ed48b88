"""`pomona perception` as its own process, driven by a plain zenoh client in the test.

The test itself answers the camera's capture key and the twin's render key with scripted
synthetic frames (spheres before a wall, exact truth), so it can also send frames that no
real camera sends: all-zero depth, wrong sizes, NaN intrinsics. The run with the real twin
and camera processes is in test_perception_system.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
import signal
import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from perception_synth import pose_looking, sphere_scene
from pomona.common import frames
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleList,
    ApplePoseReply,
    ApplePoseRequest,
    LabeledPointCloud,
    PixelClass,
    RgbdFrame,
    SceneUpdateRequest,
    SceneUpdateSummary,
    SimRenderReply,
)
from pomona.common.transport import Latest, LivenessWatcher, RemoteError, fetch_latest, open_session, query

pytestmark = pytest.mark.slow

_ids = itertools.count()
SPHERES_CAM = [(np.array([0.05, 0.02, 0.55]), 0.04), (np.array([-0.12, -0.05, 0.7]), 0.035),
               (np.array([-0.04, -0.05, 0.7]), 0.045)]
T_WORLD_CAM = pose_looking(np.array([0.4, 0.1, 0.5]), np.array([0.45, 0.8, 0.9]))


def _bypass(frame: RgbdFrame, **kw) -> RgbdFrame:
    """A frame with fields replaced, skipping __post_init__ (these frames are bad on purpose)."""
    obj = object.__new__(RgbdFrame)
    for f in dataclasses.fields(frame):
        object.__setattr__(obj, f.name, kw.get(f.name, getattr(frame, f.name)))
    return obj


class ScriptedSources:
    """Answers ks.camera_capture and ks.sim_render with whatever frame the test sets."""

    def __init__(self, session: zenoh.Session, ks: KeySpace) -> None:
        rng = np.random.default_rng(3)
        self.good, self.cls, self.inst, _ = sphere_scene(rng, SPHERES_CAM, t_world_cam=T_WORLD_CAM)
        self.frame_bytes = self.good.encode()
        self.label_pose = self.good.camera_pose_world
        self.captures = 0
        self._lock = threading.Lock()
        self._objs = [session.declare_queryable(ks.camera_capture, self._on_capture),
                      session.declare_queryable(ks.sim_render, self._on_render)]

    def serve_frame(self, frame_bytes: bytes) -> None:
        with self._lock:
            self.frame_bytes = frame_bytes

    def _on_capture(self, q: zenoh.Query) -> None:
        with self._lock:
            payload = self.frame_bytes
            self.captures += 1
        with q:
            q.reply(q.key_expr, payload)

    def _on_render(self, q: zenoh.Query) -> None:
        frame = dataclasses.replace(self.good, camera_pose_world=self.label_pose)
        reply = SimRenderReply(frame=frame, sim_time_s=0.0, class_id=self.cls, instance_id=self.inst)
        with q:
            q.reply(q.key_expr, reply.encode())

    def close(self) -> None:
        for o in self._objs:
            o.undeclare()


@contextlib.contextmanager
def perception_process(session, ks: KeySpace, *args: str):
    """``pomona perception ARGS`` as its own process; yields once its liveliness token is up."""
    watcher = LivenessWatcher(session, ks)
    proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "perception", "--robot-id", ks.robot_id, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        watcher.wait_for(["perception"], 90.0)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        watcher.undeclare()
    assert proc.returncode == 0, out


def _new_ks() -> KeySpace:
    return KeySpace(f"tper{os.getpid()}n{next(_ids)}")


@pytest.fixture(scope="module")
def session():
    s = open_session()
    yield s
    s.close()


@pytest.fixture(scope="module")
def running(session):
    ks = _new_ks()
    sources = ScriptedSources(session, ks)
    try:
        with perception_process(session, ks, "--mode", "oracle", "--capture-timeout", "2") as proc:
            yield ks, sources, proc
    finally:
        sources.close()


def _update(session, ks) -> SceneUpdateSummary:
    return query(session, ks.perception_update_scene, SceneUpdateRequest(request_id="t"), SceneUpdateSummary, 30.0)


def test_update_scene_then_apple_pose_until_empty(session, running):
    ks, sources, _ = running
    sources.serve_frame(sources.good.encode())
    apples_sub = Latest(session, ks.perception_apples, AppleList)
    try:
        summary = _update(session, ks)
        assert summary.success, summary.message
        assert summary.mode == "oracle" and summary.n_apples == 3
        assert {"capture", "inference", "masks", "deprojection", "apples", "publish", "total"} <= set(summary.timings_ms)
        assert summary.points_per_class["apple"] > 100
        published = apples_sub.wait(10.0)
        assert len(published.apples) == 3
    finally:
        apples_sub.undeclare()
    cloud = fetch_latest(session, ks.perception_cloud(PixelClass.APPLE), LabeledPointCloud, 5.0)
    assert cloud is not None and cloud.frame_id == "world"
    truth = {i: frames.transform_points(T_WORLD_CAM, c) for i, (c, _) in enumerate(SPHERES_CAM)}
    seen, last_dist = [], 0.0
    while True:
        reply = query(session, ks.perception_apple_pose, ApplePoseRequest(), ApplePoseReply, 5.0)
        if not reply.success:
            assert reply.message == "No apples in the queue" and reply.remaining == 0 and reply.apple is None
            break
        a = reply.apple
        assert a.method == "oracle+robust"
        assert np.linalg.norm(a.centre_world_m - truth[a.apple_id]) < 0.005
        assert abs(a.radius_m - SPHERES_CAM[a.apple_id][1]) < 0.004
        assert a.distance_to_camera_m >= last_dist  # nearest first
        last_dist = a.distance_to_camera_m
        assert reply.remaining == 2 - len(seen) and str(reply.remaining) in reply.message
        seen.append(a.apple_id)
    assert sorted(seen) == [0, 1, 2]


def _expect_bad_frame(session, ks, match: str) -> None:
    with pytest.raises(RemoteError, match=match) as err:
        _update(session, ks)
    assert err.value.code == "bad_frame", err.value


def test_bad_frames_get_error_replies_and_the_service_keeps_serving(session, running):
    ks, sources, proc = running
    good = sources.good
    zero = _bypass(good, depth=np.zeros_like(good.depth))
    sources.serve_frame(zero.encode())
    _expect_bad_frame(session, ks, "zero everywhere")
    summary = fetch_latest(session, ks.perception_summary, SceneUpdateSummary, 5.0)
    assert summary is not None and not summary.success and "zero everywhere" in summary.message
    # the queue was emptied by the failed update
    reply = query(session, ks.perception_apple_pose, ApplePoseRequest(), ApplePoseReply, 5.0)
    assert not reply.success and reply.remaining == 0

    small = _bypass(good, depth=good.depth[::2, ::2].copy())
    sources.serve_frame(small.encode())
    _expect_bad_frame(session, ks, "depth")

    # NaN cannot be written by our encoder's users by accident; craft it on the wire
    wire = msgpack.unpackb(good.encode(), raw=False)
    wire["intrinsics"]["fx"] = float("nan")
    sources.serve_frame(msgpack.packb(wire, use_bin_type=True))
    _expect_bad_frame(session, ks, "finite")

    # garbage request: bad_request, and still serving
    got = session.get(ks.perception_update_scene, payload=b"\x93garbage", timeout=5.0)
    replies = [r for r in got]
    assert replies and b"bad_request" in replies[0].ok.payload.to_bytes()

    sources.serve_frame(good.encode())
    assert _update(session, ks).success
    assert proc.poll() is None


def test_oracle_refuses_labels_from_another_camera_pose(session, running):
    ks, sources, _ = running
    sources.serve_frame(sources.good.encode())
    moved = T_WORLD_CAM.copy()
    moved[:3, 3] += [0.0, 0.0, 0.05]
    sources.label_pose = frames.matrix_to_pose(moved)
    try:
        with pytest.raises(RemoteError, match="camera moved"):
            _update(session, ks)
    finally:
        sources.label_pose = sources.good.camera_pose_world
    assert _update(session, ks).success


def _weights(tmp_path) -> str:
    """The shipped weights if they exist, else an untrained checkpoint (plumbing only)."""
    from pomona.services.perception.infer import CHECKPOINT_FORMAT, DEFAULT_WEIGHTS

    if DEFAULT_WEIGHTS.is_file():
        return str(DEFAULT_WEIGHTS)
    import torch
    from pomona.services.perception.model import ModelConfig, build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig())
    path = tmp_path / "untrained.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(), "state_dict": model.state_dict()}, path)
    return str(path)


def test_model_mode_runs_the_network_end_to_end(session, tmp_path):
    ks = _new_ks()
    sources = ScriptedSources(session, ks)
    try:
        with perception_process(session, ks, "--mode", "model", "--weights", _weights(tmp_path), "--threads", "1"):
            summary = _update(session, ks)
            assert summary.success and summary.mode == "model", summary.message
            assert summary.timings_ms["inference"] > 0
            n = 0
            while query(session, ks.perception_apple_pose, ApplePoseRequest(), ApplePoseReply, 5.0).success:
                n += 1
            assert n == summary.n_apples
            sources.serve_frame(_bypass(sources.good, depth=np.zeros_like(sources.good.depth)).encode())
            _expect_bad_frame(session, ks, "zero everywhere")
    finally:
        sources.close()


def test_oracle_with_the_twins_frame_needs_no_camera(session):
    ks = _new_ks()
    sources = ScriptedSources(session, ks)
    try:
        with perception_process(session, ks, "--mode", "oracle", "--oracle-frame", "sim"):
            summary = _update(session, ks)
            assert summary.success and summary.n_apples == 3, summary.message
            assert sources.captures == 0  # the frame came with the twin's labels
    finally:
        sources.close()


def test_the_plausibility_check_is_on_with_the_model_and_off_with_the_oracle_unless_asked():
    from pomona.services.perception.service import build_parser, plausibility_check_on

    for argv, mode, want in (([], "model", True), ([], "oracle", False), (["--plausibility"], "oracle", True),
                             (["--no-plausibility"], "model", False)):
        args = build_parser().parse_args(["--mode", mode, *argv])
        assert plausibility_check_on(args.mode, args.plausibility) is want, (argv, mode)
