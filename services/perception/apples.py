"""Apple centre, radius and grasp orientation from an apple's points, and the detection queue.

Two centre/radius estimators, compared on the same points by ``pomona bench perception``:

* ``robust`` (:func:`fit_sphere_robust`): RANSAC over 4-point algebraic spheres (hypotheses
  outside the plausible radius range, or with the centre in front of the surface, are
  rejected), then geometric least squares (Gauss-Newton on point-to-sphere distances) over
  the inliers, re-trimmed once; a radius outside ``[r_min, r_max]`` is clamped and the
  centre refitted with that radius fixed.
* ``thesis_baseline`` (:func:`fit_thesis_baseline`): the thesis's section 5.2.6 method, kept
  as it was: the mean of the points, shifted by a fixed distance (``shift_point``) along the
  direction from the tool_frame origin to that mean, and the radius as the mean of the
  smallest 20 % of the distances from the shifted centre to the points.

Grasp orientation: :func:`grasp_orientation_thesis_literal` is the thesis's
``calculate_grasping_orientation`` followed by its two extra rotations; :func:`grasp_orientation`
(on the wire) is that frame turned 180 deg about its x axis so that z is the approach direction.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from pomona.common import frames
from pomona.common.messages import AppleDetection

ROBUST = "robust"
THESIS_BASELINE = "thesis_baseline"
METHODS = (ROBUST, THESIS_BASELINE)


class SphereFitError(ValueError):
    """The points do not support a sphere fit (too few, degenerate); carries the point count."""

    def __init__(self, message: str, n_points: int) -> None:
        self.n_points = n_points
        super().__init__(f"{message} ({n_points} points)")


@dataclass(frozen=True)
class SphereFit:
    centre_m: np.ndarray  # (3,) in the frame of the input points
    radius_m: float
    n_points: int
    n_inliers: int
    rms_m: float  # RMS point-to-sphere distance over the inliers
    method: str
    radius_clamped: bool = False

    @property
    def inlier_fraction(self) -> float:
        return self.n_inliers / self.n_points if self.n_points else 0.0


@dataclass(frozen=True)
class RobustFitConfig:
    radius_range_m: tuple[float, float] = (0.025, 0.06)
    ransac_iterations: int = 64
    max_points: int = 800  # points used by RANSAC scoring (a seeded random subset)
    max_refine_points: int = 3000  # points used by the least-squares refinement (a seeded random subset)
    inlier_threshold_min_m: float = 0.003
    noise_sigmas: float = 2.5  # inlier threshold = max(min, sigmas * D435 depth RMS at the median depth)
    gauss_newton_iterations: int = 15
    min_points: int = 12
    # D435 depth error model RMS = z^2 * subpixel / (fx * baseline)
    d435_subpixel: float = 0.08
    d435_baseline_m: float = 0.050
    seed: int = 0
    compiled: bool = True  # the numba loops of sphere_kernel; False: their numpy references (the same fits)

    def __post_init__(self) -> None:
        lo, hi = self.radius_range_m
        if not 0 < lo < hi:
            raise ValueError(f"radius_range_m must be 0 < lo < hi, got {self.radius_range_m}")


@dataclass(frozen=True)
class BaselineConfig:
    # The thesis tuned shift_point by hand and does not give the value. 0.027 m = (2/3) * 0.04 m:
    # the mean of the points of a sphere of radius r seen from afar lies 2r/3 in front of its centre.
    shift_m: float = 0.027
    radius_fraction: float = 0.2


# --------------------------------------------------------------------------- sphere fits

def fit_sphere_algebraic(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Linear least squares ``|p|^2 = 2 c.p + (r^2 - |c|^2)``; returns (centre, radius)."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 4:
        raise SphereFitError("an algebraic sphere needs at least 4 points", p.shape[0])
    mu = p.mean(axis=0)
    q = p - mu  # centred for conditioning
    a = np.concatenate([2.0 * q, np.ones((q.shape[0], 1))], axis=1)
    b = (q * q).sum(axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not r2 > 0:
        raise SphereFitError("degenerate algebraic sphere (r^2 <= 0)", p.shape[0])
    return c + mu, float(math.sqrt(r2))


def _spheres_from_quads(p: np.ndarray, quads: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched exact spheres through 4 points each: returns (centres K x 3, radii K, ok K)."""
    p0 = p[quads[:, 0]]
    a = 2.0 * (p[quads[:, 1:]] - p0[:, None, :])  # K x 3 x 3
    b = (p[quads[:, 1:]] ** 2).sum(-1) - (p0 ** 2).sum(-1)[:, None]  # K x 3
    det = np.linalg.det(a)
    ok = np.abs(det) > 1e-12
    a_safe = np.where(ok[:, None, None], a, np.eye(3)[None])
    c = np.linalg.solve(a_safe, b[..., None])[..., 0]
    r = np.linalg.norm(c - p0, axis=1)
    return c, r, ok


