"""Planner benchmark on held-out twin scenes with oracle perception clouds.

    pomona bench planner --seeds 1000-1019 --out DIR [--max-apples N]

Per scene (``pomona.sim.generate.generate_scene(seed)``): oracle clouds are sampled from the scene's
true geometry (every branch, trunk, pole and wire surface, leaves, apples; no occlusion), the apple list
is the true apples with a horizontal approach axis from the base towards each apple. For every apple
one harvest query (start pose -> pre-grasp, approach, retreat) and one box query (retreat end -> box,
holding the apple) are planned, by the planner (RRT-Connect, direct edge first, shortcutting, optimal
timing) and by the thesis-like baseline (RRT-Connect with OMPL's default range, no shortcutting, trapezoidal timing at 0.8).

Every returned segment is executed in the twin, in-process (``pomona.sim.judge.execute`` on a
``pomona.sim.world.World`` of the scene: sub-steps of at most 2 mm rad per joint, every contact
recorded); hard contacts are trunk, branch, pole, wire, ground, platform, box and the arm itself.
"Reachable" is the twin's own ground truth (``pomona.sim.reachability``, docs/SCENES.md). Success is
also reported on the apples the twin finds reachable with ``CLEARANCE_M`` (5 mm) of room between the arm
and every hard obstacle, since a real arm cannot count on passing nearer than its calibration and depth
errors allow.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from pomona.common import frames
from pomona.common.messages import AppleDetection, AppleList, LabeledPointCloud, PixelClass, PlanRequest
from pomona.common.seeds import parse_seeds

START_KEY = "start"
CLEARANCE_M = 0.005  # the room asked of the twin's second reachability test (see summarise)


# ----------------------------------------------------------------------------- oracle perception

def _capsule_surface(p0, p1, r, spacing=0.005) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    L = float(np.linalg.norm(d))
    z = d / L
    x = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    n_ax = max(2, int(np.ceil(L / spacing)) + 1)
    n_ang = max(4, int(np.ceil(2 * np.pi * r / spacing)))
    t = np.linspace(0, 1, n_ax)[:, None, None]
    a = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)[None, :, None]
    pts = p0 + t * d + r * (np.cos(a) * x + np.sin(a) * y)
    return pts.reshape(-1, 3)


def _sphere_surface(c, r, n=60, rng=None) -> np.ndarray:
    v = (rng or np.random.default_rng(0)).normal(size=(n, 3))
    return np.asarray(c) + r * v / np.linalg.norm(v, axis=1, keepdims=True)


def oracle_perception(scene, seq: int = 1) -> tuple[list[LabeledPointCloud], AppleList]:
    """Labeled clouds (world frame) from the scene's true geometry, and the true apples."""
    from pomona.sim.scene import pole_class

    rng = np.random.default_rng(scene.seed)
    parts: dict[int, list[np.ndarray]] = {int(c): [] for c in PixelClass}
    for b in scene.branches:
        parts[int(PixelClass.BRANCH)].append(_capsule_surface(b.p0_m, b.p1_m, b.radius_m))
    for w in scene.wires:
        parts[int(PixelClass.METAL_WIRE)].append(_capsule_surface(w.p0_m, w.p1_m, w.radius_m))
    for p in scene.poles:
        top = (p.base_m[0], p.base_m[1], p.base_m[2] + p.height_m)
        parts[int(pole_class(p))].append(_capsule_surface(p.base_m, top, p.radius_m, 0.01))
    for leaf in scene.leaves:
        R = frames.quat_xyzw_to_matrix(leaf.quat_xyzw)
        u = rng.uniform(-1, 1, (8, 2)) * np.array(leaf.size_m[:2])
        parts[int(PixelClass.LEAVES)].append(np.asarray(leaf.centre_m) + u @ R[:, :2].T)
    base = np.asarray(scene.station.base_m)
    apples, inst = [], []
    for a in scene.apples:
        pts = _sphere_surface(a.centre_m, a.radius_m, 80, rng)
        parts[int(PixelClass.APPLE)].append(pts)
        inst.append(np.full(len(pts), a.apple_id, np.int32))
        approach = np.asarray(a.centre_m) - base
        approach[2] = 0.0
        R = frames.frame_from_z_axis(approach / np.linalg.norm(approach), x_hint=(0.0, 0.0, 1.0))
        apples.append(AppleDetection(a.apple_id, np.asarray(a.centre_m, float), frames.matrix_to_quat_xyzw(R),
                                     float(a.radius_m), method="oracle"))
    clouds = []
    for cls, lst in parts.items():
        if not lst:
            continue
        xyz = np.concatenate(lst).astype(np.float32)
        ids = np.full(len(xyz), -1, np.int32)
        if cls == int(PixelClass.APPLE):
            ids = np.concatenate(inst)
        clouds.append(LabeledPointCloud(0, seq, "world", xyz, np.full(len(xyz), cls, np.uint8), ids))
    return clouds, AppleList(0, seq, apples)


