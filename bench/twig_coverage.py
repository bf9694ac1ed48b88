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

With ``--visibility`` each hit segment's axis points are also looked up in every observation render:
*seen* (some render's depth at that pixel is the branch's own), *occluded* (something nearer, by more
than ``OCCLUSION_TOL_M``; the class of the pixel in front is counted), *unresolved* (in an image, but
the twig did not show at its pixel), or *out of view* (behind every camera, outside every image, or
beyond the depth limit). That tells apart the twigs an occlusion-aware map (space behind what a view
saw counted as unknown) could have kept the arm from, and the twigs no view pointed at.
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
OCCLUSION_TOL_M = 0.01  # rendered depth this much nearer than the branch's front surface: something is in front


def hit_branches(records: Path) -> dict[str, str]:
    """Branch segment name -> the trajectory segment label of its (last) hard contact in one record file."""
    from pomona.services.orchestrator.records import read_attempts

    hits: dict[str, str] = {}
    for attempt in read_attempts(records):
        for c in attempt.get("contacts") or []:
            if c["hard"] and c["object_class"] == "branch":
                hits[c["object_name"]] = c.get("segment", "")
    return hits


def rebuilt_scene(seed: int, view_offsets_rad: tuple[tuple[float, ...], ...] | None = None, renders: list | None = None):
    """The twin scene and the planning scene fused from its observation poses (default: the
    orchestrator's ``DEFAULT_VIEW_OFFSETS_RAD``) with oracle labels. The twin's renders are appended to
    ``renders`` when one is given."""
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
            if renders is not None:
                renders.append(render)
            update = run_scene_update(render.frame, segmentation_from_render(render), PerceptionConfig())
            for cls, cloud in update.clouds_world.items():
                memory.add(dataclasses.replace(cloud, seq=k, stamp_ns=k), int(cls))
        config = scene_config_for(sc)
        return sc, build_scene(config, memory.clouds(), None)
    finally:
        twin.close()


