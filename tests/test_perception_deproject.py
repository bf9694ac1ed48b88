"""Deprojection against a per-pixel reference, the world transform and voxel downsampling."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pomona.common import frames
from pomona.common.messages import CameraIntrinsics
from pomona.services.perception.deproject import (
    DepthLimits,
    deproject_depth,
    deproject_pixels,
    depth_to_metres,
    transform_points,
    voxel_downsample,
)


def _small_frame(rng: np.random.Generator, coeffs=None):
    intr = CameraIntrinsics(width=32, height=24, fx=30.5, fy=29.0, cx=15.2, cy=11.7, coeffs=coeffs)
    depth = rng.integers(0, 4000, size=(24, 32)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0
    mask = rng.random(depth.shape) < 0.7
    return intr, depth, mask


def test_deprojection_matches_per_pixel_reference():
    rng = np.random.default_rng(1)
    intr, depth, mask = _small_frame(rng)
    limits = DepthLimits(min_m=0.1, max_m=3.0)
    xyz, idx = deproject_pixels(depth_to_metres(depth, 0.001), mask, intr, limits)
    ref, ref_idx = [], []
    for v in range(intr.height):  # the thesis's per-pixel loop, as the reference
        for u in range(intr.width):
            z = depth[v, u] * 0.001
            if mask[v, u] and 0.1 < z <= 3.0:
                ref.append(((u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z))
                ref_idx.append(v * intr.width + u)
    assert idx.tolist() == ref_idx
    np.testing.assert_allclose(xyz, np.array(ref), rtol=1e-6, atol=1e-6)
    assert xyz.dtype == np.float32


def test_deprojection_with_distortion_reprojects_to_the_pixels():
    rng = np.random.default_rng(2)
    coeffs = [0.08, -0.15, 0.001, -0.002, 0.03]
    intr, depth, mask = _small_frame(rng, coeffs)
    xyz, idx = deproject_pixels(depth_to_metres(depth, 0.001), mask, intr)
    k = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
    uv, _ = cv2.projectPoints(xyz.astype(np.float64), np.zeros(3), np.zeros(3), k, np.array(coeffs))
    uv = uv.reshape(-1, 2)
    np.testing.assert_allclose(uv[:, 0], idx % intr.width, atol=2e-3)
    np.testing.assert_allclose(uv[:, 1], idx // intr.width, atol=2e-3)


def test_deprojection_rejects_wrong_shapes():
    rng = np.random.default_rng(3)
    intr, depth, mask = _small_frame(rng)
    with pytest.raises(ValueError, match="must both be"):
        deproject_pixels(depth_to_metres(depth, 0.001)[:, :-1], mask[:, :-1], intr)


def test_transform_points_matches_frames_module():
    rng = np.random.default_rng(4)
    t = frames.make_transform(frames.rpy_to_matrix(rng.normal(size=3)), rng.normal(size=3))
    p = rng.normal(size=(50, 3)).astype(np.float32)
    np.testing.assert_allclose(transform_points(t, p), frames.transform_points(t, p), atol=1e-5)


def test_voxel_downsample_matches_dict_reference():
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-0.3, 0.7, size=(5000, 3)).astype(np.float32)
    group = rng.integers(0, 3, size=5000)
    voxel = 0.05
    res = voxel_downsample(xyz, voxel, group)
    ref: dict[tuple, list] = {}
    for p, g in zip(xyz.astype(np.float64), group, strict=True):
        key = (int(g), *np.floor(p / voxel).astype(int).tolist())
        ref.setdefault(key, []).append(p)
    assert res.xyz.shape[0] == len(ref) == res.group.shape[0]
    assert int(res.count.sum()) == 5000
    got = {(int(g), *np.floor(c / voxel).astype(int).tolist()): c for g, c in zip(res.group, res.xyz, strict=True)}
    assert set(got) == set(ref)
    for key, pts in ref.items():
        np.testing.assert_allclose(got[key], np.mean(pts, axis=0), atol=1e-6)


def test_voxel_downsample_never_merges_groups_and_handles_edge_cases():
    p = np.array([[0.001, 0.001, 0.001], [0.002, 0.002, 0.002], [0.003, 0.001, 0.002]], np.float32)
    res = voxel_downsample(p, 0.01, np.array([7, 7, -1]))
    assert sorted(res.group.tolist()) == [-1, 7]
    assert voxel_downsample(p, 0.0).xyz.shape == (3, 3)
    assert voxel_downsample(np.zeros((0, 3), np.float32), 0.01).xyz.shape == (0, 3)
    with pytest.raises(ValueError, match="voxels"):
        voxel_downsample(np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]], np.float32), 0.001)


def test_deproject_depth_from_raw_units_matches_the_float_path():
    rng = np.random.default_rng(6)
    intr, depth, mask = _small_frame(rng)
    limits = DepthLimits(min_m=0.25, max_m=2.5)
    a, ia = deproject_depth(depth, 0.001, mask, intr, limits)
    b, ib = deproject_pixels(depth_to_metres(depth, 0.001), mask, intr, limits)
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_allclose(a, b, rtol=1e-6)
