"""Training augmentations, as the thesis lists them, applied consistently to image and labels.

hsv, fliplr, flipud, rotation (degrees), scale, translate, shear, perspective, mosaic, mixup and
copy-paste (names and meaning as in the thesis's Optuna space, table 6.1), and one of ours:
``apple_hue``, apple instances recoloured green-yellow (:func:`recolour_apples`). Every transform takes
and returns ``(rgb uint8 HxWx3, class_map uint8 HxW, instance_map int32 HxW)``; geometric ones
warp the labels with nearest-neighbour sampling and the same matrix, so labels stay aligned.

* mixup blends two images (ratio ~ Beta(8, 8)); the labels are those of the first image, except
  that apple/branch/wire pixels of the second image that fall on leaves/background of the first
  take the second's label (both objects are visible in the blend);
* copy-paste copies apple instances (pixels and labels) from a donor image onto the image at a
  random shift, as new instances on top.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from pomona.common.messages import PixelClass

Triple = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class AugmentConfig:
    hsv_h: float = 0.015
    hsv_s: float = 0.5
    hsv_v: float = 0.4
    degrees: float = 10.0
    translate: float = 0.1
    scale: float = 0.3
    shear: float = 2.0
    perspective: float = 0.0003
    flipud: float = 0.05
    fliplr: float = 0.5
    mosaic: float = 0.3
    mixup: float = 0.1
    copy_paste: float = 0.3
    apple_hue: float = 0.0  # probability that an apple instance is recoloured to a green-yellow hue

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> AugmentConfig:
        return cls(**{k: float(v) for k, v in d.items() if k in cls.__dataclass_fields__})


NO_AUGMENT = AugmentConfig(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def augment_hsv(rgb: np.ndarray, rng: np.random.Generator, h: float, s: float, v: float) -> np.ndarray:
    if h == 0 and s == 0 and v == 0:
        return rgb
    gains = rng.uniform(-1, 1, 3) * np.array([h, s, v]) + 1.0
    hue, sat, val = cv2.split(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV))
    x = np.arange(256, dtype=np.float64)
    lut_h = ((x * gains[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * gains[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * gains[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


APPLE_HUE_RANGE = (28, 46)
"""OpenCV hue units (degrees / 2): yellow-green to green, where the twin's green apples lie (about 30-45)."""


