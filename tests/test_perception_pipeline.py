"""The pure scene update on synthetic sphere frames: clouds in world, apples, bad frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from perception_synth import pose_looking, sphere_scene
from pomona.common import frames
from pomona.common.messages import PixelClass, RgbdFrame
from pomona.services.perception import apples as ap
from pomona.services.perception.masks import Segmentation
from pomona.services.perception.pipeline import (
    BadFrameError,
    PerceptionConfig,
    camera_to_tool_transform,
    extrude_along_rays,
    run_scene_update,
)

SPHERES_CAM = [(np.array([0.05, 0.02, 0.55]), 0.04), (np.array([-0.12, -0.05, 0.7]), 0.035),
               (np.array([-0.04, -0.05, 0.7]), 0.045)]  # the last two touch


def _scene(seed=0, dilate_px=2):
    rng = np.random.default_rng(seed)
    t_world_cam = pose_looking(np.array([0.4, 0.1, 0.5]), np.array([0.45, 0.8, 0.9]))
    frame, cls, inst, _ = sphere_scene(rng, SPHERES_CAM, t_world_cam=t_world_cam)
    if dilate_px:  # a segmentation a little too big, as a real one is: flying pixels at the rims
        import cv2
        k = np.ones((2 * dilate_px + 1,) * 2, np.uint8)
        for i in range(len(SPHERES_CAM)):
            grown = cv2.dilate((inst == i).astype(np.uint8), k).astype(bool) & (inst == -1)
            cls[grown], inst[grown] = PixelClass.APPLE, i
    return frame, Segmentation(cls, inst), t_world_cam


def test_scene_update_finds_the_apples_in_world():
    frame, seg, t_world_cam = _scene()
    out = run_scene_update(frame, seg, PerceptionConfig(apple_erosion_px=3))
    assert len(out.detections) == 3
    truth = {i: (frames.transform_points(t_world_cam, c), r) for i, (c, r) in enumerate(SPHERES_CAM)}
    for det in out.detections:
        c, r = truth[det.apple_id]
        assert np.linalg.norm(det.centre_world_m - c) < 0.004, det
        assert abs(det.radius_m - r) < 0.003
        assert det.method == "robust"
        # z of the grasp frame points from the tool at capture towards the apple
        tool = out.tool_pose_world[:3, 3]
        z = frames.quat_xyzw_to_matrix(det.orientation_world_xyzw)[:, 2]
        np.testing.assert_allclose(z, (c - tool) / np.linalg.norm(c - tool), atol=0.01)
    dists = [d.distance_to_camera_m for d in out.detections]
    assert dists == sorted(dists)  # nearest first
    # the baseline was computed on the same points
    for est in out.estimates:
        assert set(est.fits_world) == {ap.ROBUST, ap.THESIS_BASELINE}


def test_clouds_are_world_frame_voxelised_and_labelled():
    frame, seg, t_world_cam = _scene()
    out = run_scene_update(frame, seg, PerceptionConfig(voxel_m=0.01, camera_clouds=True, cloud_classes=tuple(PixelClass)))
    bg = out.clouds_world[PixelClass.BACKGROUND]
    assert bg.frame_id == "world" and bg.xyz_m.shape[0] > 100
    # the wall is at z = 1.6 m in the optical frame
    cam = out.clouds_camera[PixelClass.BACKGROUND]
    assert abs(float(np.median(cam.xyz_m[:, 2])) - 1.6) < 0.01
    np.testing.assert_allclose(frames.transform_points(t_world_cam, cam.xyz_m), bg.xyz_m, atol=1e-4)
    # one point per 1 cm voxel
    cells = np.floor(bg.xyz_m / 0.01).astype(np.int64)
    assert np.unique(cells, axis=0).shape[0] == bg.xyz_m.shape[0]
    apple = out.clouds_world[PixelClass.APPLE]
    assert set(np.unique(apple.instance_id).tolist()) == {0, 1, 2}
    assert np.all(apple.class_id == PixelClass.APPLE)
    assert out.labels.class_id.shape == (240, 320)
    assert set(out.timings_ms) >= {"masks", "deprojection", "apples"}


def test_branch_points_are_extruded_behind_their_surface_along_the_ray():
    xyz = np.array([[0.0, 0.0, 0.5], [0.3, 0.4, 0.0], [0.1, 0.0, 0.2]], np.float32)
    group = np.array([int(PixelClass.BRANCH), int(PixelClass.BRANCH), int(PixelClass.LEAVES)])
    out, grp = extrude_along_rays(xyz, group, int(PixelClass.BRANCH), 0.02, 0.01)
    assert out.shape == (7, 3) and grp.tolist() == [2, 2, 0, 2, 2, 2, 2]
    np.testing.assert_allclose(out[:3], xyz)  # the originals first, unchanged
    # each copy lies on its point's ray, 1 and 2 cm farther from the camera
    np.testing.assert_allclose(out[3:5], [[0.0, 0.0, 0.51], [0.306, 0.408, 0.0]], atol=1e-6)
    np.testing.assert_allclose(out[5:7], [[0.0, 0.0, 0.52], [0.312, 0.416, 0.0]], atol=1e-6)
    same, g = extrude_along_rays(xyz, group, int(PixelClass.BRANCH), 0.0, 0.01)  # off
    assert same is xyz and g is group
    # in the scene update: the branch cloud gains the shadow, the other clouds do not change
    frame, seg, _ = _scene()
    seg.class_map[200:240, :] = PixelClass.BRANCH  # a band of the back wall labelled branch
    on = run_scene_update(frame, seg, PerceptionConfig(voxel_m=0.005, hard_shadow_m=0.02))
    off = run_scene_update(frame, seg, PerceptionConfig(voxel_m=0.005, hard_shadow_m=0.0))
    n_on, n_off = (o.clouds_world[PixelClass.BRANCH].xyz_m.shape[0] for o in (on, off))
    assert 2 * n_off < n_on <= 3 * n_off  # two copies per point, a few merge into shared voxels
    assert on.clouds_world[PixelClass.APPLE].xyz_m.shape == off.clouds_world[PixelClass.APPLE].xyz_m.shape
    with pytest.raises(ValueError, match="hard_shadow"):
        PerceptionConfig(hard_shadow_m=-0.01)


def test_branch_labels_on_a_fitted_apple_leave_the_hard_cloud():
    """The model labels some apple pixels as branch; on a fitted apple's surface they are the apple."""
    frame, seg, t_world_cam = _scene()
    c_world, r = frames.transform_points(t_world_cam, SPHERES_CAM[0][0]), SPHERES_CAM[0][1]
    ys, xs = np.nonzero(seg.instance_map == 0)
    patch = (xs < np.percentile(xs, 25))  # a quarter of apple 0 labelled branch
    seg.class_map[ys[patch], xs[patch]] = PixelClass.BRANCH
    seg.instance_map[ys[patch], xs[patch]] = -1
    seg.class_map[200:240, :40] = PixelClass.BRANCH  # and a real branch on the back wall
    on = run_scene_update(frame, seg, PerceptionConfig(voxel_m=0.005))
    off = run_scene_update(frame, seg, PerceptionConfig(voxel_m=0.005, apple_surface_clear_m=-1.0))
    det = next(d for d in on.detections if d.apple_id == 0)
    assert np.linalg.norm(det.centre_world_m - c_world) < 0.004
    near = [np.linalg.norm(o.clouds_world[PixelClass.BRANCH].xyz_m - c_world, axis=1) < r + 0.005 for o in (on, off)]
    assert near[1].sum() > 50 and near[0].sum() == 0  # the mislabelled surface (and its shadow) is gone
    far_on, far_off = (int((~n).sum()) for n in near)
    assert far_on == far_off > 0  # the wall's branch band is kept, point for point


