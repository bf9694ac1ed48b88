"""``pomona bench harvest``: the whole system, measured the way the thesis measured its robot (table 6.6).

For each scene (a generated seed, or any scene file in the documented format) the full stack
runs as separate processes (twin, camera, perception, planner, arm, orchestrator) and
harvests until no apple is left. The twin is the judge: the reachable apples of each scene,
the true centre of each tried apple, contacts, and whether an apple landed in the box.

Writes ``DIR/results.json`` (one block per perception mode, see :func:`metrics`),
``DIR/table.md`` (the shape of the thesis's table 6.6, the thesis's values beside ours),
``DIR/cycle_time_hist.png``, ``DIR/stage_breakdown.png`` and the raw attempt records
``DIR/<mode>/<scene>.jsonl``.

Definitions (thesis section 6.2.2, table 6.6):

- motion time: planning, execution to the apple, grasp, planning and execution to the box, per
  placed apple: planning is compute wall time, motions are robot time (simulated in the twin);
- full cycle: everything the robot did during the run (all motions, all planning, all scene
  updates, home moves and failed tries included) divided by the apples placed;
- apples per minute: lower = 60 / (motion + scene update) (one scene update per apple); upper
  = 60 / (motion + scene update / apples detected per scene update) (all apples of one update
  are picked; the thesis's 5.3252 implies 5.3 apples per inference);
- success: placed / attempts (the thesis's 79.2 %), placed / attempts that moved the arm (a
  detected apple out of reach costs an attempt that only plans), and the twin's reachable apples
  placed / its reachable apples (an apple the twin calls unreachable that was placed anyway is
  counted apart, as ``placed_unreachable``, not in the success rate: before 2026-12-17 it was
  counted in, which put 1-7 points on the rate);
- hard collision rate: attempts with at least one hard contact / attempts (also over the attempts
  in which the arm moved: a failed plan moves nothing and cannot collide);
- repeatability: the std of the estimated centre of the same true apple over its attempts.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pomona.common.seeds import parse_seeds

THESIS: dict[str, Any] = {  # table 6.6 and section 6.2.2 of the thesis
    "motion_time_s": {"mean": 9.9832, "q1": 7.8607, "q3": 11.4904, "std": 2.8259},
    "scene_update_s": {"mean": 6.8382, "std": 1.1210},
    "apples_per_min": {"lower": 3.5669, "upper": 5.3252},
    "hard_collision_rate": 0.0891,
    "success_rate_attempts": 0.7921,
    "repeatability_std_cm": {"x": 1.4694, "y": 1.7841, "z": 1.5809, "all": 2.8003},
}
TARGETS = {"success_rate_reachable": 0.95, "hard_collision_rate": 0.01, "motion_time_s": 6.0, "scene_update_ms": 150.0}


@dataclass(frozen=True)
class SceneRun:
    scene: str
    n_apples: int
    reachable: int
    summary: dict[str, Any]  # the orchestrator's --summary
    attempts: list[dict[str, Any]]
    wall_s: float
    error: str = ""
    reachable_ids: tuple[int, ...] | None = None  # the twin's reachable apple ids (None: not recorded)


def _q(values: list[float], q: float) -> float | None:
    return float(np.quantile(np.asarray(values), q)) if values else None


def _mean(values: list[float]) -> float | None:
    return float(statistics.fmean(values)) if values else None


def metrics(runs: list[SceneRun]) -> dict[str, Any]:
    """The figures of one perception mode over scenes (pure; see the module doc for definitions)."""
    att = [a for r in runs for a in r.attempts]
    moving = [a for a in att if float(a.get("robot_time_s", 0.0)) > 0.0]  # tries in which the arm moved
    placed = [a for a in att if a.get("placed")]
    motion = [float(a["motion_time_s"]) for a in placed]
    updates = [u for r in runs for u in r.summary.get("stats", {}).get("scene_updates", [])]
    upd_ms = [float(u["update_ms"]) for u in updates]
    with_apples = [int(u["n_apples"]) for u in updates if int(u["n_apples"]) > 0]
    robot_s = sum(float(r.summary.get("stats", {}).get("robot_s", 0.0)) for r in runs)
    planning_s = sum(float(r.summary.get("stats", {}).get("planning_s", 0.0)) for r in runs)
    execute_wall_s = sum(float(r.summary.get("stats", {}).get("execute_wall_s", 0.0)) for r in runs)
    update_s_total = sum(upd_ms) / 1e3
    reachable = sum(r.reachable for r in runs)
    errors = [1e3 * float(a["position_error_m"]) for a in att if a.get("position_error_m") is not None]
    m_motion = _mean(motion)
    m_update_s = (_mean(upd_ms) or 0.0) / 1e3
    per_update = _mean([float(n) for n in with_apples]) or 1.0
    apm: dict[str, float | None] = {"lower": None, "upper": None, "apples_per_scene_update": per_update}
    if m_motion:
        apm["lower"] = 60.0 / (m_motion + m_update_s)
        apm["upper"] = 60.0 / (m_motion + m_update_s / per_update)
    # repeatability: std of the estimates of one true apple (attempts of the same apple)
    by_apple: dict[tuple[str, int], list[list[float]]] = {}
    for r in runs:
        for a in r.attempts:
            if a.get("true_apple_id") is not None and a.get("estimated_centre_world_m") is not None:
                by_apple.setdefault((r.scene, int(a["true_apple_id"])), []).append(a["estimated_centre_world_m"])
    # only distinct estimates count (the tries of one scene update share one estimate)
    distinct = [np.unique(np.round(np.asarray(v), 6), axis=0) for v in by_apple.values()]
    stds = [np.std(v, axis=0) for v in distinct if len(v) >= 2]
    rep = None
    if stds:
        s = np.mean(np.asarray(stds), axis=0) * 100.0
        rep = {"x": float(s[0]), "y": float(s[1]), "z": float(s[2]), "n_apples": len(stds)}
    stage: dict[str, float] = {}
    for a in placed:
        for k, v in (a.get("stage_times_s") or {}).items():
            stage[k] = stage.get(k, 0.0) + float(v) / len(placed)
    outcomes: dict[str, int] = {}
    for a in att:
        outcomes[a["outcome"]] = outcomes.get(a["outcome"], 0) + 1
    n_placed = len(placed)
    if any(r.reachable_ids is None for r in runs if r.reachable):
        missing = [r.scene for r in runs if r.reachable and r.reachable_ids is None]
        raise ValueError(f"metrics: scenes {missing} have reachable apples but no reachable_ids "
                         "(which apples the twin calls reachable); re-run or aggregate them from their files")
    placed_reachable = sum(1 for r in runs for a in r.attempts if a.get("placed")
                           and a.get("true_apple_id") is not None and int(a["true_apple_id"]) in (r.reachable_ids or ()))
    return {
        "scenes": len(runs),
        "scene_errors": [f"{r.scene}: {r.error}" for r in runs if r.error],
        "apples": sum(r.n_apples for r in runs),
        "attempts": len(att),
        "placed": n_placed,
        "reachable": reachable,
        "outcomes": outcomes,
        "success_rate_attempts": n_placed / len(att) if att else None,
        "success_rate_reachable": placed_reachable / reachable if reachable else None,
        "placed_reachable": placed_reachable,
        "placed_unreachable": n_placed - placed_reachable,
        "success_rate_moving": n_placed / len(moving) if moving else None,
        "hard_collision_rate": sum(1 for a in att if int(a.get("hard_contacts", 0)) > 0) / len(att) if att else None,
        "hard_collision_rate_moving": (sum(1 for a in moving if int(a.get("hard_contacts", 0)) > 0) / len(moving)
                                       if moving else None),
        "attempts_moving": len(moving),
        "soft_contacts": sum(int(a.get("soft_contacts", 0)) for a in att),
        "soft_contacts_per_attempt": _mean([float(a.get("soft_contacts", 0)) for a in att]),
        "motion_time_s": {"mean": m_motion, "q1": _q(motion, 0.25), "q3": _q(motion, 0.75),
                          "std": float(np.std(motion, ddof=1)) if len(motion) > 1 else None, "n": len(motion)},
        "cycle_time_s": {"mean": (robot_s + planning_s + update_s_total) / n_placed if n_placed else None,
                         "definition": "(all robot time + all planning + all scene updates) / placed"},
        "scene_update_ms": {"median": _q(upd_ms, 0.5), "mean": _mean(upd_ms), "n": len(upd_ms)},
        "apples_per_min": apm,
        "position_error_mm": {"median": _q(errors, 0.5), "p90": _q(errors, 0.9), "n": len(errors)},
        "repeatability_std_cm": rep,
        "stage_mean_s": stage,
        "time_split_s": {"robot_time_total": robot_s, "planning_compute_total": planning_s,
                         "scene_update_compute_total": update_s_total,
                         "twin_execute_wall_total": execute_wall_s,
                         "bench_wall_total": sum(r.wall_s for r in runs)},
    }


def _fmt(v: Any, fmt: str = "{:.2f}", scale: float = 1.0) -> str:
    if v is None:
        return "—"
    return fmt.format(v * scale)


def markdown_table(results: dict[str, dict[str, Any]]) -> str:
    """Table 6.6's rows, the thesis's value beside ours (one column per perception mode)."""
    modes = list(results)
    head = "| metric | thesis (table 6.6) | target | " + " | ".join(f"ours, perception={m}" for m in modes) + " |"
    sep = "|---|---|---|" + "---|" * len(modes)
    rows: list[tuple[str, str, str, list[str]]] = []

    def row(name: str, thesis: str, target: str, key) -> None:
        rows.append((name, thesis, target, [key(results[m]) for m in modes]))

    T: dict[str, Any] = THESIS
    row("motion time, mean [s]", f"{T['motion_time_s']['mean']:.4f}", "≤ 6", lambda r: _fmt(r["motion_time_s"]["mean"]))
    row("motion time, 1st quartile [s]", f"{T['motion_time_s']['q1']:.4f}", "", lambda r: _fmt(r["motion_time_s"]["q1"]))
    row("motion time, 3rd quartile [s]", f"{T['motion_time_s']['q3']:.4f}", "", lambda r: _fmt(r["motion_time_s"]["q3"]))
    row("motion time, std [s]", f"{T['motion_time_s']['std']:.4f}", "", lambda r: _fmt(r["motion_time_s"]["std"]))
    row("full cycle incl. perception, per apple [s]", "—", "", lambda r: _fmt(r["cycle_time_s"]["mean"]))
    row("scene update / inference, median [ms]", f"{1e3 * T['scene_update_s']['mean']:.0f} (mean)", "≤ 150",
        lambda r: _fmt(r["scene_update_ms"]["median"], "{:.0f}"))
    row("apple grasping rate, lower [apples/min]", f"{T['apples_per_min']['lower']:.4f}", "",
        lambda r: _fmt(r["apples_per_min"]["lower"]))
    row("apple grasping rate, upper [apples/min]", f"{T['apples_per_min']['upper']:.4f}", "",
        lambda r: _fmt(r["apples_per_min"]["upper"]))
    row("hard collision rate [% of attempts]", f"{100 * T['hard_collision_rate']:.2f}", "≤ 1",
        lambda r: _fmt(r["hard_collision_rate"], "{:.1f}", 100))
    row("hard collision rate [% of attempts that moved the arm]", "—", "",
        lambda r: _fmt(r.get("hard_collision_rate_moving"), "{:.1f}", 100))
    row("success rate [% of attempts]", f"{100 * T['success_rate_attempts']:.2f}", "",
        lambda r: _fmt(r["success_rate_attempts"], "{:.1f}", 100))
    row("success rate [% of attempts that moved the arm]", "—", "",
        lambda r: _fmt(r.get("success_rate_moving"), "{:.1f}", 100))
    row("success rate [% of reachable apples]", "—", "≥ 95", lambda r: _fmt(r["success_rate_reachable"], "{:.1f}", 100))
    row("placed apples the twin calls unreachable (not in the rate above)", "—", "",
        lambda r: str(r.get("placed_unreachable", "—")))
    row("apple position error vs truth, median / p90 [mm]", "— (no ground truth)", "",
        lambda r: f"{_fmt(r['position_error_mm']['median'], '{:.1f}')} / {_fmt(r['position_error_mm']['p90'], '{:.1f}')}")
    rep = T["repeatability_std_cm"]
    row("repeatability, mean std x / y / z [cm]", f"{rep['x']:.2f} / {rep['y']:.2f} / {rep['z']:.2f}", "",
        lambda r: "—" if not r["repeatability_std_cm"] else
        "{x:.2f} / {y:.2f} / {z:.2f}".format(**r["repeatability_std_cm"]))
    row("soft contacts per attempt", "— (leaves not modelled)", "", lambda r: _fmt(r["soft_contacts_per_attempt"]))
    row("attempts / placed / reachable", "101 attempts", "",
        lambda r: f"{r['attempts']} / {r['placed']} / {r['reachable']}")
    lines = [head, sep] + [f"| {n} | {t} | {g} | " + " | ".join(v) + " |" for n, t, g, v in rows]
    return "\n".join(lines) + "\n"


def plots(results: dict[str, dict[str, Any]], per_mode_attempts: dict[str, list[dict]], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for mode, atts in per_mode_attempts.items():
        mt = [a["motion_time_s"] for a in atts if a.get("placed")]
        if mt:
            ax.hist(mt, bins=20, alpha=0.6, label=f"ours, perception={mode} (n={len(mt)})")
    ax.axvline(THESIS["motion_time_s"]["mean"], color="k", ls="--", label="thesis mean 9.98 s")
    ax.set_xlabel("motion time per placed apple [s] (planning + robot time)")
    ax.set_ylabel("apples")
    ax.legend()
    ax.set_title("Cycle (motion) time per apple")
    fig.tight_layout()
    fig.savefig(out / "cycle_time_hist.png", dpi=120)
    plt.close(fig)
    files.append("cycle_time_hist.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    stages = [("scene update (amortised)", None), ("planning", "plan"), ("to apple", "PLAN_AND_EXECUTE.robot_s"),
              ("grasp + retreat", "GRASP.robot_s"), ("to box + release", "PLACE.robot_s")]
    modes = list(results)
    bottoms = np.zeros(len(modes) + 1)
    labels = ["thesis"] + [f"ours ({m})" for m in modes]
    for name, key in stages:
        vals = [0.0]
        for m in modes:
            r = results[m]
            if key is None:
                upd = (r["scene_update_ms"]["mean"] or 0.0) / 1e3
                vals.append(upd / (r["apples_per_min"]["apples_per_scene_update"] or 1.0))
            elif key == "plan":
                atts = [a for a in per_mode_attempts[m] if a.get("placed")]
                vals.append(_mean([a["plan_time_s"] for a in atts]) or 0.0)
            else:
                vals.append(r["stage_mean_s"].get(key, 0.0))
        ax.bar(labels, vals, bottom=bottoms, label=name)
        bottoms += np.asarray(vals)
    ax.bar(["thesis"], [THESIS["motion_time_s"]["mean"]], color="grey", label="thesis motion time (no breakdown)")
    ax.bar(["thesis"], [THESIS["scene_update_s"]["mean"] / 5.3], bottom=[THESIS["motion_time_s"]["mean"]],
           color="lightgrey", label="thesis inference / 5.3 apples")
    ax.set_ylabel("seconds per placed apple")
    ax.set_title("Per-stage time per apple")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "stage_breakdown.png", dpi=120)
    plt.close(fig)
    files.append("stage_breakdown.png")
    return files


# the bench reads frames only through capture queries; the twin renders in software, so its camera
# stream (for dashboards) is slowed to this rate to keep the CPU for the stack under test
CAMERA_RATE_HZ = 0.1


def _service_extra(extra_planner: tuple[str, ...],
                   extra_services: dict[str, tuple[str, ...]] | None) -> dict[str, tuple[str, ...]]:
    """Extra command-line flags per stack service: the planner's, the slow camera stream, and --service-arg."""
    extra: dict[str, tuple[str, ...]] = {"planner": extra_planner, "camera": ("--rate", f"{CAMERA_RATE_HZ:g}")}
    for name, flags in (extra_services or {}).items():
        extra[name] = (*extra.get(name, ()), *flags)
    return extra


