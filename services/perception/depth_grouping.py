"""Apple instances checked against depth: split a mask that holds two apples, merge the masks of one apple,
give an apple back its own pixels that the model labelled leaves or background, and find the apples the model
was unsure of.

The model groups apple pixels in the image alone (centre heatmap and offsets, ``infer.group_instances``).
Where two apples touch, it often gives the smaller one's pixels to its neighbour (the thesis's "merged
masks"), a leaf or branch in front of an apple can cut it into two instances, and parts of green or
half-hidden apples are labelled leaves. Depth settles all three, because the visible surface of an apple
lies on one sphere:

* **split**: a sphere is fitted to the instance's points (``apples.fit_sphere_robust``). The points that
  lie off it by more than ``tau`` (``max(off_sphere_min_m, noise_sigmas x`` the D435's depth RMS at the
  instance's median depth)) are kept if the largest connected image region of them holds at least
  ``min_points`` pixels and ``min_split_fraction`` of the instance. If that region's own fit is an
  apple (a radius inside the fit's range, not clamped) whose centre is at least ``min_centre_gap_r``
  radii from the first, the instance is two apples. Each pixel with depth goes to the sphere it lies
  nearer; pixels without depth go to the part nearest in the image. The second part may split again,
  up to ``max_parts`` parts per instance.
* **merge**: an instance is joined to a larger one when at least ``merge_on_sphere_fraction`` of its
  points lie on the larger one's sphere (within ``tau``) and its mean point is within
  ``merge_max_centre_r`` radii of that sphere's centre.
* **grow** (when the class map is given and ``grow_onto_leaves``): the model labels part of many apples
  as leaves, green ones and partly hidden ones above all, and as background at the image border. Each
  fitted instance, largest first, takes the leaves pixels (and, with ``grow_onto_background``, the
  background pixels) in no instance whose points lie on its sphere (within ``tau``) and whose viewing rays
  pass within its radius of its centre: they are the apple's own surface. A leaf in front of the apple
  lies off the sphere, and one behind it cannot be seen through it. Those pixels become APPLE in the
  class map. Only leaves (a soft obstacle) and background are taken, so no hard obstacle is ever removed.
* **seed** (when the class map and the model's apple probability are given and ``seed_min_probability``
  is set): pixels whose p(apple) is at least ``seed_min_probability`` (below the class threshold, so
  labelled leaves or background), in no instance, form 8-connected components. A component with
  ``min_points`` valid-depth points becomes a new apple when its sphere fit is apple-like, fits within
  ``seed_max_rms_m``, and nothing is seen *through* the sphere: of the valid-depth pixels whose rays pass
  within ``seed_disc_r`` radii of its centre, at most ``seed_max_see_through`` lie behind its front surface
  (by more than ``tau``). A curved leaf can fit a sphere, but the leaves behind it show through where the
  solid apple would be. A seed scores ``seed_score_factor`` times its mean p(apple), which ranks it below
  the model's confident apples, and then grows like the others (after them).

Split parts other than the first (the one on the instance's own sphere) get the instance's score times
``split_score_factor``; a merged instance keeps the higher score. An instance that no apple-like sphere
confirms (too few valid-depth points, or a fit whose radius had to be clamped) has its score multiplied by
``unconfirmed_score_factor``: on the validation frames, 179 of 197 instances matching no apple had no such
fit, against 18 of 164 that matched one. Pure numpy and OpenCV, on the
instances' bounding boxes; points are in the camera optical frame (``docs/FRAMES.md``).

The thresholds were set against the twin's D435i depth model (``pomona.sim.noise``: independent noise per
pixel, growing with z^2, and holes at depth edges). A real camera's noise is correlated between
neighbouring pixels and has more holes on dark or shiny surfaces; that has not been tried here.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from pomona.common.messages import CameraIntrinsics, PixelClass
from pomona.services.perception import apples as ap
from pomona.services.perception.deproject import DepthLimits, depth_to_metres, ray_grid, valid_depth


class DepthGroupingError(ValueError):
    """Inputs that do not fit together (shapes, dtypes, intrinsics)."""


@dataclass(frozen=True)
class DepthGroupingConfig:
    """See the module docstring. Tuned on the validation seeds 10120-10149 (docs/BENCHMARKS.md)."""

    enabled: bool = True
    min_points: int = 60  # valid-depth points a part needs to be fitted (and a split region's pixels)
    off_sphere_min_m: float = 0.006
    noise_sigmas: float = 3.0
    # of the instance's valid-depth points; 0.03 until session 17: 0.01 also splits a small apple off a large
    # neighbour's instance (validation AP50 0.7985 -> 0.8068, two more splits; the held-out frames unchanged)
    min_split_fraction: float = 0.01
    min_centre_gap_r: float = 0.8  # the two spheres' centres, in radii of the smaller
    max_parts: int = 2  # 3 gave the same validation AP50, slower
    split_score_factor: float = 0.8
    merge_on_sphere_fraction: float = 0.7
    merge_max_centre_r: float = 1.5
    grow_onto_leaves: bool = True
    grow_onto_background: bool = True  # the grow step also takes pixels labelled background
    # seed step (needs the apple probability): None turns it off
    seed_min_probability: float | None = 0.3
    seed_max_rms_m: float = 0.002
    seed_disc_r: float = 0.8  # the see-through test looks at rays within this many radii of the centre
    seed_max_see_through: float = 0.03
    seed_score_factor: float = 0.5  # a seed's score: this times its mean apple probability
    unconfirmed_score_factor: float = 0.5  # the score of an instance that no apple-like sphere confirms, times this
    # a lighter fit than the apple estimate's (fewer points and iterations): the same validation AP50, 0.6x the time
    fit: ap.RobustFitConfig = field(default_factory=lambda: ap.RobustFitConfig(
        max_points=400, max_refine_points=500, gauss_newton_iterations=8))

    def __post_init__(self) -> None:
        if self.min_points < self.fit.min_points:
            raise ValueError(f"min_points must be >= {self.fit.min_points} (the sphere fit's minimum), "
                             f"got {self.min_points}")
        if not (self.off_sphere_min_m > 0 and self.noise_sigmas >= 0):
            raise ValueError("off_sphere_min_m must be > 0 and noise_sigmas >= 0")
        if not 0 <= self.min_split_fraction < 1 or not 0 < self.merge_on_sphere_fraction <= 1:
            raise ValueError("min_split_fraction must be in [0, 1) and merge_on_sphere_fraction in (0, 1]")
        if self.max_parts < 1 or not 0 <= self.split_score_factor <= 1:
            raise ValueError("max_parts must be >= 1 and split_score_factor in [0, 1]")
        if self.seed_min_probability is not None and not 0 < self.seed_min_probability < 1:
            raise ValueError(f"seed_min_probability must be in (0, 1) or None, got {self.seed_min_probability}")
        if not (self.seed_max_rms_m > 0 and 0 < self.seed_disc_r <= 1 and 0 <= self.seed_max_see_through <= 1
                and 0 <= self.seed_score_factor <= 1 and 0 <= self.unconfirmed_score_factor <= 1):
            raise ValueError("seed_max_rms_m must be > 0, seed_disc_r in (0, 1], seed_max_see_through, "
                             "seed_score_factor and unconfirmed_score_factor in [0, 1]")


@dataclass(frozen=True)
class DepthGroupingResult:
    instance_map: np.ndarray  # int32 (H, W), ids 0..n-1, -1 none
    scores: dict[int, float]
    n_split: int  # parts added by splitting
    n_merged: int  # instances joined into another
    class_map: np.ndarray | None = None  # the input's, with the grown pixels APPLE (None when none was given)
    n_grown_px: int = 0  # leaves (and background) pixels that became apple
    n_seeded: int = 0  # instances found by the seed step


@dataclass
class _Part:
    ys: np.ndarray  # pixel rows (all of the part's pixels)
    xs: np.ndarray
    points: np.ndarray  # (N, 3) optical-frame points of the pixels with valid depth
    has_depth: np.ndarray  # bool, per pixel
    score: float
    fit: ap.SphereFit | None = None


def _pixel_points(ys: np.ndarray, xs: np.ndarray, depth_m: np.ndarray, rx: np.ndarray, ry: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Which of the pixels have valid depth (bool), and their (N, 3) float64 optical-frame points."""
    z = depth_m[ys, xs]
    has = np.isfinite(z) & (z > 0)
    zz = z[has].astype(np.float64)
    return has, np.stack([rx[ys[has], xs[has]] * zz, ry[ys[has], xs[has]] * zz, zz], axis=1)