def scene_config_for(scene):
    from pomona.services.planner.scene import SceneConfig, base_pose, cell_boxes

    st = scene.station
    return SceneConfig(base_pose_world=base_pose(st.base_m, st.base_yaw_rad),
                       crop_below_base_m=st.base_m[2] - 0.02,
                       static_boxes=cell_boxes(st.base_m[2], st.platform_centre_xy_m, st.platform_half_m,
                                               st.box.centre_m, st.box.inner_half_m, st.box.wall_height_m,
                                               st.box.wall_thickness_m),
                       box_drop_world_m=(st.box.centre_m[0], st.box.centre_m[1],
                                         st.box.centre_m[2] + st.box.wall_height_m + 0.13))


# ----------------------------------------------------------------------------- the run

def _configs():
    from pomona.services.planner.core import PlannerConfig

    return {"planner": PlannerConfig(), "baseline": PlannerConfig(simplify=False, direct_first=False,
                                                                   timing="trapezoid", ompl_range_rad=None)}


def run(seeds: list[int], max_apples: int | None = None, judge_on: bool = True, progress: bool = True,
        timeout_s: float = 5.0) -> dict:
    from pomona.services.planner import timing
    from pomona.services.planner.core import PlanFailure, Planner, build_problem
    from pomona.services.planner.scene import build_scene
    from pomona.sim import judge as sim_judge
    from pomona.sim.generate import START_JOINTS_RAD, generate_scene
    from pomona.sim.reachability import ReachabilityChecker
    from pomona.sim.world import World
    from tqdm import tqdm

    q_start = np.array(START_JOINTS_RAD)
    warm = False
    per: dict[str, list[dict]] = {k: [] for k in _configs()}
    reach_ms: list[float] = []
    scene_ms = []
    prepare_ms: dict[str, list[float]] = {}
    for seed in tqdm(seeds, desc="scenes", disable=not progress):
        sc = generate_scene(seed)
        clouds, apples = oracle_perception(sc)
        t0 = time.perf_counter()
        pscene = build_scene(scene_config_for(sc), clouds, apples)
        scene_ms.append((time.perf_counter() - t0) * 1e3)
        world = World(sc) if judge_on else None
        t_r = time.perf_counter()
        reach = ({aid: r.reachable for aid, r in ReachabilityChecker(world).check_all().items()}
                 if world is not None else {})
        reach_ms.append((time.perf_counter() - t_r) * 1e3)
        # the same test with CLEARANCE_M of room: apples that can be picked only by grazing a hard obstacle
        # are reachable above but not here
        roomy = ({aid: r.reachable for aid, r in
                  ReachabilityChecker(world, clearance_m=CLEARANCE_M).check_all().items()} if world is not None else {})
        ids = [a.apple_id for a in sc.apples][: max_apples or None]
        for name, cfg in _configs().items():
            planner = Planner(pscene, cfg)
            if not warm:  # the compiled loops (IK, certificate) are loaded before the first query is timed
                planner.warm_up()
                warm = True
            prepare_ms.setdefault(name, []).append(planner.prepare())
            for aid in ids:
                rec = {"seed": seed, "apple_id": aid, "reachable": bool(reach.get(aid, True)),
                       "reachable_with_clearance": bool(roomy.get(aid, True))}
                req = PlanRequest(f"{seed}-{aid}", q_start, "apple", apple_id=aid, timeout_s=timeout_s)
                n0, c0 = planner.n_checks, planner.check_time_s
                t1 = time.perf_counter()
                try:
                    res = planner.solve(build_problem(req, pscene, cfg))
                    segs = list(res.segments)
                    breq = PlanRequest(f"{seed}-{aid}-box", segs[-1].positions_rad[-1], "box", apple_id=aid,
                                       timeout_s=timeout_s)
                    t_apple = (time.perf_counter() - t1) * 1e3
                    bres = planner.solve(build_problem(breq, pscene, cfg))
                    segs += bres.segments
                    rec["ok"] = True
                    rec["info"] = {**res.info, **{f"box_{k}": v for k, v in bres.info.items()}}
                    rec["timings_ms"] = res.timings_ms
                except PlanFailure as exc:
                    rec["ok"] = False
                    rec["error"] = exc.error.value
                    rec["message"] = exc.message
                    segs = []
                    t_apple = (time.perf_counter() - t1) * 1e3
                dt = time.perf_counter() - t1
                rec["plan_ms"] = dt * 1e3
                rec["apple_plan_ms"] = t_apple
                rec["checks"] = planner.n_checks - n0
                rec["check_s"] = planner.check_time_s - c0
                if segs:
                    rec["trajectory_s"] = float(sum(s.duration_s for s in segs))
                    rec["segment_s"] = {s.label: float(s.duration_s) for s in segs}
                    rec["segment_lower_bound_s"] = {
                        s.label: float(timing.lower_bound_s(s.positions_rad[0], s.positions_rad[-1], req.speed_scale))
                        for s in segs}
                    lb = sum(timing.lower_bound_s(s.positions_rad[0], s.positions_rad[-1], req.speed_scale)
                             for s in segs)
                    rec["lower_bound_s"] = float(lb)
                    rec["path_length_rad"] = float(sum(np.abs(np.diff(s.positions_rad, axis=0)).sum() for s in segs))
                    rec["limit_violations"] = sum(len(timing.check_limits(s, req.speed_scale)) for s in segs)
                    if world is not None:  # the twin's judge: execute each segment, record every contact
                        hard: set[str] = set()
                        soft: set[str] = set()
                        for s in segs:
                            world.set_arm(s.positions_rad[0])
                            jd = sim_judge.execute(world, s)
                            if not jd.success:
                                hard.add(f"refused: {jd.message}")
                            for c in jd.contacts:
                                (hard if c.hard else soft).add(f"{s.label}:{c.link}~{c.object_name}")
                        world.set_arm(q_start)
                        rec["gt_hard"] = sorted(hard)
                        rec["gt_soft"] = sorted(soft)
                per[name].append(rec)
    return {"per_query": per, "scene_build_ms": scene_ms, "prepare_ms": prepare_ms, "reachability_ms": reach_ms}


