"""``pomona evaluate --data PATH [--format yolo|coco|twin] --out DIR``: accuracy of a segmentation model.

Writes ``DIR/metrics.json`` (per-class ``iou``, ``mask_ap50``, ``mask_ap50_95``; ``apple_instance_ap50``,
``apple_touching_ap50``, ``apple_ap50_by_area``, ``n_images``, the model name, path and sha256), overlay PNGs under
``DIR/overlays/`` (image | labels | [the model alone, where depth grouping ran |] prediction) and prints a
table like the thesis's tables 6.2/6.4.
Definitions of every figure: :mod:`pomona.services.perception.metrics`.

Images wider than ``--max-width`` (default 640, the D435i stream) are downscaled first, labels
nearest-neighbour: the model is trained at the 640x480 camera's scale (the thesis samples are 1280x720).

Samples that carry depth (twin datasets made by ``pomona dataset generate``) have their apple instances
regrouped by depth (``depth_grouping``: split, merged, grown over leaves and background pixels, seeded, and
rescored; ``--depth-grouping-steps`` picks the steps), as the scene update does, unless
``--no-depth-grouping``. The apple figures of the model alone (its 2D grouping, its class map) are then
kept under ``apple_2d_grouping``, and ``depth_grouping`` says how many images had depth, how many
instances were split, merged and seeded and how many pixels were grown.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from pomona.common.messages import PixelClass
from pomona.services.perception.backends import BACKENDS
from pomona.services.perception.datasets import LabeledSample, open_dataset, resize_sample
from pomona.services.perception.deproject import DepthLimits
from pomona.services.perception.depth_grouping import (
    DepthGroupingConfig,
    DepthGroupingResult,
    regroup_frame,
)
from pomona.services.perception.depth_grouping import add_arguments as add_depth_grouping_arguments
from pomona.services.perception.depth_grouping import config_from_args as depth_grouping_config
from pomona.services.perception.infer import SegmentationResult, Segmenter
from pomona.services.perception.metrics import AP_CLASSES, SegmentationEvaluator

# RGB colours of the classes in overlays
CLASS_COLOURS = np.array([
    (40, 160, 40),  # leaves/other
    (230, 30, 30),  # apple
    (140, 80, 20),  # branch
    (0, 230, 255),  # metal wire
    (120, 120, 230),  # background
], np.uint8)

THESIS_TABLES = {
    "thesis train_257 (SGD, table 6.2)": {"apple": 0.647, "branch": 0.149, "metal_wire": 0.015, "background": 0.148},
    "thesis train_100 (AdamW, table 6.4)": {"apple": 0.597, "branch": 0.136, "metal_wire": 0.004, "background": 0.100},
}


def colourise(class_map: np.ndarray, instance_map: np.ndarray | None = None) -> np.ndarray:
    img = CLASS_COLOURS[class_map]
    if instance_map is not None:
        # instance outlines in white so touching apples show as separate
        inst = instance_map.astype(np.int32)
        edge = np.zeros(inst.shape, bool)
        edge[:, 1:] |= inst[:, 1:] != inst[:, :-1]
        edge[1:, :] |= inst[1:, :] != inst[:-1, :]
        edge &= class_map == int(PixelClass.APPLE)
        img[edge] = 255
    return img


def overlay_png(rgb: np.ndarray, gt_cls: np.ndarray, gt_inst: np.ndarray, pred_cls: np.ndarray,
                pred_inst: np.ndarray, model_only: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Side by side: image | image+labels | image+prediction (RGB); with ``model_only`` (class map, instance
    map of the model before the depth grouping) that comes before the prediction."""
    def blend(c: np.ndarray, i: np.ndarray) -> np.ndarray:
        col = colourise(c, i)
        out = (0.45 * rgb + 0.55 * col).astype(np.uint8)
        thin = c == int(PixelClass.METAL_WIRE)
        out[thin] = CLASS_COLOURS[int(PixelClass.METAL_WIRE)]
        return out
    panels = [rgb, blend(gt_cls, gt_inst)]
    if model_only is not None:
        panels.append(blend(*model_only))
    panels.append(blend(pred_cls, pred_inst))
    return np.concatenate(panels, axis=1)


