"""Masks from a segmentation: one eroded mask per apple instance, and branch, wire, background
and leaves masks (leaves = every pixel that carries none of the other labels, as in the thesis).

Pure numpy/OpenCV. The input is a :class:`Segmentation` (class map, apple instance map and an
optional per-pixel confidence); the model's ``SegmentationResult`` and the oracle both convert
to it with :func:`as_segmentation`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from pomona.common.messages import PixelClass


class SegmentationError(ValueError):
    """A segmentation that does not fit the frame (shape, dtype, class values)."""


@dataclass(frozen=True)
class Segmentation:
    """Per-pixel labels of one image.

    ``class_map``: uint8 HxW of :class:`PixelClass` values. ``instance_map``: int32 HxW, the
    apple instance id of each pixel, -1 for none. ``confidence``: float32 HxW in [0, 1] or None.
    ``source``: ``"model"`` or ``"oracle"``.
    """

    class_map: np.ndarray
    instance_map: np.ndarray
    confidence: np.ndarray | None = None
    source: str = "model"
    instance_scores: dict[int, float] | None = None  # the model's score per apple instance, if it gives one
    apple_probability: np.ndarray | None = None  # float32 HxW, the model's p(apple) before its threshold, if given

    def __post_init__(self) -> None:
        cm, im = self.class_map, self.instance_map
        if cm.ndim != 2 or cm.dtype != np.uint8:
            raise SegmentationError(f"class_map must be uint8 HxW, got {cm.dtype} {cm.shape}")
        if im.shape != cm.shape or im.dtype.kind not in "iu":
            raise SegmentationError(f"instance_map must be an integer array of shape {cm.shape}, got {im.dtype} {im.shape}")
        if cm.size and int(cm.max()) > max(PixelClass):
            raise SegmentationError(f"class_map values must be PixelClass (0..{max(PixelClass)}), max is {int(cm.max())}")
        if self.confidence is not None and self.confidence.shape != cm.shape:
            raise SegmentationError(f"confidence must have shape {cm.shape}, got {self.confidence.shape}")
        if self.apple_probability is not None and self.apple_probability.shape != cm.shape:
            raise SegmentationError(f"apple_probability must have shape {cm.shape}, got {self.apple_probability.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.class_map.shape[0]), int(self.class_map.shape[1]))


def as_segmentation(result: Any, source: str = "model") -> Segmentation:
    """Adapt anything with ``class_map``, ``instance_map`` and (optionally) ``confidence``."""
    for name in ("class_map", "instance_map"):
        if not hasattr(result, name):
            raise SegmentationError(f"a segmentation result needs a {name!r} attribute; {type(result).__name__} has none")
    conf = getattr(result, "confidence", None)
    p_apple = getattr(result, "apple_probability", None)
    scores = None
    instances = getattr(result, "instances", None)
    if instances:  # infer.InstanceMask(id, mask, score)
        scores = {int(inst.id): float(inst.score) for inst in instances if hasattr(inst, "id") and hasattr(inst, "score")}
    return Segmentation(
        class_map=np.asarray(result.class_map, dtype=np.uint8),
        instance_map=np.asarray(result.instance_map).astype(np.int32, copy=False),
        confidence=None if conf is None else np.asarray(conf, dtype=np.float32),
        source=source,
        instance_scores=scores or None,
        apple_probability=None if p_apple is None else np.asarray(p_apple, dtype=np.float32),
    )


@dataclass(frozen=True)
class AppleMask:
    """One apple's eroded mask, kept as its bounding-box crop (``crop`` covers rows y0:y1, cols x0:x1)."""

    instance_id: int
    crop: np.ndarray  # bool (y1 - y0, x1 - x0), after erosion
    y0: int
    x0: int
    image_shape: tuple[int, int]
    n_pixels_before_erosion: int
    confidence: float  # the model's instance score, else the mean pixel confidence (1.0 without either)

    @property
    def mask(self) -> np.ndarray:
        """The full-image bool mask (built on demand)."""
        out = np.zeros(self.image_shape, dtype=bool)
        out[self.y0:self.y0 + self.crop.shape[0], self.x0:self.x0 + self.crop.shape[1]] = self.crop
        return out

    def flat_indices(self) -> np.ndarray:
        """Indices ``v * W + u`` of the mask's pixels."""
        ys, xs = np.nonzero(self.crop)
        return (ys + self.y0) * self.image_shape[1] + (xs + self.x0)