def _tau_m(points: np.ndarray, fx: float, cfg: DepthGroupingConfig) -> float:
    z = float(np.median(points[:, 2]))
    return max(cfg.off_sphere_min_m, cfg.noise_sigmas * ap.d435_depth_rms_m(z, fx, cfg.fit))


def _off_sphere(points: np.ndarray, fit: ap.SphereFit) -> np.ndarray:
    return np.abs(np.linalg.norm(points - fit.centre_m, axis=1) - fit.radius_m)


def _fit(points: np.ndarray, fx: float, cfg: DepthGroupingConfig, rng: np.random.Generator) -> ap.SphereFit | None:
    """An apple-like sphere through the points, or None (too few points, degenerate, radius clamped)."""
    if points.shape[0] < cfg.min_points:
        return None
    try:
        fit = ap.fit_sphere_robust(points, fx=fx, cfg=cfg.fit, rng=rng)
    except ap.SphereFitError:
        return None
    return None if fit.radius_clamped else fit


def _largest_region(ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Bool over the given pixels: those in the largest 8-connected region of them (after a 3x3 opening)."""
    y0, x0 = int(ys.min()), int(xs.min())
    raw = np.zeros((int(ys.max()) - y0 + 1, int(xs.max()) - x0 + 1), np.uint8)
    raw[ys - y0, xs - x0] = 1
    opened = cv2.morphologyEx(raw, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    if n < 2:
        return np.zeros(ys.shape, bool)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return lab[ys - y0, xs - x0] == k


def _split(part: _Part, fx: float, cfg: DepthGroupingConfig, rng: np.random.Generator) -> list[_Part]:
    """The part as one or more apples (see the module docstring); ``part.fit`` is set when it can be fitted."""
    if part.fit is None:
        part.fit = _fit(part.points, fx, cfg, rng)
    f1 = part.fit
    n = part.points.shape[0]
    if f1 is None or n < 2 * cfg.min_points:
        return [part]
    off = _off_sphere(part.points, f1) > _tau_m(part.points, fx, cfg)
    if np.count_nonzero(off) < max(cfg.min_points, cfg.min_split_fraction * n):
        return [part]
    dy, dx = part.ys[part.has_depth], part.xs[part.has_depth]
    region = np.zeros(n, bool)
    region[off] = _largest_region(dy[off], dx[off])
    f2 = _fit(part.points[region], fx, cfg, rng) if np.count_nonzero(region) >= cfg.min_points else None
    if f2 is None or np.linalg.norm(f2.centre_m - f1.centre_m) < cfg.min_centre_gap_r * min(f1.radius_m, f2.radius_m):
        return [part]
    second = _off_sphere(part.points, f2) < _off_sphere(part.points, f1)
    # each side keeps its largest connected region; the rest (and pixels without depth) go to the nearer side
    keep = [np.zeros(n, bool), np.zeros(n, bool)]
    for side, sel in enumerate((~second, second)):
        if np.count_nonzero(sel) < cfg.min_points:
            return [part]
        keep[side][sel] = _largest_region(dy[sel], dx[sel])
        if np.count_nonzero(keep[side]) < cfg.min_points:
            return [part]
    owner = _nearest_owner(part.ys, part.xs, dy, dx, keep)
    parts = []
    for side in (0, 1):  # fitted again when needed: the pixels changed
        px = owner == side
        parts.append(_Part(part.ys[px], part.xs[px], _points_of(part, px), part.has_depth[px],
                           part.score if side == 0 else part.score * cfg.split_score_factor))
    return parts


def _points_of(part: _Part, pixel_sel: np.ndarray) -> np.ndarray:
    """The optical-frame points of the selected pixels of ``part`` (those with depth)."""
    idx = np.cumsum(part.has_depth) - 1  # pixel -> its row in part.points
    return part.points[idx[pixel_sel & part.has_depth]]


def _nearest_owner(ys: np.ndarray, xs: np.ndarray, dy: np.ndarray, dx: np.ndarray, keep: list[np.ndarray]) -> np.ndarray:
    """Side (0 or 1) of every pixel: the side whose kept depth pixels are nearest in the image."""
    y0, x0 = int(ys.min()), int(xs.min())
    shape = (int(ys.max()) - y0 + 1, int(xs.max()) - x0 + 1)
    dist = []
    for k in keep:
        img = np.ones(shape, np.uint8)
        img[dy[k] - y0, dx[k] - x0] = 0
        dist.append(cv2.distanceTransform(img, cv2.DIST_L2, 3)[ys - y0, xs - x0])
    return (dist[1] < dist[0]).astype(np.int8)


def _merge(parts: list[_Part], fx: float, cfg: DepthGroupingConfig, rng: np.random.Generator) -> int:
    """Joins parts that lie on a larger part's sphere, in place (largest first); returns how many were joined."""
    order = sorted(range(len(parts)), key=lambda i: -parts[i].ys.size)
    alive = [True] * len(parts)
    for i in order:
        if parts[i].fit is None:
            parts[i].fit = _fit(parts[i].points, fx, cfg, rng)
    n_merged = 0
    for k, a in enumerate(order):
        fa = parts[a].fit
        if not alive[a] or fa is None:
            continue
        for b in order[k + 1:]:
            pb = parts[b].points
            if not alive[b] or pb.shape[0] < cfg.fit.min_points:
                continue
            if np.linalg.norm(pb.mean(axis=0) - fa.centre_m) > cfg.merge_max_centre_r * fa.radius_m:
                continue
            if np.mean(_off_sphere(pb, fa) < _tau_m(pb, fx, cfg)) < cfg.merge_on_sphere_fraction:
                continue
            pa = parts[a]
            parts[a] = _Part(np.concatenate([pa.ys, parts[b].ys]), np.concatenate([pa.xs, parts[b].xs]),
                             np.concatenate([pa.points, pb]), np.concatenate([pa.has_depth, parts[b].has_depth]),
                             max(pa.score, parts[b].score), fa)
            alive[b] = False
            n_merged += 1
    parts[:] = [p for p, al in zip(parts, alive, strict=True) if al]
    return n_merged


def _outline_box(fit: ap.SphereFit, intr: CameraIntrinsics, shape: tuple[int, int]) -> tuple[slice, slice] | None:
    """The image box of the sphere's outline (its angular radius seen from the camera, with margin), or None."""
    c, r = fit.centre_m, fit.radius_m
    if c[2] <= r:
        return None
    fx, fy = float(intr.fx), float(intr.fy)
    half_px = 1.1 * max(fx, fy) * r / (c[2] - r)
    u, v = fx * c[0] / c[2] + float(intr.cx), fy * c[1] / c[2] + float(intr.cy)
    h, w = shape
    x0, x1 = max(0, int(u - half_px)), min(w, int(u + half_px) + 1)
    y0, y1 = max(0, int(v - half_px)), min(h, int(v + half_px) + 1)
    return None if x1 <= x0 or y1 <= y0 else (slice(y0, y1), slice(x0, x1))


def _rays(rx: np.ndarray, ry: np.ndarray, box: tuple[slice, slice], yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
    """(N, 3) float64 viewing rays (z = 1) of the given pixels of ``box``."""
    return np.stack([rx[box][yy, xx], ry[box][yy, xx], np.ones(yy.size, np.float32)], axis=1).astype(np.float64)


def _along_and_off_ray(ray: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (N, 3) rays: their lengths, the distance along each unit ray to its point nearest ``c``, and the
    distance of that point from ``c``."""
    norm = np.linalg.norm(ray, axis=1)
    unit = ray / norm[:, None]
    t = unit @ c
    return norm, t, np.linalg.norm(c - t[:, None] * unit, axis=1)


def _grow(out: np.ndarray, class_map: np.ndarray, parts: list[_Part], indices: list[int], depth_m: np.ndarray,
          intr: CameraIntrinsics, cfg: DepthGroupingConfig) -> int:
    """The grow step (module docstring) for ``parts[indices]``, largest first, in place on ``out`` (instance ids)
    and ``class_map``; returns pixels taken."""
    rx, ry = ray_grid(intr)
    fx = float(intr.fx)
    n_grown = 0
    for i in sorted(indices, key=lambda k: -parts[k].ys.size):
        fit = parts[i].fit
        box = None if fit is None else _outline_box(fit, intr, out.shape)
        if fit is None or box is None:
            continue
        c, r = fit.centre_m, fit.radius_m
        z_box, cls_box = depth_m[box], class_map[box]
        takeable = cls_box == int(PixelClass.LEAVES)
        if cfg.grow_onto_background:
            takeable |= cls_box == int(PixelClass.BACKGROUND)
        yy, xx = np.nonzero((out[box] < 0) & takeable & np.isfinite(z_box) & (z_box > 0))
        if yy.size == 0:
            continue
        ray = _rays(rx, ry, box, yy, xx)
        pts = ray * z_box[yy, xx][:, None]
        _, _, ray_to_centre = _along_and_off_ray(ray, c)
        take = (_off_sphere(pts, fit) < _tau_m(c[None, :], fx, cfg)) & (ray_to_centre <= r)
        if take.any():
            out[box][yy[take], xx[take]] = i
            class_map[box][yy[take], xx[take]] = int(PixelClass.APPLE)
            n_grown += int(np.count_nonzero(take))
    return n_grown


def _see_through_fraction(fit: ap.SphereFit, depth_m: np.ndarray, intr: CameraIntrinsics,
                          cfg: DepthGroupingConfig) -> float:
    """Of the valid depth pixels whose rays pass within ``seed_disc_r`` radii of the sphere's centre, the
    fraction seen farther than the sphere's front surface (by more than ``tau``): 0 for a solid apple, which
    nothing behind can be seen through; 1 when there are no such pixels."""
    box = _outline_box(fit, intr, depth_m.shape)
    if box is None:
        return 1.0
    c, r = fit.centre_m, fit.radius_m
    z_box = depth_m[box]
    yy, xx = np.nonzero(np.isfinite(z_box) & (z_box > 0))
    rx, ry = ray_grid(intr)
    ray = _rays(rx, ry, box, yy, xx)
    norm, t, d_perp = _along_and_off_ray(ray, c)
    inside = d_perp <= cfg.seed_disc_r * r
    if not inside.any():
        return 1.0
    front = t[inside] - np.sqrt(np.maximum(r * r - d_perp[inside] ** 2, 0.0))  # along the ray, metres
    seen = z_box[yy[inside], xx[inside]] * norm[inside]
    return float(np.mean(seen > front + _tau_m(c[None, :], float(intr.fx), cfg)))


def _seed(out: np.ndarray, class_map: np.ndarray, apple_probability: np.ndarray, depth_m: np.ndarray,
          intr: CameraIntrinsics, cfg: DepthGroupingConfig, rng: np.random.Generator) -> list[_Part]:
    """The seed step (module docstring): apples the model was unsure of, confirmed by their depth. Returns the
    new parts (fitted); ``out`` and ``class_map`` are not changed here."""
    thr = cfg.seed_min_probability
    if thr is None:
        return []
    # never a hard class: leaves, apple (in no instance) and background pixels only
    cand = ((apple_probability >= thr) & (out < 0) & (class_map != int(PixelClass.BRANCH))
            & (class_map != int(PixelClass.METAL_WIRE)))
    rows, cols = np.flatnonzero(cand.any(axis=1)), np.flatnonzero(cand.any(axis=0))
    if rows.size == 0:
        return []
    oy, ox = int(rows[0]), int(cols[0])  # the components are found in the candidates' bounding box
    crop = cand[oy:int(rows[-1]) + 1, ox:int(cols[-1]) + 1].astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(crop, connectivity=8)
    rx, ry = ray_grid(intr)
    fx = float(intr.fx)
    found: list[_Part] = []
    for k in np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= cfg.min_points).tolist():
        if k == 0:  # the pixels that are no candidate
            continue
        x0, y0, w, h = (int(v) for v in stats[k, :4])
        ys, xs = np.nonzero(labels[y0:y0 + h, x0:x0 + w] == k)
        ys, xs = ys + (y0 + oy), xs + (x0 + ox)
        has, pts = _pixel_points(ys, xs, depth_m, rx, ry)
        fit = _fit(pts, fx, cfg, rng)  # (None below min_points)
        if fit is None or fit.rms_m > cfg.seed_max_rms_m:
            continue
        if _see_through_fraction(fit, depth_m, intr, cfg) > cfg.seed_max_see_through:
            continue
        score = cfg.seed_score_factor * float(np.mean(apple_probability[ys, xs]))
        found.append(_Part(ys, xs, pts, has, score, fit))
    return found


STEP_SETS = ("split_merge", "grow_leaves", "grow_leaves_background", "all")
"""Named sets of steps, for comparisons, each adding to the one before: split and merge only; the grow step onto
leaves (as session 15 shipped it); growing onto background pixels too; and everything, with the seed step and the
scores of unconfirmed instances lowered (the default)."""


def step_set(name: str, base: DepthGroupingConfig | None = None, enabled: bool = True) -> DepthGroupingConfig:
    """``base`` (default ``DepthGroupingConfig()``) with only the steps of the named set (:data:`STEP_SETS`);
    ``enabled=False`` turns the whole grouping off (the ``--no-depth-grouping`` of the tools)."""
    base = replace(base or DepthGroupingConfig(), enabled=enabled)
    if name not in STEP_SETS:
        raise ValueError(f"depth grouping step set: expected one of {STEP_SETS}, got {name!r}")
    if name == "all":
        return base
    leaves_only = replace(base, grow_onto_background=False, seed_min_probability=None, unconfirmed_score_factor=1.0)
    if name == "grow_leaves":
        return leaves_only
    if name == "split_merge":
        return replace(leaves_only, grow_onto_leaves=False)
    return replace(leaves_only, grow_onto_background=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line options that pick the grouping (the perception service and the tools share them):
    ``--depth-grouping`` / ``--no-depth-grouping`` and ``--depth-grouping-steps``; read them back with
    :func:`config_from_args`."""
    parser.add_argument("--depth-grouping", action=argparse.BooleanOptionalAction, default=True,
                        help="regroup the model's apple instances by depth where the frame has depth (default on; "
                        "off: the model's 2D instances alone)")
    parser.add_argument("--depth-grouping-steps", choices=STEP_SETS, default="all",
                        help="which steps of the depth grouping run (default all: split, merge, grow onto leaves "
                        "and background, seed, lower the scores of unconfirmed instances; STEP_SETS)")


def config_from_args(args: argparse.Namespace) -> DepthGroupingConfig:
    """The :class:`DepthGroupingConfig` that the options of :func:`add_arguments` name."""
    return step_set(args.depth_grouping_steps, enabled=args.depth_grouping)


def depth_for_grouping(depth: np.ndarray, depth_scale_m: float, limits: DepthLimits | None = None) -> np.ndarray:
    """Raw integer depth -> float32 metres, 0 where invalid or outside ``limits`` (what :func:`regroup_with_depth`
    takes)."""
    if depth.ndim != 2 or depth.dtype.kind not in "ui":
        raise DepthGroupingError(f"depth: expected a raw integer (H, W) image, got {depth.dtype} {depth.shape}")
    z = depth_to_metres(depth, depth_scale_m)
    z[~valid_depth(z, limits or DepthLimits())] = 0.0
    return z


def check_inputs(instance_map: np.ndarray, depth_m: np.ndarray, intr: CameraIntrinsics) -> None:
    if instance_map.ndim != 2 or instance_map.dtype.kind not in "iu":
        raise DepthGroupingError(f"instance_map: expected an integer (H, W) array, got {instance_map.dtype} "
                                 f"{instance_map.shape}")
    if depth_m.shape != instance_map.shape or depth_m.dtype.kind != "f":
        raise DepthGroupingError(f"depth_m: expected float metres of shape {instance_map.shape}, got {depth_m.dtype} "
                                 f"{depth_m.shape}")
    if (intr.height, intr.width) != instance_map.shape or not intr.fx > 0:
        raise DepthGroupingError(f"intrinsics: expected {instance_map.shape[1]}x{instance_map.shape[0]} with fx > 0, "
                                 f"got {intr.width}x{intr.height}, fx {intr.fx}")


def regroup_with_depth(instance_map: np.ndarray, scores: dict[int, float], depth_m: np.ndarray,
                       intr: CameraIntrinsics, cfg: DepthGroupingConfig = DepthGroupingConfig(),
                       seed: int = 0, class_map: np.ndarray | None = None,
                       apple_probability: np.ndarray | None = None) -> DepthGroupingResult:
    """Split, merge, grow and seed apple instances by their depth (see the module docstring).

    ``instance_map``: int (H, W), -1 none; ``scores``: instance id -> score (missing ids score 1);
    ``depth_m``: float (H, W) metres, 0 or non-finite where invalid (range limits already applied);
    ``class_map``: uint8 (H, W) PixelClass, needed for the grow and seed steps (not changed: the result has a
    copy); ``apple_probability``: float (H, W), the model's p(apple), needed for the seed step.
    """
    check_inputs(instance_map, depth_m, intr)
    if class_map is not None and (class_map.shape != instance_map.shape or class_map.dtype != np.uint8):
        raise DepthGroupingError(f"class_map: expected uint8 of shape {instance_map.shape}, got {class_map.dtype} "
                                 f"{class_map.shape}")
    if apple_probability is not None and (apple_probability.shape != instance_map.shape
                                          or apple_probability.dtype.kind != "f"):
        raise DepthGroupingError(f"apple_probability: expected floats of shape {instance_map.shape}, got "
                                 f"{apple_probability.dtype} {apple_probability.shape}")
    out = np.full(instance_map.shape, -1, np.int32)
    classes = None if class_map is None else class_map.copy()
    ys_all, xs_all = np.nonzero(instance_map >= 0)
    seeding = classes is not None and apple_probability is not None and cfg.seed_min_probability is not None
    if ys_all.size == 0 and not seeding:
        return DepthGroupingResult(out, {}, 0, 0, classes)
    rng = np.random.default_rng(seed)
    rx, ry = ray_grid(intr)
    ids = instance_map[ys_all, xs_all]
    order = np.argsort(ids, kind="stable")
    ys_all, xs_all, ids = ys_all[order], xs_all[order], ids[order]
    uniq, starts = np.unique(ids, return_index=True)
    bounds = np.append(starts, ids.size)
    fx = float(intr.fx)
    parts: list[_Part] = []
    n_split = 0
    for k, iid in enumerate(uniq.tolist()):
        ys, xs = ys_all[bounds[k]:bounds[k + 1]], xs_all[bounds[k]:bounds[k + 1]]
        has, pts = _pixel_points(ys, xs, depth_m, rx, ry)
        todo = [_Part(ys, xs, pts, has, float(scores.get(int(iid), 1.0)))]
        done: list[_Part] = []
        while todo:
            p = todo.pop(0)
            split = _split(p, fx, cfg, rng) if len(done) + len(todo) + 1 < cfg.max_parts else [p]
            if len(split) == 1:
                done.append(p)
            else:
                n_split += 1
                done.append(split[0])
                todo.append(split[1])
        parts.extend(done)
    n_merged = _merge(parts, fx, cfg, rng)  # fits every part, which the grow step uses
    new_scores: dict[int, float] = {}
    for i, p in enumerate(parts):
        out[p.ys, p.xs] = i
        new_scores[i] = p.score * (1.0 if p.fit is not None else cfg.unconfirmed_score_factor)
    n_grown = n_seeded = 0
    if classes is not None and cfg.grow_onto_leaves:
        n_grown = _grow(out, classes, parts, list(range(len(parts))), depth_m, intr, cfg)
    if seeding and classes is not None and apple_probability is not None:
        seeds = _seed(out, classes, apple_probability, depth_m, intr, cfg, rng)
        first = len(parts)
        for i, p in enumerate(seeds, start=first):
            out[p.ys, p.xs] = i
            classes[p.ys, p.xs] = int(PixelClass.APPLE)
            new_scores[i] = p.score
        parts.extend(seeds)
        n_seeded = len(seeds)
        if cfg.grow_onto_leaves:
            n_grown += _grow(out, classes, parts, list(range(first, len(parts))), depth_m, intr, cfg)
    return DepthGroupingResult(out, new_scores, n_split, n_merged, classes, n_grown, n_seeded)


def regroup_frame(class_map: np.ndarray, instance_map: np.ndarray, scores: dict[int, float], depth: np.ndarray,
                  depth_scale_m: float, intr: CameraIntrinsics, cfg: DepthGroupingConfig = DepthGroupingConfig(),
                  limits: DepthLimits | None = None, seed: int = 0,
                  apple_probability: np.ndarray | None = None) -> DepthGroupingResult:
    """:func:`regroup_with_depth` on what a frame or a dataset sample carries: a raw integer depth image (range
    ``limits`` applied) and the class map, so the result's ``class_map`` is always set."""
    return regroup_with_depth(instance_map, scores, depth_for_grouping(depth, depth_scale_m, limits), intr, cfg,
                              seed=seed, class_map=class_map, apple_probability=apple_probability)


__all__ = ["STEP_SETS", "DepthGroupingConfig", "DepthGroupingError", "DepthGroupingResult", "add_arguments",
           "check_inputs", "config_from_args", "depth_for_grouping", "regroup_frame", "regroup_with_depth", "step_set"]
