"""The D435i depth model: range limits, axial noise growing with z^2, holes at depth edges, mm quantisation.

Axial RMS error of a stereo camera (Intel's depth-quality white paper):
``sigma_z = z^2 * subpixel / (f * baseline)``, ``f`` in pixels, with ``subpixel`` about
0.08 px and a 50 mm baseline for the D435i. At f = 615 px that is 0.65 mm at 0.5 m,
2.6 mm at 1 m and 10.4 mm at 2 m. Pixels nearer than ``min_range_m`` or beyond
``max_range_m`` read 0 (invalid), as do a random share of pixels on depth discontinuities
(the flying-pixel filter of the real camera). The RNG is the caller's (seeded).
"""

from __future__ import annotations

import numpy as np

from .scene import DepthSensor


def depth_sigma_m(z_m: np.ndarray | float, f_px: float, baseline_m: float, subpixel: float) -> np.ndarray:
    z = np.asarray(z_m, dtype=np.float64)
    return z * z * subpixel / (f_px * baseline_m)


def depth_edges(depth_m: np.ndarray, jump_rel: float) -> np.ndarray:
    """Pixels whose 4-neighbour depth differs by more than ``jump_rel`` of their own depth."""
    z = depth_m.astype(np.float64)
    edge = np.zeros(z.shape, bool)
    dx = np.abs(np.diff(z, axis=1)) > jump_rel * np.minimum(z[:, 1:], z[:, :-1])
    dy = np.abs(np.diff(z, axis=0)) > jump_rel * np.minimum(z[1:, :], z[:-1, :])
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    return edge


def apply_depth_model(depth_m: np.ndarray, sensor: DepthSensor, rng: np.random.Generator,
                      depth_scale_m: float = 0.001) -> np.ndarray:
    """Noise-free z-depth (float, m) to what the D435i would report: uint16 in ``depth_scale_m`` units, 0 = invalid."""
    z = depth_m.astype(np.float64)
    valid = (z >= sensor.min_range_m) & (z <= sensor.max_range_m)
    sigma = depth_sigma_m(z, sensor.fy_px, sensor.baseline_m, sensor.subpixel)
    noisy = z + rng.standard_normal(z.shape) * sigma
    if sensor.edge_hole_prob > 0:
        holes = depth_edges(np.where(valid, z, sensor.max_range_m * 2), sensor.edge_jump_rel)
        valid &= ~(holes & (rng.random(z.shape) < sensor.edge_hole_prob))
    units = np.rint(noisy / depth_scale_m)
    out = np.where(valid, np.clip(units, 1, 65535), 0)
    return out.astype(np.uint16)
