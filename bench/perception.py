"""``pomona bench perception``: scene-update speed and apple accuracy on held-out twin scenes.

    pomona bench perception --seeds 1000-1019 --out DIR [--mode auto|model|oracle] [--weights P]
                            [--device cpu|cuda] [--backend auto|torch|onnx] [--threads N] [--repeats N]

For each seed the twin (``pomona sim``, started here as its own process unless ``--robot-id``
names a running one) is reset to the generated scene, and one labelled render at the start
pose is fetched (``ks.sim_render`` with labels) with its ground truth (``ks.sim_ground_truth``).
The scene update then runs in this process, timed stage by stage: inference (the model, or in
oracle mode the ground-truth labels), masks, deprojection, apples, and publish (encoding and
putting the clouds, apple list, label image and summary on a zenoh session). Capture is
excluded, as the issue asks. ``--mode auto`` uses the model when the shipped weights exist and
the oracle otherwise; the JSON says which (``segmentation``).

Accuracy: every estimated apple is matched to a twin apple (oracle: by id; model: the twin
instance with the largest overlap, IoU >= 0.5) and its centre and radius errors are taken for
both estimators on the same points: ``robust`` and ``thesis_baseline``. Unmatched estimates
(false positives, fragments) have no error there; ``all_estimates_nearest_centre_mm`` gives,
for every estimate, the distance to the nearest true apple centre.

Detections that reach the queue (those the plausibility check of ``apples.PlausibilityConfig`` lets
through) are summarised apart: ``queued_centre_error_mm``, ``queued_nearest_centre_mm`` and
``false_detections`` (queued detections more than 20 mm from every true apple centre);
``rejected_estimates`` counts the others. ``--no-plausibility`` queues every fitted apple.

Writes ``DIR/perception.json`` and ``DIR/perception_errors.png`` (error CDFs).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import platform
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from pomona.common import seeds as seeds_mod
from pomona.common.codec import Message, decode, peek_schema
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleList,
    ErrorReply,
    SceneUpdateSummary,
    SimGroundTruth,
    SimRenderReply,
    SimRequest,
)
from pomona.common.transport import LivenessWatcher, RemoteError, TransportError, open_session, query
from pomona.services.perception import apples as ap
from pomona.services.perception import sphere_kernel
from pomona.services.perception.backends import BACKENDS
from pomona.services.perception.depth_grouping import add_arguments as add_depth_grouping_arguments
from pomona.services.perception.depth_grouping import config_from_args as depth_grouping_config
from pomona.services.perception.masks import Segmentation, as_segmentation
from pomona.services.perception.oracle import segmentation_from_render
from pomona.services.perception.pipeline import PerceptionConfig, SceneUpdate, run_scene_update

THESIS_UPDATE_SCENE_MS = 6840.0
FALSE_DETECTION_MM = 20.0
STAGES = ("inference", "depth_grouping", "masks", "deprojection", "apples", "publish")


def parse_seeds(text: str) -> list[int]:
    """``--seeds`` for this command line: the shared parser, exiting with its reason."""
    try:
        return seeds_mod.parse_seeds(text)
    except seeds_mod.SeedListError as exc:
        raise SystemExit(f"--seeds: {exc}") from None


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"median": None, "p90": None, "mean": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "mean": float(a.mean()), "n": int(a.size)}


# --------------------------------------------------------------------------- the twin over zenoh

class Twin:
    """The twin's documented queries: reset to a seed, labelled render, ground truth."""

    def __init__(self, session: zenoh.Session, ks: KeySpace, timeout_s: float = 120.0) -> None:
        self.session, self.ks, self.timeout_s = session, ks, timeout_s

    def reset(self, seed: int) -> None:
        for reply in self.session.get(self.ks.sim_reset, payload=SimRequest(action="reset", seed=seed).encode(),
                                      timeout=self.timeout_s):
            if reply.ok is None:
                raise TransportError(self.ks.sim_reset, "error reply to reset")
            payload = reply.ok.payload.to_bytes()
            if peek_schema(payload) == ErrorReply.SCHEMA:
                raise RemoteError(self.ks.sim_reset, decode(payload, ErrorReply))
            return
        raise TransportError(self.ks.sim_reset, f"no reply to reset within {self.timeout_s} s")

    def render(self) -> SimRenderReply:
        return query(self.session, self.ks.sim_render, SimRequest(action="render", with_labels=True), SimRenderReply,
                     self.timeout_s)

    def ground_truth(self) -> SimGroundTruth:
        return query(self.session, self.ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth,
                     self.timeout_s)