def summarise(recs: list[dict]) -> dict:
    ok = [r for r in recs if r["ok"]]
    reach = [r for r in recs if r["reachable"]]
    t = np.array([r["plan_ms"] for r in recs]) if recs else np.zeros(1)
    tr = np.array([r["plan_ms"] for r in reach]) if reach else np.zeros(1)
    checks = sum(r["checks"] for r in recs)
    return {
        "queries": len(recs),
        # harvest query (apple + box) time over the apples the twin says are reachable
        "plan_ms": {"median": float(np.median(tr)), "p95": float(np.percentile(tr, 95)), "mean": float(np.mean(tr))},
        "plan_ms_all_queries": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))},
        "apple_plan_ms": {"median": float(np.median([r["apple_plan_ms"] for r in recs]))},
        "success_rate_reachable": (sum(r["ok"] for r in reach) / len(reach)) if reach else None,
        "success_rate_all": len(ok) / len(recs) if recs else None,
        # on the apples the twin finds reachable with CLEARANCE_M of room (runs before it lack the field)
        "success_rate_reachable_with_clearance": (sum(r["ok"] for r in roomy) / len(roomy))
        if (roomy := [r for r in recs if r.get("reachable_with_clearance")]) else None,
        "reachable_with_clearance": len(roomy),
        "clearance_m": CLEARANCE_M,
        "reachable": len(reach),
        "checks_per_s": checks / cs if (cs := sum(r["check_s"] for r in recs)) > 0 else None,
        "checks_share_of_plan_time": (sum(r["check_s"] for r in recs) / (t.sum() / 1e3)) if t.sum() > 0 else None,
        "plan_ms_success": {"median": float(np.median(ts)), "p95": float(np.percentile(ts, 95))}
        if (ts := [r["plan_ms"] for r in ok]) else None,
        "trajectory_s": {"mean": float(np.mean([r["trajectory_s"] for r in ok])) if ok else None},
        "lower_bound_ratio": {"mean": float(np.mean([r["trajectory_s"] / r["lower_bound_s"] for r in ok]))
                              if ok else None},
        "path_length_rad": {"mean": float(np.mean([r["path_length_rad"] for r in ok])) if ok else None},
        "ground_truth_collisions": sum(1 for r in ok if r.get("gt_hard")),
        "soft_contacts": sum(1 for r in ok if r.get("gt_soft")),
        "limit_violations": sum(r.get("limit_violations", 0) for r in ok),
        "errors": {e: sum(1 for r in recs if r.get("error") == e) for e in {r.get("error") for r in recs} if e},
        "direct_fraction": (sum(1 for r in ok if r.get("info", {}).get("direct")) / len(ok)) if ok else None,
    }


