"""The twin, the camera and perception as three processes, and a plain zenoh client in the test.

    pomona sim --seed S          (the twin: owns the MuJoCo world)
    pomona camera --driver sim   (renders the twin from the arm's pose)
    pomona perception --mode oracle

The client calls ``update_scene``, then ``apple_pose`` until the queue is empty, and checks
every reply against the twin's ground truth (``ks.sim_ground_truth``).
"""

from __future__ import annotations

import importlib.util
import itertools
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from pomona.common import frames
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    ApplePoseReply,
    ApplePoseRequest,
    RgbdFrame,
    SceneUpdateRequest,
    SceneUpdateSummary,
    SimGroundTruth,
    SimRequest,
)
from pomona.common.transport import Latest, LivenessWatcher, open_session, query
from pomona.services.perception.pipeline import camera_to_tool_transform

pytestmark = pytest.mark.slow

_ids = itertools.count()
SEED = 1000  # 8 apples in view at the start pose


def _have(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


requires_services = pytest.mark.skipif(
    not (_have("pomona.sim.server") and _have("pomona.services.camera.service")),
    reason="needs `pomona sim` (pomona.sim.server) and `pomona camera` (pomona.services.camera.service)")


class Procs:
    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, *args: str) -> None:
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"))
        p = subprocess.Popen([sys.executable, "-m", "pomona.cli", *args], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env)
        self.procs.append((name, p))

    def stop(self) -> dict[str, tuple[int, str]]:
        out: dict[str, tuple[int, str]] = {}
        for name, p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                text, _ = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                text, _ = p.communicate()
            out[name] = (p.returncode, text)
        return out


@requires_services
def test_update_scene_and_apple_pose_against_the_twins_ground_truth():
    robot_id = f"tpsys{os.getpid()}n{next(_ids)}"
    ks = KeySpace(robot_id)
    session = open_session()
    watcher = LivenessWatcher(session, ks)
    procs = Procs()
    outputs: dict[str, tuple[int, str]] = {}
    try:
        procs.start("sim", "sim", "--seed", str(SEED), "--robot-id", robot_id)
        watcher.wait_for(["sim"], 120.0)
        procs.start("camera", "camera", "--driver", "sim", "--rate", "1", "--robot-id", robot_id)
        procs.start("perception", "perception", "--mode", "oracle", "--capture-timeout", "30", "--robot-id", robot_id)
        watcher.wait_for(["camera", "perception"], 120.0)

        frames_sub = Latest(session, ks.camera_frame, RgbdFrame)
        try:
            frame = frames_sub.wait(60.0)
        finally:
            frames_sub.undeclare()
        assert frame.camera_pose_world is not None
        tool_world = (frames.pose_to_matrix(frame.camera_pose_world) @ camera_to_tool_transform())[:3, 3]
        truth = query(session, ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth, 30.0)
        by_id = {a.apple_id: a for a in truth.apples}
        summary = query(session, ks.perception_update_scene, SceneUpdateRequest(request_id="sys"),
                        SceneUpdateSummary, 120.0)
        assert summary.success, summary.message
        assert summary.mode == "oracle"
        assert summary.n_apples >= 1, "the start pose of a generated scene should see at least one apple"
        for stage in ("capture", "inference", "masks", "deprojection", "apples", "publish", "total"):
            assert stage in summary.timings_ms

        replies = []
        while True:
            r = query(session, ks.perception_apple_pose, ApplePoseRequest(), ApplePoseReply, 10.0)
            if not r.success:
                assert r.message == "No apples in the queue" and r.remaining == 0
                break
            replies.append(r)
            assert r.remaining == summary.n_apples - len(replies)
        assert len(replies) == summary.n_apples

        centre_err, radius_err = [], []
        for r in replies:
            a = r.apple
            assert a.method.startswith("oracle")
            assert a.apple_id in by_id, f"apple {a.apple_id} is not in the twin's ground truth"
            gt = by_id[a.apple_id]
            assert not gt.picked
            centre_err.append(float(np.linalg.norm(a.centre_world_m - gt.centre_world_m)))
            radius_err.append(abs(a.radius_m - gt.radius_m))
            q = a.orientation_world_xyzw
            assert abs(np.linalg.norm(q) - 1.0) < 1e-9
            # z: from the tool_frame at capture towards the estimated centre (the arm did not move)
            z = frames.quat_xyzw_to_matrix(q)[:, 2]
            approach = a.centre_world_m - tool_world
            np.testing.assert_allclose(z, approach / np.linalg.norm(approach), atol=1e-6)
        dists = [r.apple.distance_to_camera_m for r in replies]
        assert dists == sorted(dists), "the queue is nearest first"
        print(f"summary: {summary.message}; timings {summary.timings_ms}")
        print("centre errors (mm):", np.round(np.array(centre_err) * 1e3, 2).tolist())
        print("radius errors (mm):", np.round(np.array(radius_err) * 1e3, 2).tolist())
        # oracle labels: the error is the fit's alone (noise, occlusion by leaves)
        assert np.median(centre_err) < 0.005, centre_err
        assert np.median(radius_err) < 0.003, radius_err
        assert max(centre_err) < 0.03, centre_err
    finally:
        watcher.undeclare()
        outputs = procs.stop()
        session.close()
    for name, (rc, text) in outputs.items():
        assert rc == 0, f"{name} exited with {rc}:\n{text[-3000:]}"