def start_twin(robot_id: str, seed: int) -> subprocess.Popen:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "osmesa")
    return subprocess.Popen([sys.executable, "-m", "pomona.cli", "sim", "--seed", str(seed), "--robot-id", robot_id],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)


# --------------------------------------------------------------------------- one frame

@dataclass
class FrameResult:
    seed: int
    timings_ms: dict[str, float]
    n_detections: int
    n_visible: int
    errors: list[dict[str, Any]]
    nearest: list[dict[str, Any]]


def match_instances(seg: Segmentation, truth_instance: np.ndarray, min_iou: float = 0.5) -> dict[int, int]:
    """Predicted instance id -> twin apple id, by largest overlap with IoU >= ``min_iou``."""
    out: dict[int, int] = {}
    pred = seg.instance_map
    sel = (pred >= 0) & (truth_instance >= 0)
    if not sel.any():
        return out
    pairs, counts = np.unique(np.stack([pred[sel], truth_instance[sel]], axis=1), axis=0, return_counts=True)
    p_ids, p_area = np.unique(pred[pred >= 0], return_counts=True)
    t_ids, t_area = np.unique(truth_instance[truth_instance >= 0], return_counts=True)
    pa, ta = dict(zip(p_ids.tolist(), p_area.tolist(), strict=True)), dict(zip(t_ids.tolist(), t_area.tolist(), strict=True))
    best: dict[int, tuple[float, int]] = {}
    for (p, t), inter in zip(pairs.tolist(), counts.tolist(), strict=True):
        iou = inter / (pa[p] + ta[t] - inter)
        if iou >= min_iou and iou > best.get(p, (0.0, -1))[0]:
            best[p] = (iou, t)
    return {p: t for p, (_, t) in best.items()}


def publish_cost(session: zenoh.Session, ks: KeySpace, result: SceneUpdate) -> float:
    """Milliseconds to encode and put what the service publishes after an update."""
    t0 = time.perf_counter()
    msgs: list[tuple[str, Message]] = [(ks.perception_cloud(c), cl) for c, cl in result.clouds_world.items()]
    msgs.append((ks.perception_apples, AppleList(stamp_ns=result.stamp_ns, seq=result.frame_seq,
                                                 apples=result.detections)))
    msgs.append((ks.perception_labels, result.labels))
    msgs.append((ks.perception_summary, SceneUpdateSummary(stamp_ns=result.stamp_ns, seq=result.frame_seq, success=True,
                                                           n_apples=len(result.detections),
                                                           points_per_class=result.points_per_class(),
                                                           timings_ms=dict(result.timings_ms))))
    for key, msg in msgs:
        session.put(key, msg.encode())
    return 1e3 * (time.perf_counter() - t0)


