"""``pomona viz``: the pure message -> Rerun conversions, and the bridge as its own process.

The process tests publish a scripted run (tests/support/scripted_run.py: real messages on
real zenoh keys, peer mode on loopback) while ``pomona viz --save x.rrd`` runs, then read
the recording back with Rerun's chunk reader and check the entities.
"""

from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")

from pomona.common import frames  # noqa: E402
from pomona.common.keys import KeySpace  # noqa: E402
from pomona.common.messages import PixelClass  # noqa: E402
from pomona.common.robot import CapsuleShape, Gen3Lite  # noqa: E402
from pomona.common.transport import LivenessWatcher, TransportConfig, open_session  # noqa: E402
from support import scripted_run as script  # noqa: E402

from pomona.viz import convert  # noqa: E402
from pomona.viz.rrd import entities  # noqa: E402

_ids = itertools.count()
REPO = Path(__file__).resolve().parents[1]


def _rid() -> str:
    return f"tviz{os.getpid()}n{next(_ids)}"


# --------------------------------------------------------------------------- pure conversions

def test_labels_upscale_is_nearest_neighbour() -> None:
    small = np.array([[0, 1], [2, 3]], np.uint8)
    big = convert.upscale_labels(small, (4, 6))
    assert big.shape == (4, 6)
    assert (big[:2, :3] == 0).all() and (big[:2, 3:] == 1).all()
    assert (big[2:, :3] == 2).all() and (big[2:, 3:] == 3).all()
    with pytest.raises(convert.VizError, match="2-D"):
        convert.upscale_labels(np.zeros((2, 2, 2)), (4, 4))


def test_frame_items_check_intrinsics_against_the_image() -> None:
    frame = script.camera_frame(0, 1)
    paths = [(i.path, type(i.archetype).__name__) for i in convert.frame_items(frame)]
    assert paths == [(convert.CAMERA, "Transform3D"), (convert.CAMERA, "Pinhole"), (convert.CAMERA_RGB, "Image")]
    bad = script.camera_frame(0, 1)
    bad.intrinsics.width = 999
    with pytest.raises(convert.VizError, match="999x120"):
        convert.frame_items(bad)


def test_cloud_colours_follow_the_class_and_camera_clouds_move_to_world() -> None:
    cloud = script.cloud(PixelClass.BRANCH, 0, 1, n=5)
    rgba = convert.class_colours(cloud.class_id)
    assert (rgba == np.array(convert.CLASS_COLOURS[PixelClass.BRANCH])).all()
    cam = script.cloud(PixelClass.APPLE, 0, 1, n=5)
    cam.frame_id = "camera_color_optical_frame"
    with pytest.raises(convert.VizError, match="frame_id"):
        convert.cloud_items(cam, "apple")
    T = frames.make_transform(frames.rot_z(0.5), [1.0, 2.0, 3.0])
    (item,) = convert.cloud_items(cam, "apple", T)
    assert item.path == "world/cloud/apple"
    got = np.asarray(item.archetype.positions.as_arrow_array().to_pylist(), float)
    np.testing.assert_allclose(got, frames.transform_points(T, cam.xyz_m), atol=1e-5)


