"""Segmentation metrics: per-class IoU and COCO-style mask AP (AP50, AP50-95).

How the numbers are defined (the contract of ``metrics.json``):

* **IoU** of class c = sum over images of |pred_c ∩ gt_c| / sum of |pred_c ∪ gt_c| (dataset-level,
  not a mean of per-image IoUs), with pred_c the thresholded class map.
* **Mask AP** per class follows COCO: predictions of all images are sorted by score; at each IoU
  threshold t in {0.50, 0.55, ..., 0.95} a prediction is a true positive if it matches a still
  unmatched ground-truth mask of its image with mask IoU >= t (best IoU first); precision is
  made monotone and sampled at 101 recall points; AP50-95 is the mean over the 10 thresholds.
  A class with no ground truth in the dataset has AP = null and is left out of means.
* **What an "instance" is**: for APPLE, the model's apple instances and the labelled apple
  instances. Branches, wires and background are "stuff" without instance labels in the twin, so
  for them every 8-connected component of the class mask (predicted or labelled) is one
  instance; predicted components score the mean confidence of their pixels. Components smaller
  than ``min_area_px`` (default 10 px) are dropped on both sides. So a wire occluded by leaves
  counts as several segments, each of which must be found.
* **apple_instance_ap50**: AP at IoU 0.5 over apple instances (= the APPLE class's mask_ap50).
  **apple_touching_ap50**: the same restricted to labelled apples that touch another labelled
  apple (8-neighbourhood); predictions that match (IoU >= 0.5) a non-touching apple are ignored,
  neither true nor false positives.
* **apple_ap50_by_area**: apple AP50 by visible size, COCO's ranges (``AREA_RANGES_PX``: small under
  32x32 px, medium up to 96x96, large above): labelled apples outside the range are ignored, and so are
  predictions outside it that match no labelled apple of the range.
* ``mean_mask_ap50_95`` (the HPO objective, as in the thesis) is the mean over APPLE, BRANCH,
  METAL_WIRE and BACKGROUND of mask AP50-95.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from pomona.common.messages import PixelClass

IOU_THRESHOLDS = np.round(np.arange(0.5, 0.951, 0.05), 2)
AP_CLASSES = (PixelClass.APPLE, PixelClass.BRANCH, PixelClass.METAL_WIRE, PixelClass.BACKGROUND)
MIN_AREA_PX = 10
# COCO's object sizes (visible pixels, at the image's own resolution): small < 32^2 <= medium < 96^2 <= large
AREA_RANGES_PX = {"small": (0, 32 ** 2), "medium": (32 ** 2, 96 ** 2), "large": (96 ** 2, 1 << 62)}


def iou_matrix(pred_labels: np.ndarray, n_pred: int, gt_labels: np.ndarray, n_gt: int) -> np.ndarray:
    """IoU between every predicted and every ground-truth mask, given as label maps (-1 = none).

    Both label maps hold non-overlapping masks 0..n-1; returns (n_pred, n_gt) float64.
    """
    if n_pred == 0 or n_gt == 0:
        return np.zeros((n_pred, n_gt))
    p = pred_labels.ravel().astype(np.int64)
    g = gt_labels.ravel().astype(np.int64)
    both = (p >= 0) & (g >= 0)
    inter = np.bincount(p[both] * n_gt + g[both], minlength=n_pred * n_gt).reshape(n_pred, n_gt)
    area_p = np.bincount(p[p >= 0], minlength=n_pred)[:n_pred]
    area_g = np.bincount(g[g >= 0], minlength=n_gt)[:n_gt]
    union = area_p[:, None] + area_g[None, :] - inter
    return inter / np.maximum(union, 1)


def components(mask: np.ndarray, min_area_px: int = MIN_AREA_PX) -> tuple[np.ndarray, int]:
    """8-connected components of a bool mask as a label map (-1 none), small ones dropped."""
    n, lab_cv, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    lab = np.asarray(lab_cv, np.int32)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_px
    new = np.full(n, -1, np.int32)
    new[keep] = np.arange(int(keep.sum()))
    return new[lab], int(keep.sum())


def compact_labels(labels: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """Renumber a label map's ids >= 0 to 0..n-1; returns (map, n, original ids)."""
    ids = np.unique(labels)
    ids = ids[ids >= 0]
    lut_in = np.searchsorted(ids, labels.clip(min=0))
    out = np.where(labels >= 0, lut_in, -1).astype(np.int32)
    return out, len(ids), ids


