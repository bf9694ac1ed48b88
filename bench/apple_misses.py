"""Where apple instance AP50 is lost: every labelled apple that no predicted instance matches, by cause.

    pomona bench apple_misses --data /tmp/pdata/twin-val --format twin --out DIR [--weights W]

For each labelled apple (IoU >= 0.5 with some predicted instance counts as matched), a missed apple gets
one cause (:func:`miss_cause`):

* ``semantic``: fewer than half of its pixels are labelled APPLE at all: the semantic map lost it, and
  no grouping can find it;
* ``unassigned``: most of its APPLE pixels belong to no instance (too small, or dropped);
* ``split``: its APPLE pixels are shared among several instances, none holding 60 %;
* ``absorbed``: the instance holding most of them is mostly another labelled apple: a neighbour took it;
* ``bleeds``: that instance is mostly pixels of no labelled apple;
* ``other``: none of these (typically an instance a little too large or too small for IoU 0.5).

It also reports AP50 with the *labelled* instances used as the grouping of the model's APPLE pixels
(an upper bound for any grouping of this semantic map: APPLE pixels outside every labelled apple form
instances by connected components), and the misses by visible area and at the image border. Writes
``DIR/apple_misses.json`` with the summary and one row per labelled apple, and ``DIR/apple_misses.png``
(labelled apples per visible-area bin, split by cause).

Samples with depth have their instances regrouped by depth first (``depth_grouping``: split, merge, grow, seed
and the scores, as in the scene update and ``pomona evaluate``; ``--depth-grouping-steps`` picks the steps),
unless ``--no-depth-grouping``; ``n_images_depth_grouped`` says how many.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

CAUSES = ("semantic", "unassigned", "split", "absorbed", "bleeds", "other")
AREA_BINS_PX = (0, 200, 500, 1024, 3000, 9216)


def best_iou(gt: np.ndarray, pred_instances: np.ndarray) -> float:
    """Highest IoU of the boolean mask ``gt`` with any instance of ``pred_instances`` (-1 none)."""
    ids, inter = np.unique(pred_instances[gt & (pred_instances >= 0)], return_counts=True)
    if ids.size == 0:
        return 0.0
    areas = np.bincount(pred_instances[pred_instances >= 0], minlength=int(ids.max()) + 1)[ids]
    return float(np.max(inter / (areas + np.count_nonzero(gt) - inter)))


def miss_cause(gt: np.ndarray, gt_instances: np.ndarray, pred_apple: np.ndarray, pred_instances: np.ndarray) -> str:
    """The cause (one of :data:`CAUSES`) of a missed labelled apple ``gt`` (boolean mask).

    ``gt_instances``: the labelled apple instance map (-1 none); ``pred_apple``: the predicted APPLE
    mask; ``pred_instances``: the predicted instance map (-1 none). All (H, W)."""
    n_gt = np.count_nonzero(gt)
    if n_gt == 0:
        raise ValueError("miss_cause: the labelled apple mask is empty")
    seen = gt & pred_apple
    if np.count_nonzero(seen) < 0.5 * n_gt:
        return "semantic"
    ids, counts = np.unique(pred_instances[seen], return_counts=True)
    share = dict(zip(ids.tolist(), (counts / counts.sum()).tolist(), strict=True))
    if share.get(-1, 0.0) > 0.5:
        return "unassigned"
    owned = {i: v for i, v in share.items() if i >= 0}
    main = max(owned, key=lambda i: owned[i])
    if owned[main] < 0.6 and len(owned) > 1:
        return "split"
    m = pred_instances == main
    n_m = np.count_nonzero(m)
    in_gt = np.count_nonzero(m & gt) / n_m
    in_other_apple = np.count_nonzero(m & (gt_instances >= 0) & ~gt) / n_m
    if in_gt < 0.5 and in_other_apple > 0:
        return "absorbed"
    if np.count_nonzero(m & (gt_instances < 0)) / n_m > 0.3:
        return "bleeds"
    return "other"


def oracle_grouping(gt_instances: np.ndarray, pred_apple: np.ndarray, confidence: np.ndarray
                    ) -> tuple[np.ndarray, dict[int, float]]:
    """The model's APPLE pixels grouped by the labelled instances (others by connected component),
    scored by mean confidence (halved for the components): an upper bound for any grouping."""
    import cv2

    out = np.full(gt_instances.shape, -1, np.int32)
    inside = pred_apple & (gt_instances >= 0)
    out[inside] = gt_instances[inside]
    _, lab = cv2.connectedComponents((pred_apple & ~inside).astype(np.uint8), connectivity=8)
    base = int(gt_instances.max(initial=-1)) + 1
    out[lab > 0] = base + lab[lab > 0] - 1
    ids = np.unique(out[out >= 0])
    conf_sum = np.bincount(out[out >= 0], weights=confidence[out >= 0].astype(np.float64))
    area = np.bincount(out[out >= 0])
    scores = {int(i): float(conf_sum[i] / area[i]) * (1.0 if i < base else 0.5) for i in ids}
    return out, scores


def analyse(segmenter: Any, dataset: Any, depth_grouping: bool = True, steps: str = "all") -> dict:
    from pomona.common.messages import PixelClass
    from pomona.services.perception.depth_grouping import regroup_frame, step_set
    from pomona.services.perception.metrics import SegmentationEvaluator
    from tqdm import tqdm

    apple = int(PixelClass.APPLE)
    ev_model, ev_oracle = SegmentationEvaluator(), SegmentationEvaluator()
    rows: list[dict] = []
    n_grouped = 0
    for i in tqdm(range(len(dataset)), desc="apple misses"):
        s = dataset[i]
        r = segmenter.infer(s.rgb)
        cls_map, inst_map, scores = r.class_map, r.instance_map, {x.id: x.score for x in r.instances}
        if depth_grouping and s.depth is not None and s.intrinsics is not None:
            g = regroup_frame(cls_map, inst_map, scores, s.depth, s.depth_scale_m, s.intrinsics, step_set(steps),
                              apple_probability=r.apple_probability)
            cls_map, inst_map, scores = g.class_map, g.instance_map, g.scores
            n_grouped += 1
        gt_inst = np.where(s.class_map == apple, s.instance_map, -1)
        pred_apple = cls_map == apple
        ev_model.add(cls_map, r.confidence, inst_map, scores, s.class_map, s.instance_map)
        o_map, o_scores = oracle_grouping(gt_inst, pred_apple, r.confidence)
        ev_oracle.add(cls_map, r.confidence, o_map, o_scores, s.class_map, s.instance_map)
        h, w = gt_inst.shape
        for k in np.unique(gt_inst[gt_inst >= 0]).tolist():
            g = gt_inst == k
            ys, xs = np.nonzero(g)
            iou = best_iou(g, inst_map)
            rows.append({
                "image": s.name, "apple": int(k), "area_px": int(g.sum()),
                "at_border": bool(ys.min() == 0 or xs.min() == 0 or ys.max() == h - 1 or xs.max() == w - 1),
                "apple_px_fraction": float(pred_apple[g].mean()), "best_iou": iou,
                "cause": "matched" if iou >= 0.5 else miss_cause(g, gt_inst, pred_apple, inst_map),
            })
    return {**summarise(rows, ev_model.result(), ev_oracle.result()), "n_images_depth_grouped": n_grouped}


def summarise(rows: list[dict], model_metrics: dict, oracle_metrics: dict) -> dict:
    n = len(rows)
    causes = {c: sum(r["cause"] == c for r in rows) for c in ("matched", *CAUSES)}
    by_area = []
    edges = (*AREA_BINS_PX, None)
    for lo, hi in itertools.pairwise(edges):
        sel = [r for r in rows if r["area_px"] >= lo and (hi is None or r["area_px"] < hi)]
        by_area.append({"area_px": [lo, hi], "n": len(sel),
                        "matched": sum(r["cause"] == "matched" for r in sel),
                        "semantic": sum(r["cause"] == "semantic" for r in sel)})
    missed = [r for r in rows if r["cause"] != "matched"]
    return {
        "n_apples": n,
        "apple_instance_ap50": model_metrics["apple_instance_ap50"],
        "apple_instance_ap50_oracle_grouping": oracle_metrics["apple_instance_ap50"],
        "recall_at_iou50": causes["matched"] / n if n else None,
        "causes": causes,
        "missed_at_border": sum(r["at_border"] for r in missed),
        "semantic_misses_at_border": sum(r["at_border"] for r in missed if r["cause"] == "semantic"),
        "by_area": by_area,
        "rows": rows,
    }


def plot(summary: dict, path: str | Path, title: str = "") -> None:
    """Stacked bars: labelled apples per visible-area bin, matched or missed by each cause."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    edges = (*AREA_BINS_PX, None)
    labels = [f"{lo}-{hi}" if hi else f">={lo}" for lo, hi in itertools.pairwise(edges)]
    colours = {"matched": "#4c9a2a", "semantic": "#c0392b", "absorbed": "#e67e22", "split": "#f1c40f",
               "unassigned": "#8e44ad", "bleeds": "#7f8c8d", "other": "#34495e"}
    fig, ax = plt.subplots(figsize=(8, 4.2))
    bottom = np.zeros(len(labels))
    for cause, colour in colours.items():
        counts = np.array([sum(1 for r in rows if r["cause"] == cause and r["area_px"] >= lo
                               and (hi is None or r["area_px"] < hi))
                           for lo, hi in itertools.pairwise(edges)], float)
        if counts.any():
            ax.bar(labels, counts, bottom=bottom, color=colour, label=cause)
            bottom += counts
    ax.set_ylim(0, 1.2 * float(bottom.max(initial=1.0)))
    ax.set_xlabel("visible area of the labelled apple (px)")
    ax.set_ylabel("labelled apples")
    ax.set_title(title or f"apple AP50 {summary['apple_instance_ap50']:.3f}; with the labelled grouping "
                          f"{summary['apple_instance_ap50_oracle_grouping']:.3f}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    from pomona.services.perception.datasets import open_dataset
    from pomona.services.perception.depth_grouping import add_arguments as add_depth_grouping_arguments
    from pomona.services.perception.infer import DEFAULT_WEIGHTS, Segmenter

    ap = argparse.ArgumentParser(prog="pomona bench apple_misses", description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--data", required=True)
    ap.add_argument("--format", default=None, choices=[None, "twin", "yolo", "coco"])
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--title", default="", help="title of the PNG (default: the two AP50 figures)")
    add_depth_grouping_arguments(ap)
    a = ap.parse_args(argv)
    res = analyse(Segmenter(a.weights, num_threads=a.threads), open_dataset(a.data, a.format),
                  depth_grouping=a.depth_grouping, steps=a.depth_grouping_steps)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "apple_misses.json").write_text(json.dumps(res, indent=1))
    plot(res, out / "apple_misses.png", a.title)
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=1))
    return 0