def run_scene(scene: str, *, seed: int | None, scene_file: str | None, mode: str, out: Path, policy: str, order: str,
              time_factor: float, timeout_s: float, robot_id: str, extra_orch: tuple[str, ...] = (),
              echo: bool = False, extra_planner: tuple[str, ...] = (),
              extra_services: dict[str, tuple[str, ...]] | None = None) -> SceneRun:
    """One scene: start the stack, read the twin's truth, harvest, stop, collect."""
    from pomona.common.messages import SimGroundTruth, SimRequest
    from pomona.common.transport import TransportError, query

    from pomona.launch import Stack, StackConfig

    out.mkdir(parents=True, exist_ok=True)
    records = out / f"{scene}.jsonl"
    summary_file = out / f"{scene}.summary.json"
    for f in (records, summary_file):
        if f.exists():
            f.unlink()
    orch = ("--records", str(records), "--summary", str(summary_file), "--perceive", policy, "--order", order,
            "--no-autostart", "--quiet", *extra_orch)
    cfg = StackConfig(robot_id=robot_id, seed=seed, scene_file=scene_file, perception=mode, time_factor=time_factor,
                      orchestrator_args=orch, log_dir=str(out / f"{scene}.logs"),
                      echo=("orchestrator",) if echo else (), show_health=echo, extra=_service_extra(extra_planner, extra_services))
    stack = Stack(cfg)
    t0 = time.monotonic()
    stack.start()
    error, n_apples, reachable, reachable_ids = "", 0, 0, ()
    try:
        missing = stack.wait_healthy(timeout_s=180.0)
        if missing:
            raise RuntimeError(f"services not up: {missing} (see {out / (scene + '.logs')})")
        from pomona.common.messages import OrchestratorCommand, OrchestratorReply

        gt = query(stack._session, stack.ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth, 10.0)
        n_apples = len(gt.apples)
        reachable_ids = tuple(a.apple_id for a in gt.apples if a.reachable)
        reachable = len(reachable_ids)
        if stack.wait_healthy(["orchestrator"], 60.0):
            raise RuntimeError("the orchestrator did not come up")
        query(stack._session, stack.ks.orchestrator_command, OrchestratorCommand("start"), OrchestratorReply, 10.0)
        code = stack.wait_for_exit("orchestrator", timeout_s)
        if code is None:
            error = f"timeout after {timeout_s:.0f} s"
    except (RuntimeError, TransportError) as exc:
        error = str(exc)
    finally:
        stack.stop()
    from pomona.services.orchestrator.records import read_attempts

    attempts = read_attempts(records) if records.exists() else []
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    if not error and summary.get("final_state") not in ("DONE", None):
        error = f"orchestrator ended in {summary.get('final_state')}: {summary.get('detail')}"
    run = SceneRun(scene, n_apples, reachable, summary, attempts, time.monotonic() - t0, error, reachable_ids)
    _write_meta(out, run)
    return run