def _inlier_counts_reference(p: np.ndarray, centres: np.ndarray, radii: np.ndarray, tau: float) -> np.ndarray:
    """Points of ``p`` within ``tau`` of each sphere's surface, in numpy (``sphere_kernel.inlier_counts``'s reference)."""
    diff = p[None, :, :] - centres[:, None, :]
    return (np.abs(np.sqrt(np.einsum("kni,kni->kn", diff, diff)) - radii[:, None]) < tau).sum(axis=1)


def _gauss_newton(p: np.ndarray, c: np.ndarray, r: float | None, iters: int, compiled: bool = True
                  ) -> tuple[np.ndarray, float]:
    """Minimise sum (|p - c| - r)^2 over c (and r unless fixed): the compiled kernel
    (``sphere_kernel.gauss_newton_sphere``), the same steps as :func:`_gauss_newton_reference`, which runs
    instead when ``compiled`` is False."""
    from pomona.services.perception.sphere_kernel import gauss_newton_sphere

    if not compiled:
        return _gauss_newton_reference(p, c, r, iters)

    centre, radius = gauss_newton_sphere(np.ascontiguousarray(p, dtype=np.float64), np.asarray(c, np.float64),
                                         0.0 if r is None else float(r), r is not None, int(iters))
    return centre, float(radius)


def _gauss_newton_reference(p: np.ndarray, c: np.ndarray, r: float | None, iters: int) -> tuple[np.ndarray, float]:
    """Minimise sum (|p - c| - r)^2 over c (and r unless fixed), normal equations (4x4 or 3x3), in numpy:
    the reference that the compiled kernel is tested against."""
    c = c.astype(np.float64).copy()
    fixed_r = r is not None
    rr = float(r) if r is not None else float(np.linalg.norm(p - c, axis=1).mean())
    n = p.shape[0]
    for _ in range(iters):
        d = p - c
        dist = np.maximum(np.sqrt(np.einsum("ni,ni->n", d, d)), 1e-9)
        res = dist - rr
        jac = np.empty((n, 3 if fixed_r else 4))
        jac[:, :3] = -d / dist[:, None]  # d res / d c
        if not fixed_r:
            jac[:, 3] = -1.0
        jtj = jac.T @ jac
        try:
            step = np.linalg.solve(jtj + 1e-12 * np.eye(jtj.shape[0]), -(jac.T @ res))
        except np.linalg.LinAlgError:
            break
        c += step[:3]
        if not fixed_r:
            rr += float(step[3])
        if float(np.abs(step).max()) < 1e-7:
            break
    return c, rr


def d435_depth_rms_m(z_m: float, fx: float, cfg: RobustFitConfig) -> float:
    return z_m * z_m * cfg.d435_subpixel / (fx * cfg.d435_baseline_m)