def axis_visibility(axis_world_m: np.ndarray, radius_m: float, renders: list,
                    max_depth_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Per axis point: *seen* in some render (the depth at its pixel is the branch's own, within its
    radius plus ``OCCLUSION_TOL_M``); else *occluded* (in some render the depth there is nearer), or
    else *unresolved* (in some render's image, but with no depth there or only farther: the twig did
    not show at that pixel, thinner than it or against the sky). Also, over the occluded looks, the
    class of the pixel in front. A point in no render's image is none of the three."""
    from pomona.common import frames
    from pomona.common.messages import PixelClass

    n = len(axis_world_m)
    seen = np.zeros(n, bool)
    nearer = np.zeros(n, bool)
    in_image = np.zeros(n, bool)
    in_front: dict[str, int] = {}
    for render in renders:
        frame = render.frame
        if frame.camera_pose_world is None or frame.intrinsics is None:
            raise ValueError("a render without camera pose or intrinsics cannot be used")
        K = frame.intrinsics
        T_camera_world = frames.invert(frames.pose_to_matrix(frame.camera_pose_world))
        p_cam = frames.transform_points(T_camera_world, axis_world_m)  # optical frame: z forward
        z = p_cam[:, 2]
        ok = z > 0.05
        u = np.full(n, -1)
        v = np.full(n, -1)
        u[ok] = np.round(K.fx * p_cam[ok, 0] / z[ok] + K.cx).astype(int)
        v[ok] = np.round(K.fy * p_cam[ok, 1] / z[ok] + K.cy).astype(int)
        ok &= (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height) & (z - radius_m <= max_depth_m)
        idx = np.flatnonzero(ok)
        depth = frame.depth[v[idx], u[idx]].astype(float) * frame.depth_scale_m
        valid = depth > 0  # 0: nothing measured there
        own = valid & (np.abs(depth - z[idx]) <= radius_m + OCCLUSION_TOL_M)
        occl = valid & (depth < z[idx] - radius_m - OCCLUSION_TOL_M)
        in_image[idx] = True
        seen[idx[own]] = True
        nearer[idx[occl]] = True
        if render.class_id is not None:
            for c in render.class_id[v[idx[occl]], u[idx[occl]]]:
                name = PixelClass(int(c)).name.lower()
                in_front[name] = in_front.get(name, 0) + 1
    occluded = nearer & ~seen
    return seen, occluded, in_image & ~seen & ~occluded, in_front


def coverage(seed: int, hits: dict[str, str],
             view_offsets_rad: tuple[tuple[float, ...], ...] | None = None, visibility: bool = False) -> list[dict]:
    """One row per hit branch segment: its radius, the median distance of its axis points to the nearest
    hard voxel centre, and the fraction of those points the voxels cover; with ``visibility``, the
    fractions of its axis points seen, occluded and out of view (:func:`axis_visibility`)."""
    from pomona.services.perception.deproject import DepthLimits
    from pomona.services.planner.scene import world_to_base

    renders: list = []
    sc, scene = rebuilt_scene(seed, view_offsets_rad, renders)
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
        row = {"seed": seed, "branch": name, "segment": label, "radius_mm": 1e3 * b.radius_m,
               "median_distance_mm": 1e3 * float(np.median(d)), "covered": float(np.mean(d <= reach))}
        if visibility:
            seen, occluded, unresolved, in_front = axis_visibility(axis_world, b.radius_m, renders,
                                                                   DepthLimits().max_m)
            row.update({"seen": float(np.mean(seen)), "occluded": float(np.mean(occluded)),
                        "unresolved": float(np.mean(unresolved)),
                        "out_of_view": float(np.mean(~seen & ~occluded & ~unresolved)), "in_front": in_front})
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona bench twig_coverage", description=__doc__.split("\n")[0])
    p.add_argument("--records", required=True, help="folder of seed<N>.jsonl attempt records of a harvest run")
    p.add_argument("--seeds", help="only these seeds (default: every record file with a branch hit)")
    p.add_argument("--view-offsets", help="observation poses as joint offsets 'a,b,c,d,e,f;...' (rad; default: the "
                   "orchestrator's); the harvest run's own, to rebuild its scene")
    p.add_argument("--visibility", action="store_true", help="also say, per hit segment, how much of it the views "
                   "saw, had occluded, or did not point at")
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
            rows += coverage(seed, hits, view_offsets, args.visibility)
            print(f"seed {seed}: {len(hits)} branch segments hit", flush=True)
    cov = np.array([r["covered"] for r in rows])
    summary: dict[str, object] = {"segments": len(rows), "not_covered": int((cov == 0).sum()), "fully_covered": int((cov == 1).sum()),
               "median_covered": float(np.median(cov)) if len(cov) else None}
    if args.visibility and rows:
        # each segment by where most of its axis is: seen by some view, occluded in every view, in none
        kinds = ("seen", "occluded", "unresolved", "out_of_view")
        most = [kinds[int(np.argmax([r[k] for k in kinds]))] for r in rows]
        summary["mostly"] = {k: most.count(k) for k in kinds}
        in_front: dict[str, int] = {}
        for r in rows:
            for k, v in r["in_front"].items():
                in_front[k] = in_front.get(k, 0) + v
        summary["occluded_looks_in_front"] = in_front
    for r in rows:
        vis = (f"  seen {100 * r['seen']:3.0f} % occluded {100 * r['occluded']:3.0f} % unresolved "
               f"{100 * r['unresolved']:3.0f} % out of view {100 * r['out_of_view']:3.0f} %") if "seen" in r else ""
        print(f"  {r['seed']} {r['branch']:<14} {r['segment']:<12} r {r['radius_mm']:4.1f} mm  "
              f"nearest voxel {r['median_distance_mm']:6.0f} mm  covered {100 * r['covered']:3.0f} %{vis}")
    print(json.dumps(summary))
    if args.out:
        Path(args.out).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    return 0