def format_table(metrics: dict) -> str:
    pc = metrics["per_class"]

    def f(v: float | None) -> str:
        return "   -  " if v is None else f"{100 * v:5.1f}%"

    lines = [f"model {metrics['model']['name']} (sha256 {metrics['model']['sha256'][:12]}), "
             f"{metrics['n_images']} images of {metrics['data']}",
             f"{'class':<12}{'IoU':>8}{'mask AP50':>11}{'AP50-95':>9}{'n_gt':>7}"]
    for c in PixelClass:
        e = pc[c.name.lower()]
        lines.append(f"{c.name.lower():<12}{f(e['iou']):>8}{f(e.get('mask_ap50')):>11}"
                     f"{f(e.get('mask_ap50_95')):>9}{e.get('n_gt_instances', ''):>7}")
    lines.append(f"{'mean (4 cl.)':<12}{'':>8}{f(metrics['mean_mask_ap50']):>11}{f(metrics['mean_mask_ap50_95']):>9}")
    lines.append(f"apple instance AP50 {f(metrics['apple_instance_ap50'])}, touching apples AP50 "
                 f"{f(metrics['apple_touching_ap50'])} ({metrics['n_gt_touching_apples']} of "
                 f"{metrics['n_gt_apples']} labelled apples touch another)")
    by_area, n_area = metrics.get("apple_ap50_by_area", {}), metrics.get("n_gt_apples_by_area", {})
    if by_area:
        lines.append("apple AP50 by visible size (COCO ranges): " + ", ".join(
            f"{k} {f(v).strip()} ({n_area.get(k, 0)})" for k, v in by_area.items()))
    dg, flat = metrics.get("depth_grouping") or {}, metrics.get("apple_2d_grouping")
    if flat is not None:
        lines.append(f"apple instances split / merged by depth in {dg.get('n_images_with_depth')} images: "
                     f"{dg.get('n_split')} / {dg.get('n_merged')}, {dg.get('n_grown_px')} leaves and background pixels grown, "
                     f"{dg.get('n_seeded')} apples seeded; "
                     f"the model alone: apple AP50 {f(flat['apple_instance_ap50'])}, touching "
                     f"{f(flat['apple_touching_ap50'])}, apple IoU {f(flat['iou']['apple'])}")
    for name, row in THESIS_TABLES.items():
        lines.append(f"  {name}: mask mAP50-95 " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in row.items()))
    return "\n".join(lines)


def _depth_regrouped(res: SegmentationResult, s: LabeledSample, cfg: DepthGroupingConfig,
                     limits: DepthLimits) -> tuple[DepthGroupingResult, float] | None:
    """The sample's apple instances regrouped by its depth, and the ms it took (None without
    depth)."""
    if not cfg.enabled or s.depth is None or s.intrinsics is None:
        return None
    t0 = time.perf_counter()
    g = regroup_frame(res.class_map, res.instance_map, {k.id: k.score for k in res.instances}, s.depth,
                      s.depth_scale_m, s.intrinsics, cfg, limits, apple_probability=res.apple_probability)
    return g, 1e3 * (time.perf_counter() - t0)


