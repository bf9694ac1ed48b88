"""The scene update as a pure function: an RGB-D frame and its segmentation in, clouds and apples out.

``run_scene_update(frame, segmentation, config)`` does the thesis's mask creation, points
projection and point-cloud segmentation (sections 5.2.4-5.2.6), with per-stage timings. Before the
masks, the model's apple instances are regrouped by depth (``depth_grouping.py``: split, merge, grow, seed). It
never touches zenoh; ``service.py`` is the thin shell around it and ``bench/perception.py``
calls it in-process.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from pomona.common import frames
from pomona.common.messages import (
    AppleDetection,
    CameraIntrinsics,
    LabeledPointCloud,
    LabelImage,
    PixelClass,
    RgbdFrame,
)
from pomona.services.perception import apples as ap
from pomona.services.perception.deproject import (
    DepthLimits,
    deproject_depth,
    voxel_downsample,
)
from pomona.services.perception.depth_grouping import DepthGroupingConfig, regroup_frame
from pomona.services.perception.masks import SceneMasks, Segmentation, build_masks

CAMERA_FRAME = "camera_color_optical_frame"
WORLD_FRAME = "world"


class BadFrameError(ValueError):
    """A frame (or a segmentation of it) that the scene update cannot use; says what was expected."""


@dataclass(frozen=True)
class PerceptionConfig:
    apple_erosion_px: int = 2  # the thesis ran with 0; 2 drops the silhouette pixels whose depth is unreliable
    min_apple_pixels: int = 30
    min_apple_points: int = 12  # valid-depth points needed to estimate an apple
    voxel_m: float = 0.005
    depth: DepthLimits = field(default_factory=DepthLimits)
    method: str = ap.ROBUST  # which estimate goes into the queue: robust | thesis_baseline
    compare_methods: bool = True  # also compute the other method (cheap) for benchmarks and logs
    robust: ap.RobustFitConfig = field(default_factory=ap.RobustFitConfig)
    baseline: ap.BaselineConfig = field(default_factory=ap.BaselineConfig)
    petiole: ap.PetioleConfig = field(default_factory=ap.PetioleConfig)
    # implausible fits (too few points or depth, large residual, clamped radius, low confidence) are not queued
    plausibility: ap.PlausibilityConfig = field(default_factory=ap.PlausibilityConfig)
    queue_order: str = "nearest"
    label_stride: int = 2  # the dashboard label image is subsampled by this factor
    # leaves and background pixels are deprojected on a grid of this stride (a 5 mm voxel spans
    # 6+ pixels beyond 0.5 m, so the cloud barely changes); wires, branches and apples: every pixel
    soft_pixel_stride: int = 2
    camera_clouds: bool = False  # also keep per-class clouds in the optical frame
    # a camera sees only the front surface of a branch: each branch point is also extruded this far
    # along its viewing ray (in steps of ``hard_shadow_step_m``), so the planner gets the branch's body
    # and not a paper-thin shell (0 = off, the thesis). Wires (2 mm) and apples are not extruded.
    hard_shadow_m: float = 0.02
    hard_shadow_step_m: float = 0.01
    # hard points within a detected apple's fitted radius + this of its centre are the apple's own surface
    # mislabelled (see run_scene_update) and are dropped before the extrusion; < 0 = off (keep them all)
    apple_surface_clear_m: float = 0.005
    # clouds to build; the background (sky, grass, far trees) is left out by default as in the
    # thesis (the planner ignores it; the label image still carries it)
    cloud_classes: tuple[PixelClass, ...] = (PixelClass.LEAVES, PixelClass.APPLE, PixelClass.BRANCH,
                                             PixelClass.METAL_WIRE)
    # the model's apple instances regrouped by depth before the masks are built (not in oracle mode)
    depth_grouping: DepthGroupingConfig = field(default_factory=DepthGroupingConfig)

    def __post_init__(self) -> None:
        if not (self.hard_shadow_m >= 0 and self.hard_shadow_step_m > 0):
            raise ValueError(f"hard_shadow_m must be >= 0 and hard_shadow_step_m > 0, got {self.hard_shadow_m}, "
                             f"{self.hard_shadow_step_m}")
        if self.method not in ap.METHODS:
            raise ValueError(f"method must be one of {ap.METHODS}, got {self.method!r}")
        if self.queue_order not in ap.QUEUE_ORDERS:
            raise ValueError(f"queue_order must be one of {ap.QUEUE_ORDERS}, got {self.queue_order!r}")
        if self.apple_erosion_px < 0 or self.label_stride < 1 or self.soft_pixel_stride < 1:
            raise ValueError("apple_erosion_px must be >= 0, label_stride and soft_pixel_stride >= 1")


@dataclass(frozen=True)
class AppleEstimate:
    """Both estimates of one apple (the queued detection uses ``config.method``)."""

    instance_id: int
    fits_world: dict[str, ap.SphereFit]  # method -> fit with the centre in world
    n_points: int
    segmentation_confidence: float
    rejected: str | None = None  # why the plausibility check kept it out of the queue (None: queued)


@dataclass
class SceneUpdate:
    frame_seq: int
    stamp_ns: int
    clouds_world: dict[PixelClass, LabeledPointCloud]
    clouds_camera: dict[PixelClass, LabeledPointCloud]
    detections: list[AppleDetection]  # in queue order (plausible estimates only)
    estimates: list[AppleEstimate]  # every fitted apple, rejected ones too (``AppleEstimate.rejected``)
    labels: LabelImage
    masks: SceneMasks
    tool_pose_world: np.ndarray  # T_world_tool at capture
    timings_ms: dict[str, float] = field(default_factory=dict)
    skipped_apples: dict[int, str] = field(default_factory=dict)  # instance id -> why
    # the segmentation the masks were built from: the input's, with the apple instances regrouped by depth
    # when ``depth_grouping`` ran (the estimates' instance ids are its ids)
    segmentation: Segmentation | None = None

    def points_per_class(self) -> dict[str, int]:
        return {c.name.lower(): int(self.clouds_world[c].xyz_m.shape[0]) for c in self.clouds_world}


# --------------------------------------------------------------------------- frames and validation

@lru_cache(maxsize=1)
def camera_to_tool_transform() -> np.ndarray:
    """T_camera_tool: camera_color_optical_frame to tool_frame, from the robot model's FK.

    Both frames hang off the gripper, so the transform is the same at every joint
    configuration; it is computed once at the ``home`` pose.
    """
    from pomona.common.robot import CAMERA_OPTICAL_FRAME, TOOL_FRAME, Gen3Lite

    robot = Gen3Lite()
    fk = robot.fk_all(robot.named_pose("home"))
    t = frames.invert(fk[CAMERA_OPTICAL_FRAME]) @ fk[TOOL_FRAME]
    return frames.make_transform(frames.orthonormalize(t[:3, :3]), t[:3, 3])


def validate_frame(frame: RgbdFrame, seg: Segmentation | None = None) -> np.ndarray:
    """Check a frame (and its segmentation); returns T_world_camera. Raises :class:`BadFrameError`."""
    intr = frame.intrinsics
    if intr is None:
        raise BadFrameError("frame has no intrinsics")
    h, w = intr.height, intr.width
    if frame.color.shape != (h, w, 3) or frame.color.dtype != np.uint8:
        raise BadFrameError(f"color must be uint8 {(h, w, 3)} as the intrinsics say, got {frame.color.dtype} {frame.color.shape}")
    if frame.depth.shape != (h, w) or frame.depth.dtype != np.uint16:
        raise BadFrameError(f"depth must be uint16 {(h, w)} as the intrinsics say, got {frame.depth.dtype} {frame.depth.shape}")
    vals = (intr.fx, intr.fy, intr.cx, intr.cy, frame.depth_scale_m)
    if not all(math.isfinite(float(v)) for v in vals) or intr.fx <= 0 or intr.fy <= 0:
        raise BadFrameError(f"intrinsics and depth scale must be finite and positive, got fx, fy, cx, cy, scale = {vals}")
    if not np.any(frame.depth):
        raise BadFrameError("depth is zero everywhere (no valid depth in the frame)")
    if frame.camera_pose_world is None:
        raise BadFrameError("frame has no camera_pose_world (the camera pose at capture is needed for world clouds)")
    pose = frame.camera_pose_world
    if not (np.all(np.isfinite(pose.position_m)) and np.all(np.isfinite(pose.quaternion_xyzw))):
        raise BadFrameError("camera_pose_world has NaN or inf")
    try:
        t_world_cam = frames.pose_to_matrix(pose)
    except frames.FrameError as exc:
        raise BadFrameError(f"camera_pose_world: {exc}") from exc
    if seg is not None and seg.shape != (h, w):
        raise BadFrameError(f"segmentation is {seg.shape}, the frame is {(h, w)}")
    return t_world_cam


# --------------------------------------------------------------------------- the pipeline

def extrude_along_rays(xyz_cam: np.ndarray, group: np.ndarray, group_id: int, depth_m: float,
                       step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Append copies of the points of ``group_id`` pushed back along their viewing rays (optical
    frame: the ray of a point is its own direction from the camera origin) by ``step_m``, 2 ``step_m``,
    ... up to ``depth_m``. Returns the points and groups with the copies after the originals."""
    n_steps = int(np.floor(depth_m / step_m + 1e-9)) if depth_m > 0 else 0
    sel = np.flatnonzero(group == group_id)
    if n_steps == 0 or sel.size == 0:
        return xyz_cam, group
    p = xyz_cam[sel].astype(np.float32)
    rng_m = np.linalg.norm(p, axis=1, keepdims=True)
    unit = p / np.maximum(rng_m, np.float32(1e-6))
    extra = [p + unit * np.float32(step_m * k) for k in range(1, n_steps + 1)]
    xyz = np.concatenate([xyz_cam.astype(np.float32, copy=False), *extra])
    grp = np.concatenate([group, np.full(sel.size * n_steps, group_id, dtype=group.dtype)])
    return xyz, grp