def test_robot_capsules_match_the_model_shapes() -> None:
    """Rerun capsules start at their translation and run along local +z: check both ends."""
    model = Gen3Lite()
    T_wb = convert.base_transform((0.1, 0.2, 0.6), 0.7)
    q = np.array([0.3, -0.4, 0.8, 0.1, 0.5, -0.2])
    items = convert.robot_items(script.joint_state(q, 1), model, T_wb)
    caps = items[0].archetype
    starts = np.asarray(caps.translations.as_arrow_array().to_pylist(), float)
    quats = np.asarray(caps.quaternions.as_arrow_array().to_pylist(), float)
    lengths = np.asarray(caps.lengths.as_arrow_array().to_pylist(), float)
    shapes = [s for s in model.collision_shapes_world(q, T_world_base=T_wb) if isinstance(s, CapsuleShape)]
    assert len(shapes) == len(starts) > 0
    for s, p0, qxyzw, L in zip(shapes, starts, quats, lengths, strict=True):
        a, b = s.endpoints()
        np.testing.assert_allclose(p0, a, atol=1e-6)
        np.testing.assert_allclose(p0 + frames.quat_xyzw_to_matrix(qxyzw) @ [0, 0, L], b, atol=1e-5)
    tool = np.asarray(items[-1].archetype.positions.as_arrow_array().to_pylist(), float)[0]
    np.testing.assert_allclose(tool, model.frame_pose_world(q, "tool_frame", T_wb)[:3, 3], atol=1e-6)


def test_trajectory_tool_path_and_joint_order_by_name() -> None:
    model = Gen3Lite()
    T_wb = convert.base_transform((0.0, 0.0, 0.6), np.pi / 2)
    q0, q1 = np.zeros(6), np.full(6, 0.3)
    traj = script.trajectory("to_pregrasp", q0, q1, n=5)
    path = convert.tool_path_world(traj, model, T_wb)
    assert path.shape == (5, 3)
    np.testing.assert_allclose(path[-1], model.frame_pose_world(q1, "tool_frame", T_wb)[:3, 3], atol=1e-9)
    # the same joints, listed in reverse order, give the same configuration
    names = list(reversed(traj.joint_names))
    np.testing.assert_allclose(convert.arm_joints(names, traj.positions_rad[:, ::-1]), traj.positions_rad)
    with pytest.raises(convert.VizError, match="missing"):
        convert.arm_joints(["a", "b", "c", "d", "e", "f"], traj.positions_rad)
    (item,) = convert.trajectory_items(traj, model, T_wb)
    assert item.path == "world/trajectory/to_pregrasp"


def test_text_of_fsm_and_attempts() -> None:
    from pomona.common.messages import FsmState, HarvestAttempt

    s = FsmState(1, "GRASP", "PLAN_AND_EXECUTE", "executed", 7, "", 3, 2)
    assert convert.fsm_text(s) == "PLAN_AND_EXECUTE -> GRASP on executed apple 7 attempts 3 placed 2"
    a = HarvestAttempt(4, 7, "s1", "grasp_failed", 1, motion_time_s=3.0, plan_time_s=0.005, position_error_m=0.0021)
    assert convert.attempt_text(a).startswith("attempt 4 apple 7 grasp_failed: motion 3.00 s, plan 5 ms")
    assert "2.1 mm" in convert.attempt_text(a)
    assert convert.attempt_items(a)[0].archetype.level.as_arrow_array().to_pylist() == ["WARN"]


# --------------------------------------------------------------------------- the bridge process

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_viz(rid: str, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "pomona.cli", "viz", "--robot-id", rid, *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)


def _wait_up(session, ks: KeySpace, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    watcher = LivenessWatcher(session, ks)
    try:
        deadline = time.monotonic() + timeout_s
        while not watcher.is_alive("viz"):
            if proc.poll() is not None:
                pytest.fail(f"pomona viz exited with {proc.returncode}:\n{proc.stdout.read()}")
            if time.monotonic() > deadline:
                pytest.fail("pomona viz did not declare ks.health('viz')")
            time.sleep(0.1)
    finally:
        watcher.undeclare()


def _stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> str:
    proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"pomona viz did not exit within {timeout_s} s of SIGTERM:\n{out}")
    return out