def touching_instances(labels: np.ndarray) -> np.ndarray:
    """Bool per instance (0..n-1): does it touch a different instance in its 8-neighbourhood?"""
    n = int(labels.max(initial=-1)) + 1
    touch = np.zeros(n, bool)
    if n < 2:
        return touch
    h, w = labels.shape
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        if dx >= 0:
            a = labels[0: h - dy, 0: w - dx]
            b = labels[dy: h, dx: w]
        else:
            a = labels[0: h - dy, 1: w]
            b = labels[dy: h, 0: w - 1]
        sel = (a >= 0) & (b >= 0) & (a != b)
        touch[a[sel]] = True
        touch[b[sel]] = True
    return touch


def average_precision(tp: np.ndarray, scores: np.ndarray, n_gt: int) -> float:
    """COCO 101-point interpolated AP of detections (tp: bool, scores) against n_gt positives."""
    if n_gt == 0:
        return float("nan")
    if tp.size == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(np.float64)
    ctp = np.cumsum(tp)
    cfp = np.cumsum(1.0 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    rec_points = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(recall, rec_points, side="left")
    q = np.where(idx < len(precision), precision[np.minimum(idx, len(precision) - 1)], 0.0)
    return float(q.mean())


def match_image(iou: np.ndarray, scores: np.ndarray, threshold: float,
                gt_ignore: np.ndarray | None = None,
                pred_ignore: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Greedy COCO matching in one image. Returns (tp bool, ignored bool) per prediction.

    ``pred_ignore``: predictions left out when they match no real ground truth (COCO's rule for
    detections outside an area range)."""
    n_pred, n_gt = iou.shape
    tp = np.zeros(n_pred, bool)
    ignored = np.zeros(n_pred, bool)
    if gt_ignore is None:
        gt_ignore = np.zeros(n_gt, bool)
    matched = np.zeros(n_gt, bool)
    for i in np.argsort(-scores, kind="stable"):
        # best still-unmatched real GT at >= threshold; an ignored GT only absorbs the prediction
        cand = np.flatnonzero(~matched & ~gt_ignore & (iou[i] >= threshold))
        if cand.size:
            j = cand[np.argmax(iou[i, cand])]
            matched[j] = True
            tp[i] = True
        elif np.any(gt_ignore & (iou[i] >= threshold)):
            ignored[i] = True
    if pred_ignore is not None:
        ignored |= ~tp & pred_ignore
    return tp, ignored


@dataclass
class _ClassAP:
    scores: list[np.ndarray] = field(default_factory=list)
    tp: list[np.ndarray] = field(default_factory=list)  # each (n_pred, n_thresholds)
    ignored: list[np.ndarray] = field(default_factory=list)
    n_gt: int = 0

    def add(self, iou: np.ndarray, scores: np.ndarray, gt_ignore: np.ndarray | None = None,
            thresholds: np.ndarray = IOU_THRESHOLDS, pred_ignore: np.ndarray | None = None) -> None:
        tps, igs = [], []
        for t in thresholds:
            tp, ig = match_image(iou, scores, float(t), gt_ignore, pred_ignore)
            tps.append(tp)
            igs.append(ig)
        self.scores.append(np.asarray(scores, np.float64))
        self.tp.append(np.stack(tps, 1) if tps else np.zeros((len(scores), 0), bool))
        self.ignored.append(np.stack(igs, 1) if igs else np.zeros((len(scores), 0), bool))
        self.n_gt += int(iou.shape[1] - (0 if gt_ignore is None else int(gt_ignore.sum())))

    def ap_per_threshold(self, n_thr: int) -> np.ndarray:
        if self.n_gt == 0:
            return np.full(n_thr, np.nan)
        scores = np.concatenate(self.scores) if self.scores else np.zeros(0)
        tp = np.concatenate(self.tp) if self.tp else np.zeros((0, n_thr), bool)
        ig = np.concatenate(self.ignored) if self.ignored else np.zeros((0, n_thr), bool)
        return np.array([average_precision(tp[~ig[:, k], k], scores[~ig[:, k]], self.n_gt) for k in range(n_thr)])


@dataclass
class SegmentationEvaluator:
    """Accumulates IoU and mask AP over images; see the module docstring for the definitions."""

    min_area_px: int = MIN_AREA_PX
    n_images: int = 0

    def __post_init__(self) -> None:
        self.inter = np.zeros(len(PixelClass), np.int64)
        self.union = np.zeros(len(PixelClass), np.int64)
        self.gt_pixels = np.zeros(len(PixelClass), np.int64)
        self.ap = {c: _ClassAP() for c in AP_CLASSES}
        self.touching = _ClassAP()
        self.by_area = {name: _ClassAP() for name in AREA_RANGES_PX}
        self.n_apples = 0
        self.n_touching = 0

    def add(self, pred_class: np.ndarray, pred_conf: np.ndarray, pred_instances: np.ndarray,
            pred_instance_scores: dict[int, float], gt_class: np.ndarray, gt_instances: np.ndarray) -> None:
        """One image: predicted class map, confidence, apple instance map (-1 none) and scores
        (instance id -> score); labelled class map and apple instance map."""
        if pred_class.shape != gt_class.shape:
            raise ValueError(f"prediction shape {pred_class.shape} != label shape {gt_class.shape}")
        self.n_images += 1
        for c in PixelClass:
            p = pred_class == int(c)
            g = gt_class == int(c)
            self.inter[int(c)] += int(np.count_nonzero(p & g))
            self.union[int(c)] += int(np.count_nonzero(p | g))
            self.gt_pixels[int(c)] += int(np.count_nonzero(g))
        for c in AP_CLASSES:
            if c == PixelClass.APPLE:
                continue
            pl, n_p = components(pred_class == int(c), self.min_area_px)
            gl, n_g = components(gt_class == int(c), self.min_area_px)
            if n_p:
                conf_sum = np.bincount(pl[pl >= 0], weights=pred_conf[pl >= 0], minlength=n_p)
                area = np.bincount(pl[pl >= 0], minlength=n_p)
                scores = conf_sum / np.maximum(area, 1)
            else:
                scores = np.zeros(0)
            self.ap[c].add(iou_matrix(pl, n_p, gl, n_g), scores)
        # apples: instances on both sides
        pl, n_p, ids = compact_labels(pred_instances)
        scores = np.array([pred_instance_scores.get(int(i), 0.0) for i in ids], np.float64)
        gl, n_g, _ = compact_labels(np.where(gt_class == int(PixelClass.APPLE), gt_instances, -1))
        iou = iou_matrix(pl, n_p, gl, n_g)
        self.ap[PixelClass.APPLE].add(iou, scores)
        touch = touching_instances(gl)
        self.n_apples += n_g
        self.n_touching += int(touch.sum())
        self.touching.add(iou[:, :], scores, gt_ignore=~touch, thresholds=np.array([0.5]))
        gt_area = np.bincount(gl[gl >= 0], minlength=n_g)[:n_g]
        pred_area = np.bincount(pl[pl >= 0], minlength=n_p)[:n_p]
        for name, (lo, hi) in AREA_RANGES_PX.items():
            self.by_area[name].add(iou, scores, gt_ignore=(gt_area < lo) | (gt_area >= hi),
                                   thresholds=np.array([0.5]), pred_ignore=(pred_area < lo) | (pred_area >= hi))

    def result(self) -> dict:
        n_thr = len(IOU_THRESHOLDS)
        per_class: dict[str, dict] = {}
        for c in PixelClass:
            union = int(self.union[int(c)])
            entry: dict = {
                "iou": (float(self.inter[int(c)] / union) if union else None),
                "gt_pixels": int(self.gt_pixels[int(c)]),
            }
            if c in self.ap:
                aps = self.ap[c].ap_per_threshold(n_thr)
                entry["mask_ap50"] = _num(aps[0])
                entry["mask_ap50_95"] = _num(np.nanmean(aps) if np.isfinite(aps).any() else np.nan)
                entry["n_gt_instances"] = self.ap[c].n_gt
            per_class[c.name.lower()] = entry
        ap5095 = [per_class[c.name.lower()]["mask_ap50_95"] for c in AP_CLASSES]
        ap50 = [per_class[c.name.lower()]["mask_ap50"] for c in AP_CLASSES]
        touching = self.touching.ap_per_threshold(1)[0]
        return {
            "n_images": self.n_images,
            "per_class": per_class,
            "mean_mask_ap50_95": _mean(ap5095),
            "mean_mask_ap50": _mean(ap50),
            "apple_instance_ap50": per_class["apple"]["mask_ap50"],
            "apple_touching_ap50": _num(touching),
            "apple_ap50_by_area": {name: _num(ap.ap_per_threshold(1)[0]) for name, ap in self.by_area.items()},
            "n_gt_apples_by_area": {name: ap.n_gt for name, ap in self.by_area.items()},
            "n_gt_apples": self.n_apples,
            "n_gt_touching_apples": self.n_touching,
        }


def _num(v: float) -> float | None:
    return None if v is None or not np.isfinite(v) else float(v)


def _mean(vals: list[float | None]) -> float | None:
    good = [v for v in vals if v is not None]
    return float(np.mean(good)) if good else None
