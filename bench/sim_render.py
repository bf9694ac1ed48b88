"""``pomona bench sim_render``: the twin's render time per 640x480 frame, with geom counts.

For each generated scene (seeds), the wrist camera at the start pose renders ``--frames``
times; each part is timed: scene update (mjv_updateScene), RGB (draw + read), depth (read of
the same draw, linearised), labels (segmentation draw + geom -> class/instance), the D435i
noise model, and the whole ``Twin.render`` reply (all of them plus the RgbdFrame). Medians
per scene and over all frames; JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm


def main(argv: list[str] | None = None) -> int:
    import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
    from pomona.common.messages import SimRequest
    from pomona.common.seeds import parse_seeds
    from pomona.sim.generate import generate_scene
    from pomona.sim.noise import apply_depth_model
    from pomona.sim.server import Twin

    p = argparse.ArgumentParser(prog="pomona bench sim_render", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1-6")
    p.add_argument("--frames", type=int, default=5, help="timed frames per scene (after one warm-up)")
    p.add_argument("--out", default=None, help="write sim_render.json into this folder")
    args = p.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    parts = ("scene_update", "rgb", "depth", "labels", "noise", "total")
    per_scene = []
    all_t: dict[str, list[float]] = {k: [] for k in parts}
    for seed in tqdm(seeds, desc="scenes"):
        twin = Twin(generate_scene(seed), reachability=False)
        req = SimRequest(action="render", with_labels=True)
        twin.render(req)  # warm-up: GL context, textures
        t: dict[str, list[float]] = {k: [] for k in parts}
        for _ in range(args.frames):
            t0 = time.perf_counter()
            twin.render(req)
            t["total"].append(1e3 * (time.perf_counter() - t0))
            for k, v in twin.renderer.last_timings_ms.items():
                t[k].append(v)
            out = twin.renderer.render(twin.world.data, labels=False)
            t1 = time.perf_counter()
            apply_depth_model(out.depth_m, twin.world.scene.sensor, np.random.default_rng(0))
            t["noise"].append(1e3 * (time.perf_counter() - t1))
        row = {"seed": seed, "geoms": int(twin.world.model.ngeom), "leaves": len(twin.world.scene.leaves),
               **{f"{k}_ms": statistics.median(v) for k, v in t.items()}}
        per_scene.append(row)
        for k in parts:
            all_t[k] += t[k]
        twin.close()
    medians = {k: statistics.median(v) for k, v in all_t.items()}
    result = {"command": "pomona bench sim_render " + " ".join(argv or []), "machine": platform.node(),
              "cpu": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d"),
              "per_scene": per_scene, "median_ms": medians}
    print("| seed | geoms | scene update | RGB | depth | labels | noise | whole reply |")
    print("|---|---|---|---|---|---|---|---|")
    for r in per_scene:
        print(f"| {r['seed']} | {r['geoms']} | " + " | ".join(f"{r[k + '_ms']:.0f}" for k in parts) + " |")
    print("| all | | " + " | ".join(f"{medians[k]:.0f}" for k in parts) + " |")
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "sim_render.json").write_text(json.dumps(result, indent=1))
    return 0
