"""``pomona bench sim_judge``: the twin's judging time per second of robot motion, fast path vs reference.

For each generated scene (``--seeds``), up to ``--harvests`` apples the twin calls reachable
(``pomona.sim.reachability``) each give one harvest-like motion, in joint space: start pose ->
pre-grasp (10 cm back along the approach) -> grasp, close the gripper, -> pre-grasp -> above
the box, open the gripper, -> start pose. Each segment is a straight joint-space line timed
by the planner's ``time_linear`` at speed scale 0.8 (rest to rest at the limits), so the lines
go through leaves, apples and at times branches, as a judge must see. Two worlds of the same
scene run the same motions in lockstep: one judged by ``pomona.sim.judge.execute_reference``
(full kinematics and a collision pass at every 2 mrad / 10 ms sub-step, the former
``execute``), one by ``execute`` (the fast path); the benchmark checks that both report the
same contacts (link, object, hard, start time within one sub-step, depth within 1e-6 m).

Reported per harvest: robot seconds, wall and CPU seconds per robot second for both, sub-steps
and checks; medians per scene and overall, and the median of the per-harvest ratios. JSON to
``--out``, with a PNG of the per-harvest ratios.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

if TYPE_CHECKING:
    from pomona.common.messages import JointTrajectory

SPEED_SCALE = 0.8
PREGRASP_M = 0.10


@dataclass
class Step:
    """One thing a harvest does: a joint-space line to ``q_rad`` or a gripper action."""

    kind: str  # "move" (a joint-space line to q_rad) | "traj" (a planned trajectory) | "close" | "open"
    q_rad: np.ndarray | None = None
    label: str = ""
    traj: JointTrajectory | None = None


def harvest_steps(world, checker, solver, apple_id: int) -> list[Step] | None:
    """The motion of one harvest of ``apple_id`` (None when the twin calls it unreachable or IK fails)."""
    from pomona.common import frames
    from pomona.common.ik import IkProblem

    reach = checker.check(apple_id)
    if not reach.reachable or reach.q_grasp_rad is None or reach.approach_world is None:
        return None
    d = reach.approach_world
    c = world.apple_centre(apple_id)
    T_base_world = frames.invert(world.world_from_base())
    p_b = frames.transform_points(T_base_world, (c - PREGRASP_M * d)[None])[0]
    pre = solver.solve(IkProblem.from_position_and_axis(p_b, T_base_world[:3, :3] @ d, max_seeds=6),
                       [reach.q_grasp_rad], rng=0)
    box = np.asarray(world.scene.station.box.centre_m)
    T_drop = frames.make_transform(frames.frame_from_z_axis([0, 0, -1.0]), box + np.array([0, 0, 0.25]))
    drop = solver.solve(IkProblem.from_world(T_drop, world.world_from_base(), mode="approach", max_seeds=20),
                        [reach.q_grasp_rad], rng=0)
    if not (pre.success and drop.success):
        return None
    q0 = np.asarray(world.scene.station.start_joints_rad, float)
    return [Step("move", pre.q, "to_pregrasp"), Step("move", reach.q_grasp_rad, "approach"), Step("close"),
            Step("move", pre.q, "retreat"), Step("move", drop.q, "to_box"), Step("open"),
            Step("move", q0, "to_start")]


class PlannerSource:
    """Harvests as the planner plans them (oracle perception clouds, the default PlannerConfig, as
    ``pomona bench planner``): the apple query's segments (to_pregrasp, approach, retreat), the
    gripper closed after the approach, the box query's, the gripper opened."""

    def __init__(self, scene, timeout_s: float = 2.0) -> None:
        from pomona.bench.planner import oracle_perception, scene_config_for
        from pomona.services.planner.core import Planner, PlannerConfig
        from pomona.services.planner.scene import build_scene

        clouds, apples = oracle_perception(scene)
        self.pscene = build_scene(scene_config_for(scene), clouds, apples)
        self.cfg = PlannerConfig()
        self.planner = Planner(self.pscene, self.cfg)
        self.planner.prepare()
        self.q_start = np.asarray(scene.station.start_joints_rad, float)
        self.timeout_s = timeout_s

    def steps(self, apple_id: int) -> list[Step] | None:
        from pomona.common.messages import PlanRequest
        from pomona.services.planner.core import PlanFailure, build_problem

        try:
            res = self.planner.solve(build_problem(PlanRequest(f"j{apple_id}", self.q_start, "apple", apple_id=apple_id,
                                                               timeout_s=self.timeout_s), self.pscene, self.cfg))
            segs = list(res.segments)
            box = self.planner.solve(build_problem(PlanRequest(f"j{apple_id}-box", segs[-1].positions_rad[-1], "box",
                                                               apple_id=apple_id, timeout_s=self.timeout_s),
                                                   self.pscene, self.cfg))
        except PlanFailure:
            return None
        out: list[Step] = []
        for seg in segs:
            out.append(Step("traj", traj=seg, label=seg.label))
            if seg.label == "approach":
                out.append(Step("close"))
        out += [Step("traj", traj=seg, label=seg.label) for seg in box.segments]
        out.append(Step("open"))
        return out