def recolour_apples(rgb: np.ndarray, inst: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
    """Each apple instance, with probability ``p``, gets one new hue from :data:`APPLE_HUE_RANGE` (its
    saturation and shading kept; its mask grown by 1 px so that no red rim is left). Labels are unchanged.

    On twin validation frames the semantic map missed mostly green apples (30 of its 38 misses), which are
    about a quarter of the apples: this gives the network more of them (docs/BENCHMARKS.md, Perception)."""
    if p <= 0:
        return rgb
    ids = np.unique(inst[inst >= 0])
    chosen = ids[rng.random(ids.size) < p]
    if chosen.size == 0:
        return rgb
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    kernel = np.ones((3, 3), np.uint8)
    changed = np.zeros(inst.shape, bool)
    for i in chosen.tolist():
        m = cv2.dilate((inst == i).astype(np.uint8), kernel).astype(bool)
        hsv[..., 0][m] = int(rng.integers(APPLE_HUE_RANGE[0], APPLE_HUE_RANGE[1] + 1))
        changed |= m
    out = rgb.copy()  # only the recoloured pixels: the HSV round trip is not exact in uint8
    out[changed] = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[changed]
    return out


def flip(t: Triple, axis: int) -> Triple:
    return tuple(np.ascontiguousarray(np.flip(a, axis=axis)) for a in t)  # type: ignore[return-value]


def random_homography(rng: np.random.Generator, size_hw: tuple[int, int], cfg: AugmentConfig) -> np.ndarray:
    """YOLO-style random perspective: centre, perspective, rotation+scale, shear, translation."""
    h, w = size_hw
    c = np.eye(3)
    c[0, 2], c[1, 2] = -w / 2, -h / 2
    p = np.eye(3)
    p[2, 0] = rng.uniform(-cfg.perspective, cfg.perspective)
    p[2, 1] = rng.uniform(-cfg.perspective, cfg.perspective)
    r = np.eye(3)
    angle = rng.uniform(-cfg.degrees, cfg.degrees)
    scale = rng.uniform(1 - cfg.scale, 1 + cfg.scale)
    r[:2] = cv2.getRotationMatrix2D((0, 0), angle, scale)
    sh = np.eye(3)
    sh[0, 1] = math.tan(math.radians(rng.uniform(-cfg.shear, cfg.shear)))
    sh[1, 0] = math.tan(math.radians(rng.uniform(-cfg.shear, cfg.shear)))
    t = np.eye(3)
    t[0, 2] = rng.uniform(0.5 - cfg.translate, 0.5 + cfg.translate) * w
    t[1, 2] = rng.uniform(0.5 - cfg.translate, 0.5 + cfg.translate) * h
    return t @ sh @ r @ p @ c


def warp(t: Triple, m: np.ndarray) -> Triple:
    rgb, cls, inst = t
    h, w = cls.shape
    border = cv2.BORDER_REFLECT_101
    rgb2 = cv2.warpPerspective(rgb, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=border)
    cls2 = cv2.warpPerspective(cls, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=border)
    inst2 = cv2.warpPerspective(inst.astype(np.float32), m, (w, h), flags=cv2.INTER_NEAREST, borderMode=border)
    inst2 = inst2.astype(np.int32)
    # reflected borders can duplicate an apple: the copies keep the id, which is acceptable for a
    # centroid target only if they touch; drop instance ids on pixels the class map does not call apple
    inst2[cls2 != int(PixelClass.APPLE)] = -1
    return rgb2, cls2, inst2


def random_crop(t: Triple, size_hw: tuple[int, int], rng: np.random.Generator) -> Triple:
    h, w = size_hw
    H, W = t[1].shape
    if h > H or w > W:
        pad = ((0, max(0, h - H)), (0, max(0, w - W)))
        t = (np.pad(t[0], (*pad, (0, 0)), mode="reflect"), np.pad(t[1], pad, mode="reflect"),
             np.pad(t[2], pad, mode="reflect"))
        H, W = t[1].shape
    y = int(rng.integers(0, H - h + 1))
    x = int(rng.integers(0, W - w + 1))
    return tuple(np.ascontiguousarray(a[y: y + h, x: x + w]) for a in t)  # type: ignore[return-value]


def _offset_instances(inst: np.ndarray, base: int) -> np.ndarray:
    return np.where(inst >= 0, inst + base, -1).astype(np.int32)


def mosaic(parts: list[Triple], size_hw: tuple[int, int], rng: np.random.Generator) -> Triple:
    """Four samples, each cropped to one quadrant around a random centre."""
    h, w = size_hw
    cy = int(rng.uniform(0.25, 0.75) * h)
    cx = int(rng.uniform(0.25, 0.75) * w)
    rgb = np.zeros((h, w, 3), np.uint8)
    cls = np.zeros((h, w), np.uint8)
    inst = np.full((h, w), -1, np.int32)
    boxes = [(0, cy, 0, cx), (0, cy, cx, w), (cy, h, 0, cx), (cy, h, cx, w)]
    base = 0
    for part, (y0, y1, x0, x1) in zip(parts, boxes, strict=True):
        if y1 <= y0 or x1 <= x0:
            continue
        pr, pc, pi = random_crop(part, (y1 - y0, x1 - x0), rng)
        rgb[y0:y1, x0:x1] = pr
        cls[y0:y1, x0:x1] = pc
        inst[y0:y1, x0:x1] = _offset_instances(pi, base)
        base += int(pi.max(initial=-1)) + 1
    return rgb, cls, inst


def mixup(a: Triple, b: Triple, rng: np.random.Generator) -> Triple:
    ratio = float(rng.beta(8.0, 8.0))
    rgb = (a[0].astype(np.float32) * ratio + b[0].astype(np.float32) * (1 - ratio)).round().astype(np.uint8)
    cls = a[1].copy()
    inst = a[2].copy()
    fg_b = np.isin(b[1], [int(PixelClass.APPLE), int(PixelClass.BRANCH), int(PixelClass.METAL_WIRE)])
    bg_a = np.isin(a[1], [int(PixelClass.LEAVES), int(PixelClass.BACKGROUND)])
    take = fg_b & bg_a
    cls[take] = b[1][take]
    base = int(a[2].max(initial=-1)) + 1
    inst[take] = _offset_instances(b[2], base)[take]
    inst[cls != int(PixelClass.APPLE)] = -1
    return rgb, cls, inst


def copy_paste(t: Triple, donor: Triple, rng: np.random.Generator, max_instances: int = 3) -> Triple:
    rgb, cls, inst = (t[0].copy(), t[1].copy(), t[2].copy())
    ids = np.unique(donor[2])
    ids = ids[ids >= 0]
    if ids.size == 0:
        return rgb, cls, inst
    chosen = rng.choice(ids, size=min(max_instances, ids.size), replace=False)
    h, w = cls.shape
    base = int(inst.max(initial=-1)) + 1
    for k, i in enumerate(chosen):
        m = donor[2] == i
        ys, xs = np.nonzero(m)
        dy = int(rng.integers(-ys.min(), h - ys.max()))
        dx = int(rng.integers(-xs.min(), w - xs.max()))
        ty, tx = ys + dy, xs + dx
        ok = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < w)
        rgb[ty[ok], tx[ok]] = donor[0][ys[ok], xs[ok]]
        cls[ty[ok], tx[ok]] = int(PixelClass.APPLE)
        inst[ty[ok], tx[ok]] = base + k
    return rgb, cls, inst


class Augmenter:
    """Draws one augmented training crop of ``size_hw`` from a sample and random others."""

    def __init__(self, cfg: AugmentConfig, size_hw: tuple[int, int], seed: int = 0) -> None:
        self.cfg = cfg
        self.size_hw = size_hw
        self.rng = np.random.default_rng(seed)

    def __call__(self, sample: Triple, draw_other: Callable[[], Triple]) -> Triple:
        cfg, rng = self.cfg, self.rng
        # crop a bit larger than the output so the warp has context, then crop to size
        if rng.random() < cfg.mosaic:
            t = mosaic([sample, draw_other(), draw_other(), draw_other()], self.size_hw, rng)
        else:
            t = random_crop(sample, self.size_hw, rng)
        if rng.random() < cfg.copy_paste:
            t = copy_paste(t, random_crop(draw_other(), self.size_hw, rng), rng)
        if rng.random() < cfg.mixup:
            t = mixup(t, random_crop(draw_other(), self.size_hw, rng), rng)
        if any((cfg.degrees, cfg.translate, cfg.scale, cfg.shear, cfg.perspective)):
            t = warp(t, random_homography(rng, self.size_hw, cfg))
        if rng.random() < cfg.fliplr:
            t = flip(t, 1)
        if rng.random() < cfg.flipud:
            t = flip(t, 0)
        rgb = recolour_apples(t[0], t[2], rng, cfg.apple_hue)
        rgb = augment_hsv(rgb, rng, cfg.hsv_h, cfg.hsv_s, cfg.hsv_v)
        return rgb, t[1], t[2]