def _write_meta(out: Path, run: SceneRun) -> None:
    meta = {"scene": run.scene, "apples": run.n_apples, "reachable": run.reachable, "wall_s": run.wall_s,
            "error": run.error, "reachable_ids": list(run.reachable_ids or ())}
    (out / f"{run.scene}.meta.json").write_text(json.dumps(meta))


def load_runs(mode_dir: Path) -> list[SceneRun]:
    """The finished scenes of an interrupted or earlier run, from its files (``--aggregate``).

    Scenes whose ``.meta.json`` is missing, or lacks ``reachable_ids`` (runs before 2026-12-17), get
    their apple counts and reachable ids from the twin's scene (generated seeds only)."""
    from pomona.services.orchestrator.records import read_attempts

    runs = []
    for summary_file in sorted(mode_dir.glob("*.summary.json")):
        scene = summary_file.name[: -len(".summary.json")]
        summary = json.loads(summary_file.read_text())
        records = mode_dir / f"{scene}.jsonl"
        attempts = read_attempts(records) if records.exists() else []
        meta_file = mode_dir / f"{scene}.meta.json"
        meta: dict[str, Any] = json.loads(meta_file.read_text()) if meta_file.exists() else {
            "wall_s": float(summary.get("stats", {}).get("wall_s", 0.0)), "error": ""}
        if "reachable_ids" not in meta:
            if not scene.startswith("seed"):
                raise SystemExit(f"{meta_file}: no reachable_ids (which apples the twin calls reachable), and "
                                 f"{scene!r} is not a generated seed to recompute them from; re-run this scene")
            meta.update(_twin_reachability(int(scene[4:])))
        error = meta.get("error", "")
        if not error and summary.get("final_state") != "DONE":
            error = f"orchestrator ended in {summary.get('final_state')}: {summary.get('detail')}"
        ids = tuple(int(i) for i in meta["reachable_ids"])
        runs.append(SceneRun(scene, int(meta["apples"]), len(ids), summary, attempts,
                             float(meta.get("wall_s", 0.0)), error, ids))
    return runs


