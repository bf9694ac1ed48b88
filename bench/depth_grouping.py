"""``pomona bench depth_grouping``: what each step of the depth grouping costs, on frames with depth.

    pomona bench depth_grouping --data DIR [--format twin] --out DIR [--repeats 3] [--threads 1]

The model is run once per frame (not timed here). Then ``depth_grouping.regroup_frame`` is timed on the same
model outputs under each variant below, interleaved frame by frame and ``--repeats`` times, so that the
machine's noise falls on all of them alike; the median per frame is kept:

``depth_grouping.STEP_SETS``: ``split_merge`` (split and merge only), ``grow_leaves`` (and the grow step onto
leaves, as session 15 shipped it), ``grow_leaves_background`` (growing onto background pixels too) and ``all``
(``DepthGroupingConfig()``, the seed step included).

Writes ``DIR/depth_grouping.json`` with the median and p90 ms per frame of each variant, the medians' ratios
to ``grow_leaves``, and how many instances each variant split, merged and seeded.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def variants() -> dict:
    from pomona.services.perception.depth_grouping import STEP_SETS, step_set

    return {name: step_set(name) for name in STEP_SETS}


def main(argv: list[str] | None = None) -> int:
    from pomona.services.perception import sphere_kernel
    from pomona.services.perception.datasets import open_dataset
    from pomona.services.perception.depth_grouping import regroup_frame
    from pomona.services.perception.infer import Segmenter
    from tqdm import tqdm

    p = argparse.ArgumentParser(prog="pomona bench depth_grouping", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a dataset with depth (pomona dataset generate writes one)")
    p.add_argument("--format", choices=("twin",), default="twin")
    p.add_argument("--out", required=True)
    p.add_argument("--weights", default=None)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--limit", type=int, default=None)
    a = p.parse_args(argv)
    if a.repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    ds = open_dataset(a.data, a.format)
    seg = Segmenter(a.weights, backend="torch", num_threads=a.threads)
    sphere_kernel.warm_up()
    cfgs = variants()
    frames = []
    n = len(ds) if a.limit is None else min(a.limit, len(ds))
    for i in tqdm(range(n), desc="model"):
        s = ds[i]
        if s.depth is None or s.intrinsics is None:
            continue
        frames.append((s, seg.infer(s.rgb)))
    if not frames:
        raise SystemExit(f"pomona bench depth_grouping: no frame of {a.data} has depth")
    times = {k: np.zeros((a.repeats, len(frames))) for k in cfgs}
    counts = {k: {"n_split": 0, "n_merged": 0, "n_seeded": 0, "n_grown_px": 0} for k in cfgs}
    for rep in tqdm(range(a.repeats), desc="depth grouping"):
        for j, (s, res) in enumerate(frames):
            scores = {k.id: k.score for k in res.instances}
            for name, cfg in cfgs.items():
                t0 = time.perf_counter()
                g = regroup_frame(res.class_map, res.instance_map, scores, s.depth, s.depth_scale_m, s.intrinsics,
                                  cfg, apple_probability=res.apple_probability)
                times[name][rep, j] = 1e3 * (time.perf_counter() - t0)
                if rep == 0:
                    for key in counts[name]:
                        counts[name][key] += int(getattr(g, key))
    per_frame = {k: np.median(v, axis=0) for k, v in times.items()}
    report: dict = {"benchmark": "depth_grouping", "data": str(a.data), "n_frames": len(frames), "repeats": a.repeats,
                    "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                    "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "variants": {}}
    ref = float(np.median(per_frame["grow_leaves"]))
    for name, v in per_frame.items():
        med = float(np.median(v))
        report["variants"][name] = {"ms_median": med, "ms_p90": float(np.percentile(v, 90)),
                                    "ratio_to_grow_leaves": med / ref, **counts[name],
                                    "config": dataclasses.asdict(cfgs[name])}
        print(f"{name:22s} {med:6.2f} ms median, p90 {np.percentile(v, 90):6.2f} ({med / ref:.2f}x grow_leaves); "
              + ", ".join(f"{k} {c}" for k, c in counts[name].items()))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "depth_grouping.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out / 'depth_grouping.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