def evaluate_dataset(segmenter: Segmenter, data: str, fmt: str | None, out_dir: str | os.PathLike[str],
                     max_width: int = 640, n_overlays: int = 12, limit: int | None = None,
                     progress: bool = True, depth_grouping: DepthGroupingConfig | None = None,
                     depth_limits: DepthLimits | None = None) -> dict:
    from tqdm import tqdm

    depth_grouping = depth_grouping or DepthGroupingConfig()
    depth_limits = depth_limits or DepthLimits()
    ds = open_dataset(data, fmt)
    out = Path(out_dir)
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    ev = SegmentationEvaluator()
    ev_2d = SegmentationEvaluator()  # the model's own grouping, kept apart where depth changed it
    infer_ms: list[float] = []
    grouping_ms: list[float] = []
    n_split = n_merged = n_grown = n_seeded = 0
    n = len(ds) if limit is None else min(limit, len(ds))
    for i in tqdm(range(n), desc="evaluate", disable=not progress, file=sys.stderr):
        s = resize_sample(ds[i], max_width)
        t0 = time.perf_counter()
        res = segmenter.infer(s.rgb)
        infer_ms.append(1e3 * (time.perf_counter() - t0))
        scores_2d = {k.id: k.score for k in res.instances}
        ev_2d.add(res.class_map, res.confidence, res.instance_map, scores_2d, s.class_map, s.instance_map)
        regrouped = _depth_regrouped(res, s, depth_grouping, depth_limits)
        cls_map, inst_map, scores = res.class_map, res.instance_map, scores_2d
        if regrouped is not None:
            g, ms = regrouped
            cls_map, inst_map, scores = g.class_map, g.instance_map, g.scores
            n_split, n_merged, n_grown = n_split + g.n_split, n_merged + g.n_merged, n_grown + g.n_grown_px
            n_seeded += g.n_seeded
            grouping_ms.append(ms)
        ev.add(cls_map, res.confidence, inst_map, scores, s.class_map, s.instance_map)
        if i < n_overlays:
            png = overlay_png(s.rgb, s.class_map, s.instance_map, cls_map, inst_map,
                              None if regrouped is None else (res.class_map, res.instance_map))
            cv2.imwrite(str(out / "overlays" / f"{s.name}.png"), cv2.cvtColor(png, cv2.COLOR_RGB2BGR))
    m = ev.result()
    m["depth_grouping"] = {"enabled": depth_grouping.enabled, "config": asdict(depth_grouping),
                           "n_images_with_depth": len(grouping_ms),
                           "n_split": n_split, "n_merged": n_merged, "n_grown_px": n_grown, "n_seeded": n_seeded,
                           "ms_median": float(np.median(grouping_ms)) if grouping_ms else None}
    if grouping_ms:
        flat = ev_2d.result()
        m["apple_2d_grouping"] = {k: flat[k] for k in ("apple_instance_ap50", "apple_touching_ap50",
                                                       "apple_ap50_by_area")}
        m["apple_2d_grouping"]["mask_ap50_95"] = flat["per_class"]["apple"]["mask_ap50_95"]
        m["apple_2d_grouping"]["iou"] = {c: flat["per_class"][c]["iou"] for c in ("leaves", "apple")}
    m["data"] = str(data)
    m["format"] = fmt or "auto"
    m["max_width"] = max_width
    m["model"] = {"name": segmenter.model_name, "path": str(segmenter.weights_path), "sha256": segmenter.sha256,
                  "backend": segmenter.backend, "device": str(segmenter.device)}
    m["thresholds"] = {c.name.lower(): float(segmenter.thresholds[int(c)]) for c in PixelClass}
    m["ap_classes"] = [c.name.lower() for c in AP_CLASSES]
    m["infer_ms_median"] = float(np.median(infer_ms)) if infer_ms else None
    (out / "metrics.json").write_text(json.dumps(m, indent=1))
    return m


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="pomona evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--format", choices=("yolo", "coco", "twin"), default=None)
    p.add_argument("--out", required=True)
    p.add_argument("--weights", default=None, help="checkpoint (default: the shipped models/pomona_segnet.pt)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", choices=BACKENDS, default="torch",
                   help="inference backend (default torch: the reference the shipped metrics were made with)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    p.add_argument("--max-width", type=int, default=640)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--overlays", type=int, default=12, help="how many overlay PNGs to write")
    p.add_argument("--threshold", action="append", default=[], metavar="CLASS=P",
                   help="per-class threshold override, e.g. metal_wire=0.2 (repeatable)")
    add_depth_grouping_arguments(p)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    thresholds = {}
    for item in a.threshold:
        k, _, v = item.partition("=")
        thresholds[k] = float(v)
    seg = Segmenter(a.weights, device=a.device, thresholds=thresholds, backend=a.backend, num_threads=a.threads)
    m = evaluate_dataset(seg, a.data, a.format, a.out, max_width=a.max_width, n_overlays=a.overlays,
                         limit=a.limit, progress=not a.no_progress,
                         depth_grouping=depth_grouping_config(a))
    print(format_table(m))
    print(f"wrote {Path(a.out) / 'metrics.json'}")
    return 0
