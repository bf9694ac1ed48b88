"""Seeded synthetic inputs for the perception unit tests (not a twin: spheres in front of a wall).

Ray-cast analytically: each pixel's ray ``(x/z, y/z, 1)`` is intersected with the spheres and
a fronto-parallel wall, depth gets the D435 error model (RMS = z^2 * 0.08 / (fx * 0.05)),
quantised to millimetres.
"""

from __future__ import annotations

import numpy as np
from pomona.common import frames
from pomona.common.messages import CameraIntrinsics, PixelClass, Pose, RgbdFrame

D435_FX = 615.0


def intrinsics(width: int = 640, height: int = 480, fx: float = D435_FX) -> CameraIntrinsics:
    return CameraIntrinsics(width=width, height=height, fx=fx, fy=fx, cx=(width - 1) / 2 + 0.3,
                            cy=(height - 1) / 2 - 0.2, coeffs=[0.0] * 5)


def d435_rms_m(z: np.ndarray | float, fx: float = D435_FX) -> np.ndarray | float:
    return np.asarray(z) ** 2 * 0.08 / (fx * 0.05)


def partial_sphere_cloud(rng: np.random.Generator, centre_cam: np.ndarray, radius: float, n: int = 800,
                         cap_deg: float = 70.0, outlier_fraction: float = 0.1, fx: float = D435_FX) -> np.ndarray:
    """Points on the camera-facing cap of a sphere (within ``cap_deg`` of the view axis), with
    D435 noise along the ray and ``outlier_fraction`` flying pixels pushed 2-30 cm behind along the ray."""
    c = np.asarray(centre_cam, dtype=np.float64)
    toward_cam = -c / np.linalg.norm(c)
    pts = []
    while sum(len(p) for p in pts) < n:
        v = rng.normal(size=(4 * n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        keep = v @ toward_cam > np.cos(np.radians(cap_deg))
        pts.append(c + radius * v[keep])
    p = np.concatenate(pts)[:n]
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    z = p[:, 2]
    noise_z = rng.normal(size=n) * d435_rms_m(z, fx)
    p = p + ray * (noise_z / ray[:, 2])[:, None]
    n_out = round(outlier_fraction * n)
    if n_out:
        k = rng.choice(n, n_out, replace=False)
        push = rng.uniform(0.02, 0.30, size=n_out)
        p[k] = p[k] + ray[k] * push[:, None]
    return p


def pose_looking(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_camera for an optical frame at ``position`` looking at ``target`` (y down ~ -world z)."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([x, y, z])
    t[:3, 3] = position
    return t


def sphere_scene(rng: np.random.Generator, spheres_cam: list[tuple[np.ndarray, float]], *, wall_z_m: float = 1.6,
                 t_world_cam: np.ndarray | None = None, noise: bool = True, seq: int = 0,
                 intr: CameraIntrinsics | None = None) -> tuple[RgbdFrame, np.ndarray, np.ndarray, np.ndarray]:
    """A frame of spheres before a wall. Returns (frame, class_map, instance_map, true depth in m)."""
    intr = intr or intrinsics()
    h, w = intr.height, intr.width
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=float)], axis=-1)
    z = np.full((h, w), wall_z_m)
    cls = np.full((h, w), int(PixelClass.BACKGROUND), np.uint8)
    inst = np.full((h, w), -1, np.int32)
    dd = (d * d).sum(-1)
    for k, (c, r) in enumerate(spheres_cam):
        c = np.asarray(c, float)
        b = d @ c
        disc = b * b - dd * (c @ c - r * r)
        hit = disc >= 0
        t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / dd, np.inf)
        closer = hit & (t < z) & (t > 0)
        z[closer] = t[closer]
        cls[closer] = int(PixelClass.APPLE)
        inst[closer] = k
    zn = z + (rng.normal(size=z.shape) * d435_rms_m(z, intr.fx) if noise else 0.0)
    depth = np.clip(np.round(zn * 1000), 0, 65535).astype(np.uint16)
    color = np.zeros((h, w, 3), np.uint8)
    color[cls == PixelClass.APPLE] = (200, 30, 30)
    t_world_cam = np.eye(4) if t_world_cam is None else t_world_cam
    frame = RgbdFrame(stamp_ns=1, seq=seq, frame_id="camera_color_optical_frame", color=color, depth=depth,
                      depth_scale_m=0.001, intrinsics=intr, camera_pose_world=frames.matrix_to_pose(t_world_cam),
                      source="synthetic")
    return frame, cls, inst, z


def identity_pose() -> Pose:
    return frames.matrix_to_pose(np.eye(4))