def test_robust_beats_baseline_on_flying_pixels():
    frame, seg, t_world_cam = _scene(dilate_px=3)
    out = run_scene_update(frame, seg, PerceptionConfig(apple_erosion_px=0))
    errs = {m: [] for m in ap.METHODS}
    for est in out.estimates:
        c = frames.transform_points(t_world_cam, SPHERES_CAM[est.instance_id][0])
        for m, fit in est.fits_world.items():
            errs[m].append(np.linalg.norm(fit.centre_m - c))
    assert max(errs[ap.ROBUST]) < 0.005
    assert np.median(errs[ap.ROBUST]) < np.median(errs[ap.THESIS_BASELINE])


def test_camera_to_tool_is_the_fixed_gripper_transform():
    t = camera_to_tool_transform()
    # tool_frame is 0.13 m out along the gripper axis; the camera 0.0475 m out and 0.055 m off-axis
    np.testing.assert_allclose(t[:3, 3], [0.0, 0.055, 0.13 - 0.0475], atol=1e-9)
    np.testing.assert_allclose(t[:3, 2], [0, 0, 1], atol=1e-9)  # both look along the approach


def _replace(frame: RgbdFrame, **kw) -> RgbdFrame:
    d = {f.name: getattr(frame, f.name) for f in dataclasses.fields(frame)}
    d.update(kw)
    obj = object.__new__(RgbdFrame)  # bypass __post_init__: these frames are bad on purpose
    for k, v in d.items():
        object.__setattr__(obj, k, v)
    return obj