def run_frame(seed: int, render: SimRenderReply, truth: SimGroundTruth, segment: Any, cfg: PerceptionConfig,
              session: zenoh.Session, ks: KeySpace, repeats: int) -> FrameResult:
    frame = render.frame
    oracle = segmentation_from_render(render)
    runs: list[dict[str, float]] = []
    result: SceneUpdate | None = None
    seg: Segmentation = oracle
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        seg = oracle if segment is None else segment(frame)
        t1 = time.perf_counter()
        result = run_scene_update(frame, seg, cfg)
        timings = {"inference": 1e3 * (t1 - t0), "depth_grouping": result.timings_ms.get("depth_grouping", 0.0),
                   "masks": result.timings_ms["masks"],
                   "deprojection": result.timings_ms["deprojection"],
                   "apples": result.timings_ms["apples"] + result.timings_ms.get("labels", 0.0)}
        timings["publish"] = publish_cost(session, ks, result)
        timings["total_excl_capture"] = sum(timings[s] for s in STAGES)
        timings["process_cpu"] = 1e3 * (time.process_time() - c0)  # all threads of this process
        runs.append(timings)
    assert result is not None
    timings = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    # the estimates' instance ids are those of the segmentation the scene update used (regrouped by depth)
    mapping = {e.instance_id: e.instance_id for e in result.estimates} if segment is None else \
        match_instances(result.segmentation or seg, oracle.instance_map)
    by_id = {a.apple_id: a for a in truth.apples}
    visible_ids, visible_px = np.unique(oracle.instance_map[oracle.instance_map >= 0], return_counts=True)
    errors = []
    for est in result.estimates:
        tid = mapping.get(est.instance_id)
        if tid is None or tid not in by_id:
            continue
        gt = by_id[tid]
        row: dict[str, Any] = {"seed": seed, "apple_id": int(tid), "n_points": est.n_points,
                               "queued": est.rejected is None,
                               "visible_px": int(visible_px[visible_ids == tid][0]) if tid in visible_ids else 0,
                               "true_radius_m": gt.radius_m}
        for m, fit in est.fits_world.items():
            row[f"{m}_centre_mm"] = 1e3 * float(np.linalg.norm(fit.centre_m - gt.centre_world_m))
            row[f"{m}_radius_mm"] = 1e3 * abs(fit.radius_m - gt.radius_m)
        errors.append(row)
    # every estimate, matched or not: distance to the nearest true apple centre (false positives and
    # fragments of one apple included, so the matched-only errors above are not the whole story)
    centres = np.array([a.centre_world_m for a in truth.apples]) if truth.apples else np.zeros((0, 3))
    nearest = []
    for est in result.estimates:
        row = {"seed": seed, "instance_id": est.instance_id, "matched": est.instance_id in mapping,
               "queued": est.rejected is None, "rejected": est.rejected}
        for m, fit in est.fits_world.items():
            d = np.linalg.norm(centres - fit.centre_m, axis=1) if len(centres) else np.array([np.inf])
            row[f"{m}_nearest_centre_mm"] = 1e3 * float(d.min())
        nearest.append(row)
    n_visible = int((visible_px >= cfg.min_apple_pixels).sum())
    return FrameResult(seed, timings, len(result.detections), n_visible, errors, nearest)


# --------------------------------------------------------------------------- report