def fit_sphere_robust(points_cam: np.ndarray, *, fx: float = 615.0, cfg: RobustFitConfig = RobustFitConfig(),
                      rng: np.random.Generator | None = None) -> SphereFit:
    """Robust sphere fit of an apple's points in the camera optical frame (camera at the origin)."""
    p = np.asarray(points_cam, dtype=np.float64)
    n = p.shape[0]
    if n < cfg.min_points:
        raise SphereFitError(f"a robust sphere fit needs at least {cfg.min_points} points", n)
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    n_all = n
    if n > cfg.max_refine_points:  # a close apple has 10k+ points; a seeded subset fits as well
        p = p[rng.choice(n, cfg.max_refine_points, replace=False)]
        n = p.shape[0]
    lo, hi = cfg.radius_range_m
    dist_cam = np.linalg.norm(p, axis=1)
    med_range = float(np.median(dist_cam))
    tau = max(cfg.inlier_threshold_min_m, cfg.noise_sigmas * d435_depth_rms_m(float(np.median(p[:, 2])), fx, cfg))

    sub = p if n <= cfg.max_points else p[rng.choice(n, cfg.max_points, replace=False)]
    m = sub.shape[0]
    quads = rng.integers(0, m, size=(cfg.ransac_iterations, 4))  # repeated points give det 0: rejected
    centres, radii, ok = _spheres_from_quads(sub, quads)
    # plausible: radius in range (with slack for noisy minimal samples), centre behind the surface
    ok &= (radii > 0.8 * lo) & (radii < 1.25 * hi)
    ok &= np.linalg.norm(centres, axis=1) > med_range
    best_c: np.ndarray | None = None
    best_r = 0.0
    if ok.any():
        from pomona.services.perception.sphere_kernel import inlier_counts

        cand = np.flatnonzero(ok)
        count = inlier_counts if cfg.compiled else _inlier_counts_reference
        scores = count(np.ascontiguousarray(sub), np.ascontiguousarray(centres[cand]),
                       np.ascontiguousarray(radii[cand]), float(tau))
        k = int(cand[int(np.argmax(scores))])
        best_c, best_r = centres[k], float(radii[k])
    if best_c is None:
        # no plausible minimal sample (very small or flat patch): start from the algebraic fit
        # of all points, or failing that, the mean pushed back by a mid-range radius
        try:
            best_c, best_r = fit_sphere_algebraic(p)
        except SphereFitError:
            best_c, best_r = None, 0.0
        if best_c is None or not lo * 0.5 < best_r < hi * 2:
            mean = p.mean(axis=0)
            best_r = 0.5 * (lo + hi)
            best_c = mean + best_r * mean / np.linalg.norm(mean)

    c, r = best_c, best_r
    pr = p
    inl = np.zeros(pr.shape[0], dtype=bool)
    for _ in range(2):  # trim, refit, trim again with the refined sphere
        inl = np.abs(np.linalg.norm(pr - c, axis=1) - r) < tau
        if inl.sum() < cfg.min_points:
            inl = np.ones(pr.shape[0], dtype=bool)
        c, r = _gauss_newton(pr[inl], c, None, cfg.gauss_newton_iterations, cfg.compiled)
    clamped = False
    if not lo <= r <= hi or not math.isfinite(r):
        r = float(np.clip(r, lo, hi)) if math.isfinite(r) else 0.5 * (lo + hi)
        c, _ = _gauss_newton(pr[inl], c, r, cfg.gauss_newton_iterations, cfg.compiled)
        clamped = True
    if not np.all(np.isfinite(c)):
        raise SphereFitError("robust sphere fit diverged", n)
    inl = np.abs(np.linalg.norm(p - c, axis=1) - r) < tau
    res = np.linalg.norm(p[inl] - c, axis=1) - r if inl.any() else np.array([0.0])
    n_inliers = round(int(inl.sum()) * n_all / n)  # scaled back to all points when subsampled
    return SphereFit(c, float(r), n_all, n_inliers, float(np.sqrt(np.mean(res**2))), ROBUST, clamped)