def test_bad_frames_raise_with_the_reason():
    frame, seg, _ = _scene()
    with pytest.raises(BadFrameError, match="zero everywhere"):
        run_scene_update(_replace(frame, depth=np.zeros_like(frame.depth)), seg)
    with pytest.raises(BadFrameError, match="depth must be uint16"):
        run_scene_update(_replace(frame, depth=frame.depth[:, :-2]), seg)
    with pytest.raises(BadFrameError, match="color must be"):
        run_scene_update(_replace(frame, color=frame.color[:-1]), seg)
    with pytest.raises(BadFrameError, match="camera_pose_world"):
        run_scene_update(_replace(frame, camera_pose_world=None), seg)
    with pytest.raises(BadFrameError, match="segmentation is"):
        run_scene_update(frame, Segmentation(seg.class_map[:-1], seg.instance_map[:-1]))
    bad_intr = dataclasses.replace(frame.intrinsics, fx=float("nan"))
    with pytest.raises(BadFrameError, match="finite"):
        run_scene_update(_replace(frame, intrinsics=bad_intr), seg)


def test_implausible_apples_stay_out_of_the_queue():
    frame, seg, _ = _scene()
    cls, inst = seg.class_map.copy(), seg.instance_map.copy()
    # a patch of the wall (flat, 1.6 m away) taken for apple 3; apple 1 gets a low model score
    patch = np.zeros(cls.shape, bool)
    patch[400:460, 540:600] = True
    assert not np.any(inst[patch] >= 0)
    cls[patch], inst[patch] = PixelClass.APPLE, 3
    scores = {0: 0.9, 1: 0.05, 2: 0.9, 3: 0.9}
    seg2 = Segmentation(cls, inst, instance_scores=scores)
    out = run_scene_update(frame, seg2, PerceptionConfig(apple_erosion_px=3))
    assert sorted(d.apple_id for d in out.detections) == [0, 2]
    assert out.skipped_apples[1].startswith("implausible confidence:")
    assert out.skipped_apples[3].startswith("implausible")
    rejected = {e.instance_id: e.rejected for e in out.estimates}
    assert rejected[0] is None and rejected[2] is None and rejected[1] and rejected[3]
    # without the check every fitted apple is queued, as before
    off = PerceptionConfig(apple_erosion_px=3, plausibility=ap.PlausibilityConfig(enabled=False))
    out_off = run_scene_update(frame, seg2, off)
    assert sorted(d.apple_id for d in out_off.detections) == [0, 1, 2, 3]
    assert all(e.rejected is None for e in out_off.estimates)
