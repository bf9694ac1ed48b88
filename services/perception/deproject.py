"""Vectorised deprojection of depth pixels, the camera-to-world transform and voxel downsampling.

Pinhole model (thesis eq. 5.2): ``X = (u - cx) z / fx``, ``Y = (v - cy) z / fy``, ``Z = z`` in
``camera_color_optical_frame`` (z forward, x right, y down). When the intrinsics carry non-zero
Brown-Conrady coefficients, the per-pixel rays are undistorted once with OpenCV and cached.
No per-pixel Python loops anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from pomona.common.messages import CameraIntrinsics


@dataclass(frozen=True)
class DepthLimits:
    """Depth values outside ``[min_m, max_m]`` (and 0) are invalid and dropped."""

    min_m: float = 0.1
    max_m: float = 3.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_m < self.max_m:
            raise ValueError(f"need 0 <= min_m < max_m, got {self.min_m}, {self.max_m}")


@lru_cache(maxsize=8)
def _ray_grid(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
              coeffs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    rx: np.ndarray
    ry: np.ndarray
    if not any(coeffs):
        rx = np.broadcast_to(((u - cx) / fx)[None, :], (height, width))
        ry = np.broadcast_to(((v - cy) / fy)[:, None], (height, width))
    else:
        uu, vv = np.meshgrid(u, v)
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        und = cv2.undistortPoints(pts, k, np.asarray(coeffs, dtype=np.float64)).reshape(height, width, 2)
        rx, ry = und[..., 0], und[..., 1]
    rx = np.ascontiguousarray(rx, dtype=np.float32)
    ry = np.ascontiguousarray(ry, dtype=np.float32)
    rx.setflags(write=False)
    ry.setflags(write=False)
    return rx, ry


def ray_grid(intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``(x/z, y/z)`` of the viewing rays, float32 HxW each (read-only, cached)."""
    coeffs = tuple(float(c) for c in (intr.coeffs or ()))
    return _ray_grid(intr.width, intr.height, float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), coeffs)


def depth_to_metres(depth: np.ndarray, depth_scale_m: float) -> np.ndarray:
    return depth.astype(np.float32) * np.float32(depth_scale_m)


def valid_depth(depth_m: np.ndarray, limits: DepthLimits) -> np.ndarray:
    return (depth_m > max(limits.min_m, 0.0)) & (depth_m <= limits.max_m) & np.isfinite(depth_m)


def deproject_pixels(depth_m: np.ndarray, mask: np.ndarray, intr: CameraIntrinsics,
                     limits: DepthLimits = DepthLimits()) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float32 in the optical frame for the mask pixels with valid depth.

    Returns ``(xyz, flat_index)``: ``flat_index`` is each point's pixel index ``v * W + u``.
    """
    if depth_m.shape != (intr.height, intr.width) or mask.shape != depth_m.shape:
        raise ValueError(f"depth {depth_m.shape} and mask {mask.shape} must both be {(intr.height, intr.width)}")
    keep = mask & valid_depth(depth_m, limits)
    idx = np.flatnonzero(keep)
    rx, ry = ray_grid(intr)
    z = depth_m.ravel()[idx]
    xyz = np.empty((idx.size, 3), dtype=np.float32)
    xyz[:, 0] = rx.ravel()[idx] * z
    xyz[:, 1] = ry.ravel()[idx] * z
    xyz[:, 2] = z
    return xyz, idx


def deproject_depth(depth: np.ndarray, depth_scale_m: float, mask: np.ndarray, intr: CameraIntrinsics,
                    limits: DepthLimits = DepthLimits()) -> tuple[np.ndarray, np.ndarray]:
    """:func:`deproject_pixels` straight from the raw uint16 depth image (``depth_scale_m`` per unit).

    The range test runs on the integers, and only the kept pixels are converted to metres.
    """
    if depth.shape != (intr.height, intr.width) or mask.shape != depth.shape:
        raise ValueError(f"depth {depth.shape} and mask {mask.shape} must both be {(intr.height, intr.width)}")
    if depth.dtype.kind not in "ui":
        raise ValueError(f"raw depth must be an unsigned integer image, got {depth.dtype}")
    lo = max(limits.min_m, 0.0) / depth_scale_m
    hi = limits.max_m / depth_scale_m
    flat = depth.ravel()
    idx = np.flatnonzero(mask.ravel() & (flat > lo) & (flat <= hi))
    rx, ry = ray_grid(intr)
    z = flat[idx].astype(np.float32) * np.float32(depth_scale_m)
    xyz = np.empty((idx.size, 3), dtype=np.float32)
    xyz[:, 0] = rx.ravel()[idx] * z
    xyz[:, 1] = ry.ravel()[idx] * z
    xyz[:, 2] = z
    return xyz, idx


def transform_points(transform_target_from_source: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points; keeps the input dtype."""
    t = np.asarray(transform_target_from_source, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"transform must be 4x4, got {t.shape}")
    out = xyz.astype(np.float64, copy=False) @ t[:3, :3].T + t[:3, 3]
    return out.astype(xyz.dtype, copy=False)


_CELL_OFFSET = 1 << 15


@dataclass(frozen=True)
class VoxelResult:
    xyz: np.ndarray  # (M, 3) centroid of each occupied voxel (float32)
    group: np.ndarray  # (M,) group id of each voxel (the input groups, e.g. instance or class)
    count: np.ndarray  # (M,) points that fell in each voxel


def voxel_downsample(xyz: np.ndarray, voxel_m: float, group: np.ndarray | None = None) -> VoxelResult:
    """One point per occupied voxel (and group): the centroid of its points.

    Voxels are cubes of ``voxel_m`` on a grid anchored at the origin of ``xyz``'s frame.
    Points of different ``group`` values (classes, apple instances) never merge. Output is
    sorted by (group, voxel) so the result is deterministic. ``voxel_m <= 0`` returns the input.
    """
    n = xyz.shape[0]
    g = np.zeros(n, dtype=np.int64) if group is None else np.asarray(group, dtype=np.int64)
    if g.shape != (n,):
        raise ValueError(f"group must have shape ({n},), got {g.shape}")
    if voxel_m <= 0 or n == 0:
        return VoxelResult(xyz.astype(np.float32, copy=False), g, np.ones(n, dtype=np.int64))
    cell = np.floor(xyz.astype(np.float64) / voxel_m).astype(np.int64)
    # one int64 key per point: 16 bits per axis (offset to be non-negative), 15 bits of group
    cell += _CELL_OFFSET
    if cell.min() < 0 or cell.max() >= 2 * _CELL_OFFSET:
        raise ValueError(f"points span more than {2 * _CELL_OFFSET} voxels of {voxel_m} m on an axis; "
                         "crop the cloud or use a larger voxel")
    g_min = int(g.min())
    g_rel = g - g_min
    if int(g_rel.max()) >= 1 << 15:
        raise ValueError("voxel_downsample supports at most 32768 distinct group values")
    keys = (g_rel << 48) | (cell[:, 0] << 32) | (cell[:, 1] << 16) | cell[:, 2]
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    m = uniq.shape[0]
    sums = np.empty((m, 3), dtype=np.float64)
    for k in range(3):
        sums[:, k] = np.bincount(inverse, weights=xyz[:, k].astype(np.float64), minlength=m)
    centroids = (sums / counts[:, None]).astype(np.float32)
    return VoxelResult(centroids, (uniq >> 48) + g_min, counts)