@lru_cache(maxsize=4)
def _stride_grid(h: int, w: int, stride: int) -> np.ndarray:
    g = np.zeros((h, w), dtype=bool)
    g[::stride, ::stride] = True
    g.setflags(write=False)
    return g


def _cloud(frame: RgbdFrame, frame_id: str, xyz: np.ndarray, cls: PixelClass, inst: np.ndarray) -> LabeledPointCloud:
    return LabeledPointCloud(
        stamp_ns=frame.stamp_ns, seq=frame.seq, frame_id=frame_id, xyz_m=np.ascontiguousarray(xyz, dtype=np.float32),
        class_id=np.full(xyz.shape[0], int(cls), dtype=np.uint8), instance_id=inst.astype(np.int32),
    )


def label_image(frame: RgbdFrame, seg: Segmentation, stride: int) -> LabelImage:
    cm = seg.class_map[::stride, ::stride]
    im = seg.instance_map[::stride, ::stride]
    inst = np.where(im >= 0, np.minimum(im.astype(np.int64) + 1, 65535), 0).astype(np.uint16)
    return LabelImage(stamp_ns=frame.stamp_ns, seq=frame.seq, class_id=np.ascontiguousarray(cm),
                      instance_id=np.ascontiguousarray(inst))


def estimate_apple(points_cam: np.ndarray, t_world_cam: np.ndarray, tool_origin_cam: np.ndarray, fx: float,
                   cfg: PerceptionConfig, methods: tuple[str, ...], rng: np.random.Generator) -> dict[str, ap.SphereFit]:
    """Fit the asked methods on one apple's optical-frame points; fits come back with world centres."""
    out: dict[str, ap.SphereFit] = {}
    for method in methods:
        if method == ap.ROBUST:
            fit = ap.fit_sphere_robust(points_cam, fx=fx, cfg=cfg.robust, rng=rng)
        else:
            fit = ap.fit_thesis_baseline(points_cam, tool_origin_cam, cfg.baseline)
        centre_w = t_world_cam[:3, :3] @ fit.centre_m + t_world_cam[:3, 3]
        out[method] = ap.SphereFit(centre_w, fit.radius_m, fit.n_points, fit.n_inliers, fit.rms_m, fit.method,
                                   fit.radius_clamped)
    return out


