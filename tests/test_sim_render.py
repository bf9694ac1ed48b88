"""Twin rendering: determinism, geometry against the ground truth, the depth noise model, thin wires."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import pytest
from pomona.common import frames
from pomona.common.messages import PixelClass, SimRequest
from pomona.sim.generate import generate_scene
from pomona.sim.noise import depth_sigma_m
from pomona.sim.scene import Leaf, Scene, Wire, load_scene
from pomona.sim.server import Twin
from pomona.sim.world import World

SIMPLE = Path(__file__).parent / "data" / "sim_simple_row.json"
RENDER = SimRequest(action="render", with_labels=True)

pytestmark = pytest.mark.slow


def _render(scene: Scene):
    twin = Twin(scene, reachability=False)
    try:
        return twin.render(RENDER), twin.world.world_from_camera()
    finally:
        twin.close()


def _empty_like(scene: Scene, **objects) -> Scene:
    empty = {"poles": [], "wires": [], "branches": [], "leaves": [], "apples": []}
    return dataclasses.replace(scene, **{**empty, **objects})


@pytest.fixture(scope="module")
def simple() -> Scene:
    return load_scene(SIMPLE)


@pytest.fixture(scope="module")
def camera_pose(simple) -> np.ndarray:
    return World(_empty_like(simple)).world_from_camera()


def test_same_seed_identical_images():
    a, _ = _render(generate_scene(5))
    b, _ = _render(generate_scene(5))
    for name in ("color", "depth"):
        assert np.array_equal(getattr(a.frame, name), getattr(b.frame, name)), name
    assert np.array_equal(a.class_id, b.class_id) and np.array_equal(a.instance_id, b.instance_id)
    assert a.frame.color.shape == (480, 640, 3) and a.frame.depth.dtype == np.uint16


def _check_apples(reply, T_world_cam, scene: Scene) -> int:
    """Project each mostly-visible apple's centre into its mask; deproject its depth onto its sphere."""
    K = reply.frame.intrinsics
    depth_m = reply.frame.depth.astype(np.float64) * reply.frame.depth_scale_m
    T_cam_world = frames.invert(T_world_cam)
    checked = 0
    for a in scene.apples:
        c_cam = frames.transform_points(T_cam_world, np.array(a.centre_m)[None])[0]
        if c_cam[2] <= 0.3:
            continue
        mask = reply.instance_id == a.apple_id
        disc_px = np.pi * (K.fx * a.radius_m / c_cam[2]) ** 2
        if mask.sum() < 0.6 * disc_px or mask.sum() < 150:
            continue  # occluded or too small to judge
        u = K.fx * c_cam[0] / c_cam[2] + K.cx
        v = K.fy * c_cam[1] / c_cam[2] + K.cy
        assert mask[round(v), round(u)], f"apple {a.apple_id}: centre projects outside its mask"
        vv, uu = np.nonzero(mask & (depth_m > 0))
        z = depth_m[vv, uu]
        pts_cam = np.stack([(uu - K.cx) / K.fx * z, (vv - K.cy) / K.fy * z, z], axis=1)
        pts = frames.transform_points(T_world_cam, pts_cam)
        err = np.linalg.norm(pts - np.array(a.centre_m), axis=1) - a.radius_m
        sigma = depth_sigma_m(z, K.fy, 0.050, 0.08)
        # 4 sigma along the ray (the surface is seen obliquely at the rim: allow 2 mm more)
        assert np.mean(np.abs(err) <= 4 * sigma + 0.002) >= 0.99, (a.apple_id, np.percentile(np.abs(err), 99))
        assert np.median(np.abs(err)) <= sigma.mean() + 0.001
        checked += 1
    return checked


def test_geometry_hand_written_scene(simple):
    reply, T = _render(simple)
    assert _check_apples(reply, T, simple) == 2  # both apples are in clear view
    # the camera pose in the frame is the world's optical frame
    P = frames.pose_to_matrix(reply.frame.camera_pose_world)
    assert np.allclose(P, T, atol=1e-9)
    # the optical z axis looks up into the canopy (thesis's start pose)
    assert T[2, 2] > 0.2 and T[1, 2] > 0.9


def test_geometry_generated_scenes():
    checked = 0
    for seed in (2, 4):
        scene = generate_scene(seed)
        reply, T = _render(scene)
        checked += _check_apples(reply, T, scene)
        assert set(np.unique(reply.class_id)) <= set(int(c) for c in PixelClass)
    assert checked >= 2


@pytest.mark.parametrize("z_m", [0.5, 1.0, 2.0])
def test_depth_noise_follows_model(simple, camera_pose, z_m):
    R = camera_pose[:3, :3]
    half_t = 0.005
    centre = camera_pose[:3, 3] + (z_m + half_t) * R[:, 2]
    wall = Leaf("wall", tuple(centre), (3.0, 3.0, half_t), tuple(frames.matrix_to_quat_xyzw(R)), "box",
                (0.5, 0.5, 0.5, 1.0))
    reply, _ = _render(_empty_like(simple, leaves=[wall]))
    d = reply.frame.depth[40:-40, 40:-40].astype(np.float64) * 1e-3  # away from the border
    assert np.all(d > 0)
    sigma = float(depth_sigma_m(z_m, reply.frame.intrinsics.fy, 0.050, 0.08))
    expected_sd = np.sqrt(sigma ** 2 + (1e-3) ** 2 / 12)  # + 1 mm quantisation
    assert abs(d.std() - expected_sd) <= 0.08 * expected_sd, (d.std(), expected_sd)
    assert abs(d.mean() - z_m) <= 3e-4 + 5 * expected_sd / np.sqrt(d.size)


def test_range_limits(simple, camera_pose):
    R = camera_pose[:3, :3]
    near = Leaf("near", tuple(camera_pose[:3, 3] + 0.2 * R[:, 2]), (0.5, 0.5, 0.002),
                tuple(frames.matrix_to_quat_xyzw(R)), "box")
    reply, _ = _render(_empty_like(simple, leaves=[near]))
    assert np.all(reply.frame.depth == 0)  # 0.2 m < min range 0.28 m
    assert np.all(reply.class_id == PixelClass.LEAVES)


def test_bare_wire_visible_at_1m(simple, camera_pose):
    R, o = camera_pose[:3, :3], camera_pose[:3, 3]
    mid = o + 1.0 * R[:, 2]
    wire = Wire("w", tuple(mid - 2.0 * R[:, 0]), tuple(mid + 2.0 * R[:, 0]), 0.001)
    reply, _ = _render(_empty_like(simple, wires=[wire]))
    px = reply.class_id == PixelClass.METAL_WIRE
    assert px.any(axis=0).mean() > 0.95  # a continuous line across the image
    assert px.sum() >= 600
    z = reply.frame.depth[px & (reply.frame.depth > 0)] * 1e-3
    assert abs(np.median(z) - 1.0) < 0.01