def fit_thesis_baseline(points: np.ndarray, tool_origin: np.ndarray, cfg: BaselineConfig = BaselineConfig()) -> SphereFit:
    """The thesis's estimate. ``points`` and ``tool_origin`` in the same frame (the thesis: world)."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    if n < 1:
        raise SphereFitError("the thesis baseline needs at least one point", n)
    mean = p.mean(axis=0)
    direction = mean - np.asarray(tool_origin, dtype=np.float64)
    norm = float(np.linalg.norm(direction))
    if norm < 1e-9:
        raise SphereFitError("apple mean coincides with the tool_frame origin", n)
    centre = shift_point(mean, direction / norm, cfg.shift_m)
    d = np.sort(np.linalg.norm(p - centre, axis=1))
    k = max(1, math.ceil(cfg.radius_fraction * n))
    radius = float(d[:k].mean())
    res = d - radius
    return SphereFit(centre, radius, n, n, float(np.sqrt(np.mean(res**2))), THESIS_BASELINE)


def shift_point(point: np.ndarray, unit_direction: np.ndarray, shift_m: float) -> np.ndarray:
    """The thesis's ``shift_point``: move ``point`` by ``shift_m`` along ``unit_direction``."""
    return np.asarray(point, dtype=np.float64) + shift_m * np.asarray(unit_direction, dtype=np.float64)


# --------------------------------------------------------------------------- plausibility

@dataclass(frozen=True)
class PlausibilityConfig:
    """Which fitted apples may enter the queue; the others are skipped with the reason.

    A detection that matches no real apple (a leaf or a branch knot taken for an apple, a
    fragment, two apples merged into one mask) makes the planner plan towards nothing, so it is
    rejected before it is queued when

    * fewer than ``min_points`` valid-depth points support it, or they cover less than
      ``min_depth_fraction`` of its (eroded) mask: most of the mask has no depth (an apple
      nearer than the D435's minimum range), so the few points there belong to something else;
    * (robust fit) the RMS point-to-sphere residual over the inliers exceeds ``max_rms_m``,
      or less than ``min_inlier_fraction`` of the points lie on the sphere;
    * (robust fit) the radius had to be clamped into the plausible range, i.e. the points
      do not look like an apple of 25-60 mm (``reject_clamped_radius``);
    * the radius lies outside ``radius_range_m`` (any method);
    * the detection's confidence (segmentation score x inlier fraction) is below
      ``min_confidence``.

    ``enabled=False`` queues every fitted apple (the behaviour before this filter).

    Defaults chosen 2026-12-13 on the model's estimates of twin validation seeds 10120-10149 (100
    estimates; not training or held-out seeds): of the 22 estimates more than 10 mm from every
    true apple centre, a clamped radius, fewer than 150 points, confidence < 0.2 or < 50 %
    inliers rejected 21, and none of the 57 within 2 mm of a true centre (5 of those at 2-5 mm).
    ``min_depth_fraction``: the true apples there had valid depth on >= 35 % of their eroded mask;
    an apple too near for depth had 1.5 % (its 387 points were another apple's).
    ``max_rms_m`` (4 mm, 1.5x the D435's depth RMS at 1 m) did not trigger there; it is a bound
    for noisier depth.
    """

    enabled: bool = True
    min_points: int = 150
    min_depth_fraction: float = 0.2
    max_rms_m: float = 0.004
    min_inlier_fraction: float = 0.5
    reject_clamped_radius: bool = True
    radius_range_m: tuple[float, float] = (0.025, 0.06)
    min_confidence: float = 0.2

    def __post_init__(self) -> None:
        lo, hi = self.radius_range_m
        if not 0 < lo < hi:
            raise ValueError(f"radius_range_m must be 0 < lo < hi, got {self.radius_range_m}")
        if self.min_points < 1 or self.max_rms_m <= 0:
            raise ValueError(f"min_points must be >= 1 and max_rms_m > 0, got {self.min_points}, {self.max_rms_m}")
        fractions = (self.min_inlier_fraction, self.min_confidence, self.min_depth_fraction)
        if not all(0.0 <= f <= 1.0 for f in fractions):
            raise ValueError(f"min_inlier_fraction, min_confidence and min_depth_fraction must be in [0, 1], got "
                             f"{fractions}")