def _on_fitted_apples(xyz_cam: np.ndarray, grp: np.ndarray, detections: list[AppleDetection],
                      t_cam_world: np.ndarray, clear_m: float) -> np.ndarray:
    """Mask of the hard (branch, wire) points within a detected apple's radius + ``clear_m`` of its centre."""
    hard = np.flatnonzero((grp == int(PixelClass.BRANCH)) | (grp == int(PixelClass.METAL_WIRE)))
    out = np.zeros(grp.shape, dtype=bool)
    if clear_m < 0 or hard.size == 0 or not detections:
        return out
    centres_cam = frames.transform_points(t_cam_world, np.stack([d.centre_world_m for d in detections]))
    p = xyz_cam[hard].astype(np.float64)
    near = np.zeros(hard.size, dtype=bool)
    for c, det in zip(centres_cam, detections, strict=True):
        near |= np.sum((p - c) ** 2, axis=1) <= (det.radius_m + clear_m) ** 2
    out[hard[near]] = True
    return out


def regroup_segmentation(seg: Segmentation, frame: RgbdFrame, intr: CameraIntrinsics,
                         cfg: PerceptionConfig) -> Segmentation:
    """``seg`` with its apple instances regrouped by the frame's depth (``depth_grouping``; the pixels an apple
    grew over or was seeded from are APPLE in its class map). ``intr``: the frame's intrinsics."""
    g = regroup_frame(seg.class_map, seg.instance_map, seg.instance_scores or {}, frame.depth, frame.depth_scale_m,
                      intr, cfg.depth_grouping, cfg.depth, seed=cfg.robust.seed + frame.seq,
                      apple_probability=seg.apple_probability)
    return dataclasses.replace(seg, class_map=g.class_map, instance_map=g.instance_map, instance_scores=g.scores)