def checker_microbench(seed: int, n: int = 3000) -> dict:
    """Collision checks per second on one scene: the checker one call per configuration (the certificate,
    then coal where it cannot certify), coal batched (one call for all, as an edge check does, without the
    certificate), the certificate alone, and the independent python-fcl/KD-tree validator, on the same
    random configurations (uniform in the joint limits, about half of them colliding)."""
    from pomona.common import robot_description as rd
    from pomona.services.planner.core import Planner
    from pomona.services.planner.scene import build_scene
    from pomona.services.planner.validator import TrajectoryValidator
    from pomona.sim.generate import generate_scene

    sc = generate_scene(seed)
    clouds, apples = oracle_perception(sc)
    ps = build_scene(scene_config_for(sc), clouds, apples)
    chk = Planner(ps).checker(None)
    qs = np.random.default_rng(0).uniform(rd.lower_limits_rad(), rd.upper_limits_rad(), (n, 6))
    t0 = time.perf_counter()
    single = [chk.in_collision(q) for q in qs]
    t1 = time.perf_counter()
    import pinocchio as pin

    batch = pin.computeCollisionsInParallel(1, chk.pool, np.asfortranarray(qs.T), True, False)
    t2 = time.perf_counter()
    val = TrajectoryValidator(ps, None)
    t3 = time.perf_counter()
    val.hits(qs[: n // 3])  # batched FK + KD-tree + fcl on bounding-box overlaps
    t4 = time.perf_counter()
    out = {"seed": seed, "configs": n, "colliding_fraction": float(np.mean(single)),
           "checker_single_per_s": n / (t1 - t0), "coal_batched_per_s": n / (t2 - t1),
           "batch_agrees_with_single": bool(np.array_equal(np.asarray(batch, bool), np.asarray(single, bool))),
           "validator_per_s": (n // 3) / (t4 - t3), "hard_voxels": ps.n_hard_voxels}
    if chk.certifier is not None:  # the free-space certificate alone, on the same configurations
        cfg = chk.config
        t5 = time.perf_counter()
        cert = chk.certifier.free(qs, cfg.pad_m, cfg.self_pad_m)
        t6 = time.perf_counter()
        out.update(certificate_per_s=n / (t6 - t5), certified_fraction=float(np.mean(cert)),
                   certified_of_free=float(np.sum(cert) / max(1, n - int(np.sum(single)))),
                   certified_but_colliding=int(np.sum(cert & np.asarray(single, bool))))
    return out


def plot(raw: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, colour in (("planner", "tab:green"), ("baseline", "tab:grey")):
        ok = [r for r in raw["per_query"][name] if r["ok"]]
        if not ok:
            continue
        ax[0].hist([r["plan_ms"] for r in ok], bins=30, alpha=0.6, color=colour, label=f"{name} (n={len(ok)})")
        ax[1].scatter([r["lower_bound_s"] for r in ok], [r["trajectory_s"] for r in ok], s=12, color=colour,
                      label=name)
    ax[0].set_xlabel("plan time per harvest query, incl. box move (ms)")
    ax[0].set_ylabel("queries")
    ax[0].legend()
    lim = ax[1].get_xlim()
    ax[1].plot(lim, lim, "k--", lw=0.8, label="lower bound")
    ax[1].plot(lim, [1.3 * v for v in lim], "r:", lw=0.8, label="1.3 x lower bound")
    ax[1].set_xlabel("lower bound (s)")
    ax[1].set_ylabel("trajectory duration (s)")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="pomona bench planner", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1000-1009", help="held-out scene seeds: 1000-1029 or 4,8,15")
    ap.add_argument("--out", default="bench_out/planner", help="output folder (planner.json)")
    ap.add_argument("--max-apples", type=int, default=None, help="apples per scene (default all)")
    ap.add_argument("--no-judge", action="store_true", help="skip the ground-truth judge")
    ap.add_argument("--timeout", type=float, default=5.0, help="PlanRequest.timeout_s per query (s)")
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    raw = run(seeds, args.max_apples, not args.no_judge, timeout_s=args.timeout)
    out = {"planner": summarise(raw["per_query"]["planner"]),
           "baseline": summarise(raw["per_query"]["baseline"]),
           "scene_build_ms": {"median": float(np.median(raw["scene_build_ms"]))},
           "scene_prepare_ms": {k: float(np.median(v)) for k, v in raw["prepare_ms"].items()},
           "timeout_s": args.timeout, "load_average_at_end": os.getloadavg(),
           "seeds": seeds, "machine": f"{platform.node()} {platform.processor() or platform.machine()} "
                                      f"{os.cpu_count()} cpus", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    out["checker_microbench"] = checker_microbench(seeds[0])
    out.update({k: out["planner"][k] for k in ("plan_ms", "success_rate_reachable", "checks_per_s", "trajectory_s",
                                               "lower_bound_ratio", "ground_truth_collisions")})
    d = Path(args.out)
    d.mkdir(parents=True, exist_ok=True)
    (d / "planner.json").write_text(json.dumps(out, indent=2))
    (d / "planner_queries.json").write_text(json.dumps(raw, indent=1, default=str))
    plot(raw, d / "planner.png")
    print(json.dumps({k: out[k] for k in ("planner", "baseline")}, indent=2))
    return 0