def implausibility(fit: SphereFit, confidence: float, cfg: PlausibilityConfig = PlausibilityConfig(),
                   mask_px: int | None = None) -> str | None:
    """Why ``fit`` (with its detection ``confidence``, from a mask of ``mask_px`` pixels) must not
    be queued, or None if it may.

    The reason reads ``"implausible <check>: <detail>"``, ``<check>`` one of points, depth, rms,
    inliers, clamped, radius, confidence (the first check that failed).
    """
    if not cfg.enabled:
        return None
    if fit.n_points < cfg.min_points:
        return f"implausible points: {fit.n_points} points, need {cfg.min_points}"
    if mask_px is not None and mask_px > 0 and fit.n_points < cfg.min_depth_fraction * mask_px:
        return (f"implausible depth: {fit.n_points} valid-depth points on a {mask_px}-pixel mask "
                f"(< {100 * cfg.min_depth_fraction:.0f} %)")
    if fit.method == ROBUST:
        if fit.rms_m > cfg.max_rms_m:
            return f"implausible rms: sphere-fit RMS {1e3 * fit.rms_m:.1f} mm > {1e3 * cfg.max_rms_m:.1f} mm"
        if fit.inlier_fraction < cfg.min_inlier_fraction:
            return f"implausible inliers: {100 * fit.inlier_fraction:.0f} % inliers < {100 * cfg.min_inlier_fraction:.0f} %"
        if cfg.reject_clamped_radius and fit.radius_clamped:
            return f"implausible clamped: radius clamped to {1e3 * fit.radius_m:.1f} mm (points are not an apple-sized sphere)"
    lo, hi = cfg.radius_range_m
    if not lo <= fit.radius_m <= hi:
        return f"implausible radius: radius {1e3 * fit.radius_m:.1f} mm outside [{1e3 * lo:.0f}, {1e3 * hi:.0f}] mm"
    if confidence < cfg.min_confidence:
        return f"implausible confidence: confidence {confidence:.2f} < {cfg.min_confidence:.2f}"
    return None


# --------------------------------------------------------------------------- orientation

# (x, y, z, w): the thesis's [0, 0, 1, 0] and [sqrt2/2, 0, 0, sqrt2/2] are written (w, x, y, z)
_ROT_Y_180 = np.array([0.0, 1.0, 0.0, 0.0])
_ROT_Z_90 = np.array([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)])
_ROT_X_180 = np.array([1.0, 0.0, 0.0, 0.0])


def _canonical(q_xyzw: np.ndarray) -> np.ndarray:
    q = q_xyzw / np.linalg.norm(q_xyzw)
    return -q if q[3] < 0 else q


def grasp_orientation_thesis_literal(tool_origin_world: np.ndarray, apple_centre_world: np.ndarray,
                                     parallel_eps: float = 1e-9) -> np.ndarray:
    """The thesis's ``calculate_grasping_orientation`` and extra rotations, literally; (x, y, z, w).

    ``v = (ap - tf) / |ap - tf|``; ``Quat`` = the rotation taking world z onto ``v`` (axis
    ``z x v``, angle ``acos(z . v)``), then ``Quat * [0, 0, 1, 0] * [sqrt2/2, 0, 0, sqrt2/2]``
    (w, x, y, z): 180 deg about the current y, then 90 deg about the current z. The thesis's
    axis ``z x v`` is normalised here (its printed formula omits that, and repeats the k
    component - a typo). NOTE: the 180 deg about y flips z, so this frame's z axis is ``-v``
    (from the apple back to the tool); see :func:`grasp_orientation`.
    Degenerate case ``v`` parallel to world z (``z x v`` vanishes): ``v = +z`` gives the
    identity as the first rotation; ``v = -z`` gives 180 deg about world x (a horizontal axis;
    x is chosen so the result is deterministic).
    """
    tf = np.asarray(tool_origin_world, dtype=np.float64)
    apc = np.asarray(apple_centre_world, dtype=np.float64)
    d = apc - tf
    norm = float(np.linalg.norm(d))
    if not np.all(np.isfinite(d)) or norm < 1e-9:
        raise ValueError(f"apple centre {apc} must be finite and distinct from the tool_frame origin {tf}")
    v = d / norm
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s = float(np.linalg.norm(axis))
    cos_a = float(np.clip(z @ v, -1.0, 1.0))
    if s < parallel_eps:
        q = np.array([0.0, 0.0, 0.0, 1.0]) if cos_a > 0 else np.array([1.0, 0.0, 0.0, 0.0])
    else:
        alpha = math.acos(cos_a)
        q = np.append(math.sin(alpha / 2) * axis / s, math.cos(alpha / 2))
    q = frames.quat_multiply_xyzw(frames.quat_multiply_xyzw(_canonical(q), _ROT_Y_180), _ROT_Z_90)
    return _canonical(q)