def run_scene_update(frame: RgbdFrame, seg: Segmentation, cfg: PerceptionConfig = PerceptionConfig(),
                     *, detection_method_label: str | None = None) -> SceneUpdate:
    """Masks, clouds and apples of one frame. Raises :class:`BadFrameError` for an unusable frame.

    ``detection_method_label`` overrides ``AppleDetection.method`` (the oracle mode passes
    ``"oracle+robust"`` and so on, so its detections are never mistaken for the model's).
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    t_world_cam = validate_frame(frame, seg)
    intr = frame.intrinsics
    if intr is None:  # validate_frame checked it; this narrows the type
        raise BadFrameError("frame has no intrinsics")
    if cfg.depth_grouping.enabled and seg.source != "oracle":  # the oracle's instances are exact
        seg = regroup_segmentation(seg, frame, intr, cfg)
        t_g = time.perf_counter()
        timings["depth_grouping"] = 1e3 * (t_g - t0)
        t0 = t_g
    masks = build_masks(seg, apple_erosion_px=cfg.apple_erosion_px, min_apple_pixels=cfg.min_apple_pixels)
    t1 = time.perf_counter()
    timings["masks"] = 1e3 * (t1 - t0)

    # ---- deprojection: every labelled pixel with valid depth, once
    h, w = intr.height, intr.width
    # group of each pixel: its class (for the cloud classes), n_base + k for apple k, -1 = not projected
    # (eroded apple rims, apple pixels without id, classes not asked for, soft pixels off the stride grid)
    n_base = len(PixelClass)
    lut = np.full(256, -1, dtype=np.int32)
    for cls in cfg.cloud_classes:
        if cls is not PixelClass.APPLE:
            lut[int(cls)] = int(cls)
    group = lut[seg.class_map].ravel()
    if cfg.soft_pixel_stride > 1:
        off_grid = ~_stride_grid(h, w, cfg.soft_pixel_stride).ravel()
        soft = (group == int(PixelClass.LEAVES)) | (group == int(PixelClass.BACKGROUND))
        group[soft & off_grid] = -1
    for k, am in enumerate(masks.apples):
        group[am.flat_indices()] = n_base + k
    xyz_cam, idx = deproject_depth(frame.depth, frame.depth_scale_m, (group >= 0).reshape(h, w), intr, cfg.depth)
    grp = group[idx]

    # ---- apples: fit on the full-resolution optical-frame points of each eroded mask
    ta = time.perf_counter()
    t_cam_tool = camera_to_tool_transform()
    t_world_tool = t_world_cam @ t_cam_tool
    tool_origin_cam = t_cam_tool[:3, 3]
    tool_origin_world = t_world_tool[:3, 3]
    methods = (cfg.method, *(m for m in ap.METHODS if m != cfg.method)) if cfg.compare_methods else (cfg.method,)
    rng = np.random.default_rng(cfg.robust.seed + frame.seq)
    apple_pts = np.flatnonzero(grp >= n_base)
    order = apple_pts[np.argsort(grp[apple_pts], kind="stable")]
    grp_sorted = grp[order]
    estimates: list[AppleEstimate] = []
    detections: list[AppleDetection] = []
    skipped: dict[int, str] = {iid: "mask eroded below min_apple_pixels" for iid in masks.dropped_instances}
    cam_pos_world = t_world_cam[:3, 3]
    for k, am in enumerate(masks.apples):
        lo, hi = np.searchsorted(grp_sorted, [n_base + k, n_base + k + 1])
        pts = xyz_cam[order[lo:hi]]
        if pts.shape[0] < cfg.min_apple_points:
            skipped[am.instance_id] = f"{pts.shape[0]} valid-depth points, need {cfg.min_apple_points}"
            continue
        try:
            fits = estimate_apple(pts, t_world_cam, tool_origin_cam, float(intr.fx), cfg, methods, rng)
        except ap.SphereFitError as exc:
            skipped[am.instance_id] = str(exc)
            continue
        fit = fits[cfg.method]
        conf = am.confidence * (fit.inlier_fraction if fit.method == ap.ROBUST else 1.0)
        why = ap.implausibility(fit, conf, cfg.plausibility, mask_px=int(np.count_nonzero(am.crop)))
        estimates.append(AppleEstimate(am.instance_id, fits, int(pts.shape[0]), am.confidence, why))
        if why is not None:
            skipped[am.instance_id] = why
            continue
        centre = fit.centre_m
        detections.append(AppleDetection(
            apple_id=am.instance_id,
            centre_world_m=np.asarray(centre, dtype=np.float64),
            orientation_world_xyzw=ap.grasp_orientation(tool_origin_world, centre),
            radius_m=float(fit.radius_m),
            distance_to_camera_m=float(np.linalg.norm(centre - cam_pos_world)),
            confidence=float(np.clip(conf, 0.0, 1.0)),
            n_points=int(pts.shape[0]),
            method=detection_method_label or fit.method,
            petiole_length_m=cfg.petiole.length_m,
            petiole_radius_m=cfg.petiole.radius_m,
        ))
    detections = ap.order_detections(detections, cfg.queue_order)
    # hard labels on the surface of a fitted apple are that apple (a branch cannot pass through it): the
    # model labels about 2 % of apple pixels as branch, and their points, pushed back along the ray, put
    # hard voxels around and inside the apple that block every approach to it
    t_cam_world = frames.invert(t_world_cam)
    keep = ~_on_fitted_apples(xyz_cam, grp, detections, t_cam_world, cfg.apple_surface_clear_m)
    t_apples = time.perf_counter() - ta
    timings["apples"] = 1e3 * t_apples

    xyz_cloud, grp_cloud = extrude_along_rays(xyz_cam[keep], grp[keep], int(PixelClass.BRANCH), cfg.hard_shadow_m,
                                              cfg.hard_shadow_step_m)
    xyz_world = xyz_cloud @ t_world_cam[:3, :3].T.astype(np.float32) + t_world_cam[:3, 3].astype(np.float32)
    t2 = time.perf_counter()

    # ---- per-class clouds, voxel-downsampled in world (camera clouds: the same voxels mapped back)
    vox = voxel_downsample(xyz_world, cfg.voxel_m, grp_cloud)
    inst_of_group = np.array([-1] * n_base + [am.instance_id for am in masks.apples], dtype=np.int64)
    cls_of_group = np.array(list(range(n_base)) + [int(PixelClass.APPLE)] * len(masks.apples), dtype=np.int64)
    v_cls = cls_of_group[vox.group]
    v_inst = inst_of_group[vox.group]
    clouds_world: dict[PixelClass, LabeledPointCloud] = {}
    clouds_camera: dict[PixelClass, LabeledPointCloud] = {}
    for cls in PixelClass:  # a class left out of cfg.cloud_classes gets an empty cloud
        sel = v_cls == int(cls)
        clouds_world[cls] = _cloud(frame, WORLD_FRAME, vox.xyz[sel], cls, v_inst[sel])
        if cfg.camera_clouds:
            xyz_c = vox.xyz[sel].astype(np.float64) @ t_cam_world[:3, :3].T + t_cam_world[:3, 3]
            clouds_camera[cls] = _cloud(frame, CAMERA_FRAME, xyz_c, cls, v_inst[sel])
    t3 = time.perf_counter()
    timings["deprojection"] = 1e3 * (t3 - t1 - t_apples)
    timings["deprojection_points"] = 1e3 * (t2 - t1 - t_apples)

    t4 = time.perf_counter()
    labels = label_image(frame, seg, cfg.label_stride)
    timings["labels"] = 1e3 * (time.perf_counter() - t4)
    return SceneUpdate(frame.seq, frame.stamp_ns, clouds_world, clouds_camera, detections, estimates, labels,
                       masks, t_world_tool, timings, skipped, seg)