@dataclass(frozen=True)
class SceneMasks:
    """The thesis's masks: one per apple (eroded), and branch, wire, background and leaves.

    The class masks are computed from ``class_map`` when asked for (the pipeline reads the
    class map directly and never needs them as images).
    """

    apples: list[AppleMask]
    class_map: np.ndarray
    dropped_instances: list[int] = field(default_factory=list)  # eroded away or too small

    @property
    def branch(self) -> np.ndarray:
        return self.class_map == PixelClass.BRANCH

    @property
    def metal_wire(self) -> np.ndarray:
        return self.class_map == PixelClass.METAL_WIRE

    @property
    def background(self) -> np.ndarray:
        return self.class_map == PixelClass.BACKGROUND

    @property
    def leaves(self) -> np.ndarray:
        """Every pixel with none of the other labels (apple pixels without an instance are not leaves)."""
        return self.class_map == PixelClass.LEAVES

    def class_mask(self, cls: PixelClass) -> np.ndarray:
        if cls is PixelClass.APPLE:
            out = np.zeros(self.class_map.shape, dtype=bool)
            for a in self.apples:
                out[a.y0:a.y0 + a.crop.shape[0], a.x0:a.x0 + a.crop.shape[1]] |= a.crop
            return out
        return self.class_map == cls


def erode_mask(mask: np.ndarray, pixels: int) -> np.ndarray:
    """Shrink a bool mask by ``pixels`` (a disc of that radius); 0 returns a copy."""
    if pixels < 0:
        raise ValueError(f"erosion must be >= 0 pixels, got {pixels}")
    if pixels == 0:
        return mask.copy()
    k = 2 * pixels + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    # BORDER_REPLICATE: the image border is not an apple edge, so it does not erode; the
    # erosion removes the silhouette pixels, whose depth is unreliable (the thesis's reason).
    out = cv2.erode(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE)
    return out.astype(bool)


def build_masks(seg: Segmentation, *, apple_erosion_px: int = 2, min_apple_pixels: int = 30) -> SceneMasks:
    """Build the thesis's masks from a segmentation.

    Apple pixels without an instance id (-1) are dropped from the apples (they cannot be
    fitted as a sphere) and are not counted as leaves either. An instance whose eroded mask has
    fewer than ``min_apple_pixels`` pixels is listed in ``dropped_instances``.
    """
    cm, im = seg.class_map, seg.instance_map
    h, w = cm.shape
    apple_px = cm == PixelClass.APPLE
    ids_img = np.where(apple_px, im, -1)
    apples: list[AppleMask] = []
    dropped: list[int] = []
    valid = ids_img >= 0
    if valid.any():
        ys, xs = np.nonzero(valid)
        ids = ids_img[ys, xs]
        order = np.argsort(ids, kind="stable")
        ids, ys, xs = ids[order], ys[order], xs[order]
        uniq, starts = np.unique(ids, return_index=True)
        ends = np.append(starts[1:], ids.size)
        pad = apple_erosion_px + 1
        for iid, s, e in zip(uniq.tolist(), starts.tolist(), ends.tolist(), strict=True):
            yy, xx = ys[s:e], xs[s:e]
            y0, y1 = max(int(yy.min()) - pad, 0), min(int(yy.max()) + pad + 1, h)
            x0, x1 = max(int(xx.min()) - pad, 0), min(int(xx.max()) + pad + 1, w)
            crop = np.zeros((y1 - y0, x1 - x0), dtype=bool)
            crop[yy - y0, xx - x0] = True
            # the crop is padded with empty pixels except where it meets the image border
            eroded = erode_mask(crop, apple_erosion_px)
            if int(eroded.sum()) < min_apple_pixels:
                dropped.append(int(iid))
                continue
            if seg.instance_scores is not None and int(iid) in seg.instance_scores:
                conf = seg.instance_scores[int(iid)]
            else:
                conf = 1.0 if seg.confidence is None else float(seg.confidence[yy, xx].mean())
            apples.append(AppleMask(int(iid), eroded, y0, x0, (h, w), e - s, conf))
    return SceneMasks(apples, cm, dropped)