def grasp_orientation(tool_origin_world: np.ndarray, apple_centre_world: np.ndarray) -> np.ndarray:
    """The grasp orientation on the wire, (x, y, z, w): z along the approach, from the tool_frame at
    capture towards the apple centre, as the issue and ``AppleDetection`` ask (tool_frame's z
    is the gripper's approach axis).

    It is :func:`grasp_orientation_thesis_literal` right-multiplied by 180 deg about its x
    axis: x (tool_frame's finger-closing axis) is the thesis's; y and z are flipped so that z
    points at the apple instead of back at the tool.
    """
    q = grasp_orientation_thesis_literal(tool_origin_world, apple_centre_world)
    return _canonical(frames.quat_multiply_xyzw(q, _ROT_X_180))


# --------------------------------------------------------------------------- petiole and queue

@dataclass(frozen=True)
class PetioleConfig:
    """A vertical collision cylinder from the top of each apple sphere upward (thesis fig. 5.14)."""

    length_m: float = 0.03  # real petioles are 2-4 cm
    radius_m: float = 0.004  # 1.5-2 mm thick, padded for the planner


def petiole_segment_world(centre_world_m: np.ndarray, radius_m: float, cfg: PetioleConfig = PetioleConfig()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Bottom and top points of the petiole cylinder's axis (world, z up)."""
    bottom = np.asarray(centre_world_m, dtype=np.float64) + np.array([0.0, 0.0, radius_m])
    return bottom, bottom + np.array([0.0, 0.0, cfg.length_m])


QUEUE_ORDERS = ("nearest", "lowest", "confidence", "detection")


def order_detections(apples: list[AppleDetection], order: str) -> list[AppleDetection]:
    if order == "nearest":
        return sorted(apples, key=lambda a: (a.distance_to_camera_m, a.apple_id))
    if order == "lowest":
        return sorted(apples, key=lambda a: (float(a.centre_world_m[2]), a.apple_id))
    if order == "confidence":
        return sorted(apples, key=lambda a: (-a.confidence, a.apple_id))
    if order == "detection":
        return list(apples)
    raise ValueError(f"queue order must be one of {QUEUE_ORDERS}, got {order!r}")


class AppleQueue:
    """The thesis's apple queue: replaced on every scene update, popped by ``apple_pose``."""

    def __init__(self, order: str = "nearest") -> None:
        if order not in QUEUE_ORDERS:
            raise ValueError(f"queue order must be one of {QUEUE_ORDERS}, got {order!r}")
        self.order = order
        self._lock = threading.Lock()
        self._items: list[AppleDetection] = []

    def replace(self, apples: list[AppleDetection]) -> None:
        ordered = order_detections(apples, self.order)
        with self._lock:
            self._items = ordered

    def pop(self) -> tuple[AppleDetection | None, int]:
        """The next detection (or None) and how many remain after it."""
        with self._lock:
            if not self._items:
                return None, 0
            return self._items.pop(0), len(self._items)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