def segment(q_from: np.ndarray, q_to: np.ndarray, label: str):
    from pomona.services.planner.timing import time_linear

    return time_linear(np.stack([q_from, q_to]), SPEED_SCALE, label)


def same_contacts(a, b, step_s: float, depth_tol_m: float = 1e-6) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if (x.link, x.object_name, x.object_class, x.hard) != (y.link, y.object_name, y.object_class, y.hard):
            return False
        if abs(x.time_s - y.time_s) > step_s + 1e-12 or abs(x.depth_m - y.depth_m) > depth_tol_m:
            return False
    return True


def run_harvest(w_ref, w_new, steps: list[Step], chunk_s: float = 0.0) -> dict:
    """Judge ``steps`` on both worlds; with ``chunk_s`` > 0 each trajectory goes to the judge in
    pieces of about that long, as the arm's sim driver sends them to ``pomona sim``."""
    from pomona.services.arm.drivers.sim import split_trajectory
    from pomona.sim import judge

    row: dict[str, Any] = {"robot_s": 0.0, "ref_wall_s": 0.0, "new_wall_s": 0.0, "ref_cpu_s": 0.0, "new_cpu_s": 0.0,
           "sub_steps": 0, "checks": 0, "contacts": 0, "hard": 0, "identical": True}
    for k, st in enumerate(steps):
        if st.kind == "close":
            w_ref.close_gripper()
            w_new.close_gripper()
            continue
        if st.kind == "open":
            w_ref.open_gripper()
            w_new.open_gripper()
            continue
        if st.traj is not None:  # a planned segment starts where the plan says (as bench/planner.py runs them)
            tr = st.traj
            w_ref.set_arm(tr.positions_rad[0])
            w_new.set_arm(tr.positions_rad[0])
        elif st.q_rad is not None:
            tr = segment(w_ref.q_rad, st.q_rad, st.label)
        else:
            raise ValueError(f"step {k} ({st.kind}) has neither a trajectory nor a target")
        for piece in (split_trajectory(tr, chunk_s) if chunk_s > 0 else [tr]):
            order = (("ref", w_ref, judge.execute_reference), ("new", w_new, judge.execute))
            if k % 2:  # alternate which runs first, so load drifts hit both alike
                order = order[::-1]
            out = {}
            for name, w, fn in order:
                t0, c0 = time.perf_counter(), time.process_time()
                out[name] = fn(w, piece)
                row[f"{name}_wall_s"] += time.perf_counter() - t0
                row[f"{name}_cpu_s"] += time.process_time() - c0
            row["robot_s"] += out["ref"].sim_duration_s
            row["sub_steps"] += out["ref"].n_steps
            row["checks"] += out["new"].n_checks
            row["contacts"] += len(out["ref"].contacts)
            row["hard"] += len(out["ref"].hard_contacts)
            step_s = float(np.max(np.diff(piece.times_s))) if len(piece.times_s) > 1 else 0.0
            row["identical"] = row["identical"] and same_contacts(out["ref"].contacts, out["new"].contacts, step_s)
    return row


