"""Tune the apple instance grouping (``infer.GroupingParams``) for a set of weights, on a validation set.

    pomona bench tune_grouping --weights models/pomona_segnet.pt --data /tmp/pdata/twin-val --out DIR

The network runs once per image (its outputs are kept in memory); then a coordinate search changes one
grouping parameter at a time over a small grid, keeping a change only when apple instance AP50 on the
data rises by more than ``--min-gain``. Two passes. Only the grouping changes, so the semantic map,
every IoU and the other classes' AP stay as they are. Use a validation set that is neither training
nor held-out data (the defaults were tuned on twin seeds 10120-10149). Writes ``DIR/grouping.json``:
the start and best parameters, their AP50 / AP50-95 / touching-apple AP50, and every setting tried.
By default it scores the 2D grouping alone: the split, merge and grow by depth that the scene update
applies after it (``depth_grouping``) is left out, and ``pomona evaluate`` reports this figure as
``apple_2d_grouping``. ``--with-depth`` scores what the scene update ends with instead: the 2D grouping
followed by the depth grouping (on data with depth).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pomona.services.perception.datasets import LabeledSample
    from pomona.services.perception.infer import GroupingParams

GRID: dict[str, tuple[float | int, ...]] = {
    "centre_threshold": (0.1, 0.15, 0.2, 0.3, 0.4),
    "nms_kernel": (7, 9, 11, 13, 15),
    "max_vote_dist_px": (24.0, 32.0, 48.0, 64.0),
    "centre_score_power": (0.25, 0.5, 1.0),
    "area_score_power": (0.0, 0.15, 0.3),
    "min_instance_px": (30, 100, 300),
}


def network_outputs(weights: str, data: str, fmt: str | None, threads: int) -> list[tuple[dict, LabeledSample]]:
    """(raw outputs, sample) for every image of the dataset, from the segmenter the service uses."""
    from pomona.services.perception.datasets import open_dataset
    from pomona.services.perception.infer import Segmenter, pad_to_multiple
    from tqdm import tqdm

    seg = Segmenter(weights, num_threads=threads)
    ds = open_dataset(data, fmt)
    return [(seg.forward(pad_to_multiple(s.rgb)), s) for s in (ds[i] for i in tqdm(range(len(ds)), desc="network"))]


def score(cache: list[tuple[dict, LabeledSample]], params: GroupingParams, with_depth: bool = False
          ) -> dict[str, float]:
    """Apple instance AP50, AP50-95 and touching-apple AP50 over the cached outputs with ``params`` (and the
    depth grouping after it, with ``with_depth``, on the samples that have depth)."""
    from pomona.services.perception.depth_grouping import regroup_frame
    from pomona.services.perception.infer import postprocess, resolve_thresholds
    from pomona.services.perception.metrics import SegmentationEvaluator

    thr = resolve_thresholds(None)
    ev = SegmentationEvaluator()
    for outputs, s in cache:
        res = postprocess(outputs, thr, params, s.rgb.shape[:2])
        cls_map, inst_map, scores = res.class_map, res.instance_map, {i.id: i.score for i in res.instances}
        if with_depth and s.depth is not None and s.intrinsics is not None:
            g = regroup_frame(cls_map, inst_map, scores, s.depth, s.depth_scale_m, s.intrinsics,
                              apple_probability=res.apple_probability)
            cls_map, inst_map, scores = g.class_map, g.instance_map, g.scores
        ev.add(cls_map, res.confidence, inst_map, scores, s.class_map, s.instance_map)
    r = ev.result()

    def num(v: float | None) -> float:
        return float("nan") if v is None else float(v)

    return {"ap50": num(r["apple_instance_ap50"]), "ap50_95": num(r["per_class"]["apple"].get("mask_ap50_95")),
            "touching_ap50": num(r["apple_touching_ap50"])}


def search(cache: list[tuple[dict, LabeledSample]], start: GroupingParams, min_gain: float, passes: int = 2,
           with_depth: bool = False) -> tuple[GroupingParams, dict, list[dict]]:
    tried: list[dict] = []
    best, best_s = start, score(cache, start, with_depth)
    tried.append({"params": dataclasses.asdict(start), **best_s})
    print(f"start: AP50 {best_s['ap50']:.4f}", flush=True)
    for p in range(passes):
        changed = False
        for name, values in GRID.items():
            for v in values:
                if getattr(best, name) == v:
                    continue
                cand = dataclasses.replace(best, **{name: v})
                t0 = time.perf_counter()
                s = score(cache, cand, with_depth)
                tried.append({"params": dataclasses.asdict(cand), **s})
                print(f"pass {p + 1} {name}={v}: AP50 {s['ap50']:.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
                if s["ap50"] > best_s["ap50"] + min_gain:
                    best, best_s, changed = cand, s, True
        if not changed:
            break
    return best, best_s, tried


def main(argv: list[str]) -> int:
    from pomona.services.perception.infer import DEFAULT_WEIGHTS, GroupingParams

    ap = argparse.ArgumentParser(prog="pomona bench tune_grouping", description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS), help="checkpoint (default: the shipped one)")
    ap.add_argument("--data", required=True, help="validation dataset (neither training nor held-out)")
    ap.add_argument("--format", default=None, choices=[None, "twin", "yolo", "coco"])
    ap.add_argument("--out", required=True)
    ap.add_argument("--min-gain", type=float, default=0.003, help="smallest AP50 gain that changes a parameter")
    ap.add_argument("--passes", type=int, default=2, help="passes over the parameters (stops early if one changes nothing)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--with-depth", action="store_true",
                    help="score the 2D grouping followed by the depth grouping (what the scene update ends with)")
    a = ap.parse_args(argv)
    cache = network_outputs(a.weights, a.data, a.format, a.threads)
    start = GroupingParams()
    best, best_s, tried = search(cache, start, a.min_gain, a.passes, a.with_depth)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"weights": a.weights, "data": a.data, "n_images": len(cache), "with_depth": a.with_depth,
           "start": tried[0],
           "best": {"params": dataclasses.asdict(best), **best_s},
           "changed": {k: v for k, v in dataclasses.asdict(best).items() if dataclasses.asdict(start)[k] != v},
           "tried": tried}
    (out / "grouping.json").write_text(json.dumps(res, indent=1))
    print(json.dumps({k: res[k] for k in ("start", "best", "changed")}, indent=1))
    return 0
