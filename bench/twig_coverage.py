"""Were the branches that a harvest hit in its planning scene at all?

    pomona bench twig_coverage --records DIR [--seeds LIST] [--out FILE]

For every scene of a harvest run (``DIR`` holds ``seed<N>.jsonl`` attempt records, as written by
``pomona bench harvest``) with a hard contact on a branch, the planning scene is rebuilt offline
the way the harvest builds it: the twin renders the orchestrator's observation poses (the start
pose plus ``DEFAULT_VIEW_OFFSETS_RAD``, or ``--view-offsets``), the scene update runs on each render with the twin's exact
labels (oracle: an upper bound on what the model gives), and the planner's scene memory fuses the
updates. Then points along each hit branch segment's axis are compared with the scene's hard voxels.
A point counts as covered when a voxel centre lies within half a voxel diagonal plus the segment's
radius of it. Apples picked during the run are not removed (they do not change branch voxels).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
from pomona.common.seeds import parse_seeds

N_AXIS_POINTS = 21


def hit_branches(records: Path) -> dict[str, str]:
    """Branch segment name -> the trajectory segment label of its (last) hard contact in one record file."""
    from pomona.services.orchestrator.records import read_attempts

    hits: dict[str, str] = {}
    for attempt in read_attempts(records):
        for c in attempt.get("contacts") or []:
            if c["hard"] and c["object_class"] == "branch":
                hits[c["object_name"]] = c.get("segment", "")
    return hits


def rebuilt_scene(seed: int, view_offsets_rad: tuple[tuple[float, ...], ...] | None = None):
    """The twin scene and the planning scene fused from its observation poses (default: the
    orchestrator's ``DEFAULT_VIEW_OFFSETS_RAD``) with oracle labels."""
    from pomona.bench.planner import scene_config_for
    from pomona.common.messages import SimRequest
    from pomona.services.orchestrator.service import DEFAULT_VIEW_OFFSETS_RAD
    from pomona.services.perception.oracle import segmentation_from_render
    from pomona.services.perception.pipeline import PerceptionConfig, run_scene_update
    from pomona.services.planner.scene import SceneMemory, build_scene
    from pomona.sim.generate import START_JOINTS_RAD, generate_scene
    from pomona.sim.server import Twin

    sc = generate_scene(seed)
    twin = Twin(sc, reachability=False)
    try:
        memory = SceneMemory()
        for k, offset in enumerate(view_offsets_rad or DEFAULT_VIEW_OFFSETS_RAD, start=1):
            twin.world.set_arm(np.asarray(START_JOINTS_RAD) + np.asarray(offset))
            render = twin.render(SimRequest("render", with_labels=True))
            update = run_scene_update(render.frame, segmentation_from_render(render), PerceptionConfig())
            for cls, cloud in update.clouds_world.items():
                memory.add(dataclasses.replace(cloud, seq=k, stamp_ns=k), int(cls))
        config = scene_config_for(sc)
        return sc, build_scene(config, memory.clouds(), None)
    finally:
        twin.close()


def coverage(seed: int, hits: dict[str, str],
             view_offsets_rad: tuple[tuple[float, ...], ...] | None = None) -> list[dict]:
    """One row per hit branch segment: its radius, the median distance of its axis points to the nearest
    hard voxel centre, and the fraction of those points the voxels cover."""
    from pomona.services.planner.scene import world_to_base

    sc, scene = rebuilt_scene(seed, view_offsets_rad)
    voxels = scene.hard_voxels_base_m
    branches = {b.name: b for b in sc.branches}
    rows = []
    for name, label in sorted(hits.items()):
        b = branches.get(name)
        if b is None:
            raise ValueError(f"seed {seed}: the records name branch {name!r}, which the scene does not have")
        t = np.linspace(0.0, 1.0, N_AXIS_POINTS)[:, None]
        axis_world = np.asarray(b.p0_m) + t * (np.asarray(b.p1_m) - np.asarray(b.p0_m))
        axis_base = world_to_base(scene.config, axis_world)
        if len(voxels):
            d = np.min(np.linalg.norm(axis_base[:, None, :] - voxels[None, :, :], axis=2), axis=1)
        else:
            d = np.full(len(axis_base), np.inf)
        reach = scene.config.resolution_m * np.sqrt(3.0) / 2.0 + b.radius_m
        rows.append({"seed": seed, "branch": name, "segment": label, "radius_mm": 1e3 * b.radius_m,
                     "median_distance_mm": 1e3 * float(np.median(d)), "covered": float(np.mean(d <= reach))})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona bench twig_coverage", description=__doc__.split("\n")[0])
    p.add_argument("--records", required=True, help="folder of seed<N>.jsonl attempt records of a harvest run")
    p.add_argument("--seeds", help="only these seeds (default: every record file with a branch hit)")
    p.add_argument("--view-offsets", help="observation poses as joint offsets 'a,b,c,d,e,f;...' (rad; default: the "
                   "orchestrator's); the harvest run's own, to rebuild its scene")
    p.add_argument("--out", help="write the rows and the summary as JSON here")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    folder = Path(args.records)
    files = sorted(folder.glob("seed*.jsonl"))
    if not files:
        raise SystemExit(f"no seed<N>.jsonl records in {folder}")
    wanted = set(parse_seeds(args.seeds)) if args.seeds else None
    view_offsets = None
    if args.view_offsets:
        from pomona.services.orchestrator.service import parse_view_offsets

        view_offsets = parse_view_offsets(args.view_offsets)
    rows: list[dict] = []
    for f in files:
        seed = int(f.stem.removeprefix("seed"))
        if wanted is not None and seed not in wanted:
            continue
        hits = hit_branches(f)
        if hits:
            rows += coverage(seed, hits, view_offsets)
            print(f"seed {seed}: {len(hits)} branch segments hit", flush=True)
    cov = np.array([r["covered"] for r in rows])
    summary = {"segments": len(rows), "not_covered": int((cov == 0).sum()), "fully_covered": int((cov == 1).sum()),
               "median_covered": float(np.median(cov)) if len(cov) else None}
    for r in rows:
        print(f"  {r['seed']} {r['branch']:<14} {r['segment']:<12} r {r['radius_mm']:4.1f} mm  "
              f"nearest voxel {r['median_distance_mm']:6.0f} mm  covered {100 * r['covered']:3.0f} %")
    print(json.dumps(summary))
    if args.out:
        Path(args.out).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    return 0