def _png(path: Path, rows: list[dict]) -> None:
    import cv2

    ratios = [r["ref_wall_s"] / r["new_wall_s"] for r in rows]
    h, w, pad = 260, max(320, 28 * len(ratios) + 60), 40
    img = np.full((h, w, 3), 255, np.uint8)
    top = max([*ratios, 1.0]) * 1.1
    for i, v in enumerate(ratios):
        x = pad + i * 28
        y = int(h - pad - (h - 2 * pad) * v / top)
        cv2.rectangle(img, (x, y), (x + 20, h - pad), (200, 120, 40), -1)
    for ref in (1.0, 3.0):
        y = int(h - pad - (h - 2 * pad) * ref / top)
        cv2.line(img, (pad - 5, y), (w - 10, y), (0, 0, 200) if ref == 3.0 else (0, 0, 0), 1)
        cv2.putText(img, f"{ref:.0f}x", (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "judge speedup per harvest (reference wall / fast wall)", (pad, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def main(argv: list[str] | None = None) -> int:
    import pomona.sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
    from pomona.common.ik import IkSolver
    from pomona.common.seeds import parse_seeds
    from pomona.sim.generate import generate_scene
    from pomona.sim.reachability import ReachabilityChecker
    from pomona.sim.world import World

    p = argparse.ArgumentParser(prog="pomona bench sim_judge", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1050-1052")
    p.add_argument("--harvests", type=int, default=4, help="harvest motions per scene (reachable apples, in order)")
    p.add_argument("--chunk-s", type=float, default=0.0,
                   help="judge each trajectory in pieces of about this long, as the arm's sim driver does "
                        "(0.25 s there); 0: whole trajectories")
    p.add_argument("--source", choices=("planner", "lines"), default="planner",
                   help="planner: the planner's trajectories (oracle clouds); lines: straight joint-space lines "
                        "start -> pre-grasp -> grasp -> pre-grasp -> box -> start (through the canopy)")
    p.add_argument("--out", default=None, help="write sim_judge.json and sim_judge.png into this folder")
    args = p.parse_args(argv)
    if args.harvests < 1:
        p.error(f"--harvests must be >= 1, got {args.harvests}")
    if args.chunk_s < 0:
        p.error(f"--chunk-s must be >= 0, got {args.chunk_s}")
    rows: list[dict] = []
    solver = IkSolver()
    for seed in tqdm(parse_seeds(args.seeds), desc="scenes"):
        scene = generate_scene(seed)
        w_ref, w_new = World(scene), World(scene)
        checker = ReachabilityChecker(World(scene), solver)
        source = PlannerSource(scene) if args.source == "planner" else None
        n = 0
        for apple in scene.apples:
            if n >= args.harvests:
                break
            if not checker.check(apple.apple_id).reachable:
                continue
            steps = (source.steps(apple.apple_id) if source is not None
                     else harvest_steps(w_ref, checker, solver, apple.apple_id))
            if steps is None:
                continue
            row = {"seed": seed, "apple_id": apple.apple_id, **run_harvest(w_ref, w_new, steps, args.chunk_s)}
            rows.append(row)
            n += 1
    if not rows:
        print("no reachable apples in these scenes")
        return 1
    for r in rows:
        for k in ("ref", "new"):
            r[f"{k}_wall_per_robot_s"] = r[f"{k}_wall_s"] / r["robot_s"]
            r[f"{k}_cpu_per_robot_s"] = r[f"{k}_cpu_s"] / r["robot_s"]
        r["ratio_wall"] = r["ref_wall_s"] / r["new_wall_s"]
        r["ratio_cpu"] = r["ref_cpu_s"] / r["new_cpu_s"]

    def med(key: str, rs: list[dict]) -> float:
        return float(statistics.median(r[key] for r in rs))

    keys = ("ref_wall_per_robot_s", "new_wall_per_robot_s", "ratio_wall", "ref_cpu_per_robot_s",
            "new_cpu_per_robot_s", "ratio_cpu")
    seeds = sorted({r["seed"] for r in rows})
    per_scene = [{"seed": s, "harvests": len(rs), **{k: med(k, rs) for k in keys}}
                 for s in seeds for rs in [[r for r in rows if r["seed"] == s]]]
    overall = {k: med(k, rows) for k in keys}
    identical = all(r["identical"] for r in rows)
    result = {"command": "pomona bench sim_judge " + " ".join(argv or []), "source": args.source,
              "chunk_s": args.chunk_s,
              "machine": platform.node(),
              "cpu": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d %H:%M"),
              "identical_contacts": identical, "per_harvest": rows, "per_scene": per_scene, "median": overall,
              "robot_s": sum(r["robot_s"] for r in rows), "sub_steps": sum(r["sub_steps"] for r in rows),
              "checks": sum(r["checks"] for r in rows), "contacts": sum(r["contacts"] for r in rows)}
    print("| seed | harvests | reference wall s / robot s | fast wall s / robot s | ratio (wall) | "
          "reference CPU | fast CPU | ratio (CPU) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in [*per_scene, {"seed": "all", "harvests": len(rows), **overall}]:
        print(f"| {r['seed']} | {r['harvests']} | {r['ref_wall_per_robot_s']:.4f} | {r['new_wall_per_robot_s']:.4f} | "
              f"{r['ratio_wall']:.2f}x | {r['ref_cpu_per_robot_s']:.4f} | {r['new_cpu_per_robot_s']:.4f} | "
              f"{r['ratio_cpu']:.2f}x |")
    print(f"robot time {result['robot_s']:.1f} s, {result['sub_steps']} sub-steps, {result['checks']} checked by the "
          f"fast path, {result['contacts']} contacts; identical contact lists: {identical}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sim_judge.json").write_text(json.dumps(result, indent=1, default=float))
        _png(out / "sim_judge.png", rows)
    return 0 if identical else 1