def _twin_reachability(seed: int) -> dict[str, Any]:
    """Apple count and reachable apple ids of a generated scene, as the twin judges them."""
    from pomona.sim.generate import generate_scene
    from pomona.sim.server import Twin

    twin = Twin(generate_scene(seed))
    try:
        return {"apples": len(twin.world.reachable),
                "reachable_ids": sorted(int(k) for k, v in twin.world.reachable.items() if v)}
    finally:
        twin.close()


def run_seeds_shared(seeds: list[int], *, mode: str, out: Path, policy: str, order: str, time_factor: float,
                     timeout_s: float, robot_id: str, echo: bool = False, progress=None,
                     extra_orch: tuple[str, ...] = (), extra_planner: tuple[str, ...] = (),
                     extra_services: dict[str, tuple[str, ...]] | None = None) -> list[SceneRun]:
    """Generated scenes share one station, so one stack serves them all: the twin is reset to each
    seed (``ks.sim_reset``) and a fresh orchestrator process harvests it. Saves the start-up of
    five processes per scene; every scene still starts from the twin's fresh state."""
    import subprocess
    import sys

    from pomona.common.messages import SimGroundTruth, SimRequest
    from pomona.common.transport import TransportError, query

    from pomona.launch import Stack, StackConfig, station_flags

    out.mkdir(parents=True, exist_ok=True)
    cfg = StackConfig(robot_id=robot_id, seed=seeds[0], perception=mode, time_factor=time_factor, orchestrator=False,
                      log_dir=str(out / "stack.logs"), echo=(), show_health=echo, extra=_service_extra(extra_planner, extra_services))
    orch_station = station_flags(cfg).get("orchestrator", ())
    stack = Stack(cfg)
    stack.start()
    runs: list[SceneRun] = []
    try:
        missing = stack.wait_healthy(timeout_s=240.0)
        if missing:
            raise RuntimeError(f"services not up: {missing} (see {out / 'stack.logs'})")
        for seed in seeds:
            scene = f"seed{seed}"
            records, summary_file = out / f"{scene}.jsonl", out / f"{scene}.summary.json"
            for f in (records, summary_file):
                if f.exists():
                    f.unlink()
            t0 = time.monotonic()
            error = ""
            try:
                gt = query(stack._session, stack.ks.sim_reset, SimRequest(action="reset", seed=seed), SimGroundTruth,
                           120.0)
            except TransportError as exc:
                runs.append(SceneRun(scene, 0, 0, {}, [], time.monotonic() - t0, f"reset failed: {exc}"))
                continue
            cmd = [sys.executable, "-m", "pomona.cli", "orchestrator", "--robot-id", robot_id, "--records", str(records),
                   "--summary", str(summary_file), "--perceive", policy, "--order", order, "--judge", "--quiet",
                   "--wait-services-s", "60", *orch_station, *extra_orch]
            with (out / f"{scene}.orchestrator.log").open("w") as fh:
                proc = subprocess.Popen(cmd, env=stack.env(), stdout=fh, stderr=subprocess.STDOUT)
                try:
                    deadline = time.monotonic() + timeout_s
                    while proc.poll() is None:  # a stack service that dies ends the scene now, not at the timeout
                        if time.monotonic() > deadline:
                            error = f"timeout after {timeout_s:.0f} s"
                            break
                        gone_now = stack.exited()
                        if gone_now:
                            error = f"services exited during the scene: {gone_now}"
                            break
                        time.sleep(0.5)
                finally:  # also on an interrupt: never leave an orchestrator behind
                    if proc.poll() is None:
                        proc.terminate()
                        proc.wait(20)
            gone = stack.exited()
            if gone:
                error = error or f"services exited: {gone}"
            from pomona.services.orchestrator.records import read_attempts

            attempts = read_attempts(records) if records.exists() else []
            summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
            if not error and summary.get("final_state") != "DONE":
                error = f"orchestrator ended in {summary.get('final_state')}: {summary.get('detail')}"
            ids = tuple(a.apple_id for a in gt.apples if a.reachable)
            runs.append(SceneRun(scene, len(gt.apples), len(ids), summary, attempts, time.monotonic() - t0, error, ids))
            _write_meta(out, runs[-1])
            if progress is not None:
                progress(runs)
            if gone:
                break
    finally:
        stack.stop()
    return runs