def summarise(results: list[FrameResult], meta: dict[str, Any]) -> dict[str, Any]:
    totals = [r.timings_ms["total_excl_capture"] for r in results]
    per_stage = {s: _stats([r.timings_ms[s] for r in results]) for s in STAGES}
    errors = [e for r in results for e in r.errors]
    out: dict[str, Any] = dict(meta)
    out["update_scene_ms"] = {**_stats(totals), "per_stage": per_stage, "capture_excluded": True,
                              "thesis_ms": THESIS_UPDATE_SCENE_MS,
                              "speedup_vs_thesis": THESIS_UPDATE_SCENE_MS / float(np.median(totals)) if totals else None}
    out["update_scene_process_cpu_ms"] = _stats([r.timings_ms["process_cpu"] for r in results])
    out["inference_ms"] = per_stage["inference"]
    out["centre_error_mm"] = {m: _stats([e[f"{m}_centre_mm"] for e in errors]) for m in ap.METHODS}
    out["radius_error_mm"] = {m: _stats([e[f"{m}_radius_mm"] for e in errors]) for m in ap.METHODS}
    nearest = [e for r in results for e in r.nearest]
    out["all_estimates_nearest_centre_mm"] = {m: _stats([e[f"{m}_nearest_centre_mm"] for e in nearest])
                                              for m in ap.METHODS}
    out["apples"] = {"matched": len(errors), "detections": sum(r.n_detections for r in results),
                     "visible_in_truth": sum(r.n_visible for r in results)}
    out["targets"] = {"update_scene_ms_median": 150.0, "inference_ms_median": 60.0, "centre_error_mm_median": 5.0,
                      "radius_error_mm_median": 3.0}
    out["frames"] = [{"seed": r.seed, "timings_ms": r.timings_ms, "n_detections": r.n_detections,
                      "n_visible": r.n_visible} for r in results]
    out["per_apple"] = errors
    out["per_estimate"] = nearest
    far = [e for e in nearest if e["robust_nearest_centre_mm"] > 10.0]
    out["estimates_over_10mm_from_any_apple"] = {"n": len(far), "of": len(nearest)}
    # what reaches the queue (the plausibility check rejects the rest, see apples.PlausibilityConfig)
    method = meta.get("config", {}).get("method", ap.ROBUST)
    queued = [e for e in nearest if e["queued"]]
    out["queued_centre_error_mm"] = {m: _stats([e[f"{m}_centre_mm"] for e in errors if e["queued"]])
                                     for m in ap.METHODS}
    out["queued_nearest_centre_mm"] = _stats([e[f"{method}_nearest_centre_mm"] for e in queued])
    out["false_detections"] = {
        "max_dist_mm": FALSE_DETECTION_MM, "of": len(queued),
        "n": sum(e[f"{method}_nearest_centre_mm"] > FALSE_DETECTION_MM for e in queued),
        "n_over_10mm": sum(e[f"{method}_nearest_centre_mm"] > 10.0 for e in queued),
        "definition": f"queued detections whose {method} centre is more than max_dist_mm from every true apple centre",
    }
    rejected = [e for e in nearest if not e["queued"]]
    out["rejected_estimates"] = {
        "n": len(rejected), "of": len(nearest),
        "within_10mm_of_a_true_apple": sum(e[f"{method}_nearest_centre_mm"] <= 10.0 for e in rejected),
        "by_check": dict(Counter(str(e["rejected"]).split(":")[0].split()[-1] for e in rejected)),
    }
    return out


def plot_errors(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errs = report["per_apple"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, kind, label in ((axes[0], "centre", "centre error (mm)"), (axes[1], "radius", "radius error (mm)")):
        for m in ap.METHODS:
            v = np.sort(np.maximum([e[f"{m}_{kind}_mm"] for e in errs], 0.01))  # log axis: floor at 0.01 mm
            if v.size:
                ax.plot(v, np.arange(1, v.size + 1) / v.size, label=m)
        ax.axvline(5.0 if kind == "centre" else 3.0, color="grey", ls="--", lw=0.8, label="target")
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of apples")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"apple estimates on twin seeds ({report['segmentation']} segmentation, {len(errs)} apples)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- main

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona bench perception", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1000-1009", help="twin seeds, e.g. 1000-1019,1030 (held out: >= 1000)")
    p.add_argument("--out", required=True, help="output folder (perception.json, perception_errors.png)")
    p.add_argument("--mode", choices=("auto", "model", "oracle"), default="auto")
    p.add_argument("--weights", help="model weights; default: the shipped models/pomona_segnet.pt")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="CPU threads for inference (default 1)")
    p.add_argument("--backend", choices=BACKENDS, default="auto", help="inference backend (auto: onnx on CPU when onnxruntime is installed)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per frame (the median is kept)")
    p.add_argument("--robot-id", help="use a twin already running under this robot id instead of starting one")
    p.add_argument("--no-plausibility", action="store_true",
                   help="queue every fitted apple (no plausibility check; the behaviour before it existed)")
    add_depth_grouping_arguments(p)
    return p