EXPECTED = {
    convert.CAMERA: "Pinhole:image_from_camera",
    convert.CAMERA_RGB: "Image:buffer",
    convert.CAMERA_LABELS: "SegmentationImage:buffer",
    "world/cloud/leaves": "Points3D:positions",
    "world/cloud/apple": "Points3D:positions",
    "world/cloud/branch": "Points3D:positions",
    "world/cloud/metal_wire": "Points3D:positions",
    convert.APPLES: "Ellipsoids3D:centers",
    convert.ROBOT_LINKS: "Capsules3D:lengths",
    convert.ROBOT_TOOL: "Points3D:positions",
    "world/trajectory/to_pregrasp": "LineStrips3D:strips",
    convert.FSM: "TextLog:text",
    convert.FSM_STATE: "TextDocument:text",
    convert.ATTEMPTS: "TextLog:text",
}


@pytest.mark.slow
def test_recorded_run_has_every_entity(tmp_path: Path) -> None:
    rid = _rid()
    ks = KeySpace(rid)
    rrd = tmp_path / "run.rrd"
    proc = _start_viz(rid, "--save", str(rrd))
    session = open_session(TransportConfig())
    try:
        _wait_up(session, ks, proc)
        sent = script.publish_run(session, ks)
        time.sleep(0.5)  # > one tick at 10 Hz
    finally:
        session.close()
        out = _stop(proc)
    assert proc.returncode == 0, out
    found = entities(rrd)
    for path, column in EXPECTED.items():
        assert path in found, f"{path} missing from the recording; found {sorted(found)}\n{out}"
        assert column in found[path], f"{path}: {column} missing; has {sorted(found[path])}"
    # every FSM transition and every attempt record is kept (FIFO), not only the newest
    assert found[convert.FSM]["TextLog:text"] == sent["fsm"]
    assert found[convert.ATTEMPTS]["TextLog:text"] == sent["attempt"]
    assert found[convert.CAMERA_RGB]["Image:buffer"] >= 1


def _chromium() -> str | None:
    for path in ("/usr/bin/chromium", "/usr/bin/chromium-browser"):
        if os.access(path, os.X_OK):
            return path
    return None


@pytest.mark.slow
def test_served_viewer_answers_and_headless_chromium_takes_a_png(tmp_path: Path) -> None:
    """What is checked: the web viewer is served over HTTP while data flows, headless Chromium
    (software WebGL, SwiftShader) loads the wasm viewer, which reports itself as "Rerun Viewer",
    and a PNG of it is written; where the browser has WebGL, the PNG must be more than the
    loading screen (many colours). What the scene looks like is not asserted: look at
    docs/viz_screenshot_scripted.png (written when POMONA_VIZ_SCREENSHOT=1)."""
    pytest.importorskip("websockets", reason="the DevTools screenshot needs the websockets package")
    from support.cdp import screenshot

    browser = _chromium()
    if browser is None:
        pytest.skip("no chromium at /usr/bin/chromium (Debian package 'chromium')")
    rid = _rid()
    ks = KeySpace(rid)
    web, grpc, devtools = _free_port(), _free_port(), _free_port()
    proc = _start_viz(rid, "--serve", "--web-port", str(web), "--grpc-port", str(grpc))
    session = open_session(TransportConfig())
    png = tmp_path / "viewer.png"
    try:
        _wait_up(session, ks, proc)
        script.publish_run(session, ks, n_frames=5)
        time.sleep(0.5)
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read(4096).lower()
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        info = screenshot(browser, url, png, tmp_path / "profile", devtools, wait_s=25.0)
    finally:
        session.close()
        out = _stop(proc)
    assert proc.returncode == 0, out
    assert f"http://127.0.0.1:{web}/?url=" in out
    assert info["title"] == "Rerun Viewer", info
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    if info["webgl"]:  # the viewer started and drew: its loading screen has a handful of colours
        import cv2

        img = cv2.imread(str(png))
        colours = len(np.unique(img.reshape(-1, 3), axis=0))
        assert colours > 200, f"only {colours} colours: still the loading screen? {info}"
    if os.environ.get("POMONA_VIZ_SCREENSHOT") == "1":
        (REPO / "docs" / "viz_screenshot_scripted.png").write_bytes(png.read_bytes())