def write_outputs(out: Path, results: dict[str, dict[str, Any]], config: dict[str, Any]) -> None:
    modes = list(results)
    doc: dict[str, Any] = {"config": config, "thesis": THESIS, "targets": TARGETS}
    first = results[modes[0]]
    doc.update({k: first[k] for k in ("attempts", "placed", "reachable", "success_rate_attempts",
                                      "success_rate_reachable", "hard_collision_rate", "soft_contacts",
                                      "motion_time_s", "cycle_time_s", "scene_update_ms", "apples_per_min",
                                      "position_error_mm", "per_attempt")})
    doc["perception"] = modes[0]
    doc["by_perception"] = results
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(doc, indent=1, default=float))
    (out / "table.md").write_text(markdown_table(results))
    plots(results, {m: results[m]["per_attempt"] for m in modes}, out)
    print(markdown_table(results))
    print(f"wrote {out / 'results.json'}, {out / 'table.md'}, cycle_time_hist.png, stage_breakdown.png")


def _with_details(runs: list[SceneRun]) -> dict[str, Any]:
    res = metrics(runs)
    res["per_attempt"] = [dict(a, scene=r.scene) for r in runs for a in r.attempts]
    res["per_scene"] = [{"scene": r.scene, "apples": r.n_apples, "reachable": r.reachable, "attempts": len(r.attempts),
                         "placed": sum(1 for a in r.attempts if a.get("placed")), "wall_s": r.wall_s,
                         "error": r.error} for r in runs]
    return res