def _segmenter(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    from pomona.services.perception.infer import DEFAULT_WEIGHTS, Segmenter

    weights = Path(args.weights or os.environ.get("POMONA_SEG_WEIGHTS") or DEFAULT_WEIGHTS)
    if args.mode == "oracle" or (args.mode == "auto" and not weights.is_file()):
        why = "asked for" if args.mode == "oracle" else f"no weights at {weights}"
        return None, {"segmentation": "oracle", "segmentation_note": f"twin ground-truth labels ({why})"}
    seg = Segmenter(weights, device=args.device, num_threads=args.threads, backend=args.backend)

    def segment(frame: Any) -> Segmentation:
        return as_segmentation(seg.infer(frame.color), source="model")

    return segment, {"segmentation": "model", "model": {"weights": str(seg.weights_path), "sha256": seg.sha256,
                                                         "device": args.device, "threads": args.threads,
                                                         "backend": seg.backend}}


def _config(args: argparse.Namespace) -> PerceptionConfig:
    grouping = depth_grouping_config(args)
    return PerceptionConfig(plausibility=ap.PlausibilityConfig(enabled=not args.no_plausibility),
                            depth_grouping=grouping)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    seeds = parse_seeds(args.seeds)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        import torch

        torch.set_num_threads(args.threads)
    except ImportError:
        pass
    if args.repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    load_start = os.getloadavg()[0]
    segment, seg_meta = _segmenter(args)
    sphere_kernel.warm_up()  # as the service does at start: no compile inside a timed update
    robot_id = args.robot_id or f"bench{os.getpid()}"
    ks = KeySpace(robot_id)
    session = open_session()
    twin_proc = None if args.robot_id else start_twin(robot_id, seeds[0])
    from tqdm import tqdm

    results: list[FrameResult] = []
    try:
        if twin_proc is not None:
            watcher = LivenessWatcher(session, ks)
            try:
                watcher.wait_for(["sim"], 180.0)
            finally:
                watcher.undeclare()
        twin = Twin(session, ks)
        cfg = _config(args)
        for seed in tqdm(seeds, desc="perception bench", unit="scene"):
            twin.reset(seed)
            truth = twin.ground_truth()
            render = twin.render()
            results.append(run_frame(seed, render, truth, segment, cfg, session, ks, args.repeats))
    finally:
        if twin_proc is not None:
            twin_proc.send_signal(signal.SIGTERM)
            try:
                twin_proc.wait(30)
            except subprocess.TimeoutExpired:
                twin_proc.kill()
        session.close()
    meta = {
        "benchmark": "perception", "seeds": seeds, "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_1m_start_end": [load_start, os.getloadavg()[0]]},
        "command": "pomona bench perception " + " ".join(argv if argv is not None else sys.argv[1:]),
        "config": {"apple_erosion_px": PerceptionConfig.apple_erosion_px, "voxel_m": PerceptionConfig.voxel_m,
                   "baseline_shift_m": ap.BaselineConfig.shift_m, "method": _config(args).method,
                   "plausibility": dataclasses.asdict(_config(args).plausibility),
                   "depth_grouping": _config(args).depth_grouping.enabled,
                   "depth_grouping_steps": args.depth_grouping_steps}, **seg_meta,
    }
    report = summarise(results, meta)
    (out_dir / "perception.json").write_text(json.dumps(report, indent=2))
    plot_errors(report, out_dir / "perception_errors.png")
    u, c, r = report["update_scene_ms"], report["centre_error_mm"], report["radius_error_mm"]
    print(f"segmentation: {report['segmentation']}; frames {len(results)}; apples matched {report['apples']['matched']}")
    print(f"update_scene (capture excluded): median {u['median']:.1f} ms, p90 {u['p90']:.1f} ms "
          f"(thesis {THESIS_UPDATE_SCENE_MS:.0f} ms)")
    for s in STAGES:
        print(f"  {s:13s} median {u['per_stage'][s]['median']:.1f} ms")
    for m in ap.METHODS:
        print(f"{m:16s} centre error median {c[m]['median']} mm p90 {c[m]['p90']} mm; "
              f"radius error median {r[m]['median']} mm p90 {r[m]['p90']} mm")
    fd, rj = report["false_detections"], report["rejected_estimates"]
    print(f"queued {fd['of']} detections: {fd['n']} more than {fd['max_dist_mm']:.0f} mm from every true apple "
          f"({fd['n_over_10mm']} over 10 mm); queued nearest-centre p90 {report['queued_nearest_centre_mm']['p90']} mm; "
          f"rejected {rj['n']} of {rj['of']} estimates ({rj['within_10mm_of_a_true_apple']} within 10 mm of an apple)")
    print(f"wrote {out_dir / 'perception.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