def aggregate(src: Path, out: Path) -> int:
    results = {}
    for mode in ("model", "oracle"):
        if (src / mode).is_dir():
            runs = load_runs(src / mode)
            if runs:
                results[mode] = _with_details(runs)
    if not results:
        raise SystemExit(f"no finished scenes under {src}/model or {src}/oracle")
    write_outputs(out, results, {"aggregated_from": str(src), "scenes": {m: [s["scene"] for s in r["per_scene"]]
                                                                        for m, r in results.items()}})
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona bench harvest", description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--seeds", help="generated scenes: 1-30 or 4,8,15")
    src.add_argument("--scenes", nargs="+", help="scene files in the documented format")
    src.add_argument("--aggregate", metavar="DIR",
                     help="recompute results.json, table.md and the plots from the files of an earlier run in DIR")
    p.add_argument("--perception", default="model,oracle", help="model, oracle, or both comma-separated")
    p.add_argument("--policy", choices=("batch", "every_pick"), default="batch")
    p.add_argument("--order", choices=("nearest", "listed", "reachability"), default="nearest")
    p.add_argument("--time-factor", type=float, default=0.0, help="sim arm: 0 = as fast as possible")
    p.add_argument("--views", type=int, default=None,
                   help="observation poses per scene (orchestrator --views; 1 = the thesis's single start pose)")
    p.add_argument("--scene-memory", choices=("accumulate", "clear"), default=None,
                   help="planner --scene-memory (default: the planner's, accumulate; clear = the thesis)")
    p.add_argument("--retry-refusals", action="store_true",
                   help="orchestrator --retry-refusals: retry permanent planner refusals (the earlier rule)")
    p.add_argument("--view-offsets", default=None,
                   help="orchestrator --view-offsets: observation poses as joint offsets 'a,b,c,d,e,f;...' (rad)")
    p.add_argument("--no-survey", action="store_true",
                   help="orchestrator --no-survey: pick what the first view shows before looking from the others")
    p.add_argument("--service-arg", action="append", default=[], metavar="SERVICE=FLAGS",
                   help="extra flags for one stack service, e.g. perception='--hard-shadow-m 0' (repeatable)")
    p.add_argument("--timeout-per-scene-s", type=float, default=900.0)
    p.add_argument("--out", required=True)
    p.add_argument("--echo", action="store_true", help="show the orchestrator's live lines")
    p.add_argument("--restart-per-scene", action="store_true",
                   help="start the whole stack for every seed (scene files always do)")
    return p


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    args = build_parser().parse_args(argv)
    if args.aggregate:
        return aggregate(Path(args.aggregate), Path(args.out))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    modes = [m.strip() for m in args.perception.split(",") if m.strip()]
    for m in modes:
        if m not in ("model", "oracle"):
            raise SystemExit(f"--perception takes model and/or oracle, got {m!r}")
    scenes: list[tuple[str, int | None, str | None]]
    if args.seeds:
        scenes = [(f"seed{s}", s, None) for s in parse_seeds(args.seeds)]
    else:
        for f in args.scenes:
            if not os.path.isfile(f):
                raise SystemExit(f"scene file {f!r} does not exist")
        scenes = [(Path(f).stem, None, os.path.abspath(f)) for f in args.scenes]
    extra_orch: tuple[str, ...] = () if args.views is None else ("--views", str(args.views))
    if args.retry_refusals:
        extra_orch += ("--retry-refusals",)
    if args.no_survey:
        extra_orch += ("--no-survey",)
    if args.view_offsets:
        extra_orch += ("--view-offsets", args.view_offsets)
    extra_planner: tuple[str, ...] = () if args.scene_memory is None else ("--scene-memory", args.scene_memory)
    from pomona.launch import SERVICE_ORDER

    stack_services = tuple(s for s in SERVICE_ORDER if s != "orchestrator")  # its flags: the options above
    extra_services: dict[str, tuple[str, ...]] = {}
    for item in args.service_arg:
        name, sep, flags = item.partition("=")
        if not sep or name not in stack_services:
            raise SystemExit(f"--service-arg takes SERVICE=FLAGS with SERVICE one of {', '.join(stack_services)}; "
                             f"got {item!r}")
        extra_services[name] = (*extra_services.get(name, ()), *shlex.split(flags))
    signal.signal(signal.SIGTERM, _interrupt)  # stop the stacks cleanly (their finally blocks run)
    results: dict[str, dict[str, Any]] = {}
    t_start = time.monotonic()
    for mode in modes:
        runs: list[SceneRun] = []
        bar = tqdm(total=len(scenes), desc=f"harvest perception={mode}", unit="scene")

        def progress(done: list[SceneRun], bar=bar) -> None:
            bar.n = len(done)
            bar.set_postfix(placed=sum(1 for r in done for a in r.attempts if a.get("placed")),
                            attempts=sum(len(r.attempts) for r in done), errors=sum(bool(r.error) for r in done))
            bar.refresh()

        if args.seeds and not args.restart_per_scene:
            runs = run_seeds_shared([s for _, s, _ in scenes if s is not None], mode=mode, out=out / mode,
                                    policy=args.policy, order=args.order, time_factor=args.time_factor,
                                    timeout_s=args.timeout_per_scene_s, robot_id=f"bench{os.getpid()}{mode}",
                                    echo=args.echo, progress=progress, extra_orch=extra_orch,
                                    extra_planner=extra_planner, extra_services=extra_services)
        else:
            for k, (name, seed, file) in enumerate(scenes):
                runs.append(run_scene(name, seed=seed, scene_file=file, mode=mode, out=out / mode, policy=args.policy,
                                      order=args.order, time_factor=args.time_factor,
                                      timeout_s=args.timeout_per_scene_s, robot_id=f"bench{os.getpid()}{mode[0]}{k}",
                                      echo=args.echo, extra_orch=extra_orch, extra_planner=extra_planner,
                                      extra_services=extra_services))
                progress(runs)
        bar.close()
        results[mode] = _with_details(runs)
    write_outputs(out, results, {"scenes": [s[0] for s in scenes], "policy": args.policy, "order": args.order,
                                 "views": args.views, "view_offsets": args.view_offsets, "time_factor": args.time_factor,
                                 "scene_memory": args.scene_memory or "accumulate (planner default)",
                                 "retry_refusals": args.retry_refusals, "survey": not args.no_survey,
                                 "bench_wall_s": time.monotonic() - t_start})
    return 0
