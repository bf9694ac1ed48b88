"""IK benchmark: solve time and success on random reachable tool_frame targets.

    pomona bench ik [--n 200] [--seed 0] [--backends compiled,python] [--out DIR]
    (or: python -m pomona.bench.ik ...)

Targets are ``Gen3Lite.fk(q)`` of ``q`` drawn uniformly within the joint limits (so every target
is reachable, including awkward ones near the limits). Each is solved by ``common/ik.py`` in
``pose`` and ``approach`` modes, cold (random seeds only) and warm (seeded with the home pose, as
the planner seeds with the current joints), with each backend in turn (the compiled loop, the
default, and the Python reference; the compile happens before timing). A solution counts when an
independent FK puts tool_frame within 1e-4 m and 1e-3 rad of the target. ``same_solutions`` counts
the solves whose two backends returned the same q (to 1e-6 rad).

Baseline, side by side: the closed-loop IK of pinocchio's documentation (``log6`` error in the
local frame, ``Jlog6``, damping 1e-12, step ``DT = 0.1``, stop at ``|err| < 1e-4``, at most 1000
iterations), with the solution clamped to the limits each iteration and the same number of random
restarts. Writes ``DIR/ik.json`` when ``--out`` is given.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
from pomona.common import frames
from pomona.common.ik import IkBackend, IkProblem, IkSolver, warm_up
from pomona.common.robot import TOOL_FRAME, Gen3Lite
from tqdm import tqdm

POS_TOL_M = 1e-4
ROT_TOL_RAD = 1e-3


def _ok(robot: Gen3Lite, q: np.ndarray, T: np.ndarray, mode: str) -> bool:
    if not robot.within_limits(q):
        return False
    Tq = robot.fk(q)
    if np.linalg.norm(Tq[:3, 3] - T[:3, 3]) >= POS_TOL_M:
        return False
    if mode == "pose":
        return frames.rotation_angle_between(Tq[:3, :3], T[:3, :3]) < ROT_TOL_RAD
    return math.acos(min(1.0, float(Tq[:3, 2] @ T[:3, 2]))) < ROT_TOL_RAD


def pinocchio_doc_clik(robot: Gen3Lite, T: np.ndarray, rng: np.random.Generator, max_seeds: int
                       ) -> tuple[np.ndarray, int]:
    """The documentation's CLIK loop (with limit clamping and random restarts). Returns (q, seeds)."""
    model, data = robot.model, robot.data
    fid = robot.frame_id(TOOL_FRAME)
    oMdes = pin.SE3(T)
    lo, hi = robot.lower_limits_rad, robot.upper_limits_rad
    eps, it_max, dt, damp = 1e-4, 1000, 1e-1, 1e-12
    q = rng.uniform(lo, hi)
    for k in range(max_seeds):
        q = rng.uniform(lo, hi)
        for _ in range(it_max):
            pin.computeJointJacobians(model, data, q)
            iMd = pin.updateFramePlacement(model, data, fid).actInv(oMdes)
            err = pin.log6(iMd).vector
            if np.linalg.norm(err) < eps:
                return q, k + 1
            J = -pin.Jlog6(iMd.inverse()) @ pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL)
            v = -J.T @ np.linalg.solve(J @ J.T + damp * np.eye(6), err)
            q = np.clip(pin.integrate(model, q, v * dt), lo, hi)
    return q, max_seeds


def _stats(ms: list[float], ok: list[bool], seeds: list[int], iters: list[int] | None = None) -> dict:
    a = np.asarray(ms)
    out = {"n": len(ms), "success_rate": float(np.mean(ok)), "median_ms": float(np.median(a)),
           "p90_ms": float(np.percentile(a, 90)), "p99_ms": float(np.percentile(a, 99)),
           "max_ms": float(a.max()), "mean_seeds": float(np.mean(seeds))}
    if iters is not None:
        out["mean_iterations"] = float(np.mean(iters))
    return out


def run(n: int, seed: int, baseline: bool = True, backends: tuple[IkBackend, ...] = ("compiled", "python")) -> dict:
    robot = Gen3Lite()
    check = Gen3Lite()
    rng = np.random.default_rng(seed)
    targets = [check.fk(check.random_q(rng)) for _ in range(n)]
    home = check.named_pose("home")
    results: dict = {}
    compile_s = warm_up() if "compiled" in backends else 0.0
    solutions: dict[str, list[np.ndarray]] = {}
    for backend in backends:
        solver = IkSolver(robot, backend=backend)
        suffix = "" if backend == backends[0] else f"_{backend}"
        for mode in ("pose", "approach"):
            for warm in (False, True):
                ms, ok, seeds, iters = [], [], [], []
                name = f"{mode}_{'warm' if warm else 'cold'}"
                for k, T in enumerate(tqdm(targets, desc=f"ik {backend} {name}", leave=False)):
                    problem = IkProblem(T, mode=mode)
                    t0 = time.perf_counter()
                    res = solver.solve(problem, seeds=[home] if warm else (), rng=seed * 100003 + k)
                    ms.append((time.perf_counter() - t0) * 1e3)
                    ok.append(res.success and _ok(check, res.q, T, mode))
                    seeds.append(res.seeds_tried)
                    iters.append(res.iterations)
                    solutions.setdefault(f"{backend}/{name}", []).append(res.q)
                results[name + suffix] = _stats(ms, ok, seeds, iters)
    if len(backends) == 2:
        a, b = backends
        for mode in ("pose", "approach"):
            for start in ("cold", "warm"):
                name = f"{mode}_{start}"
                same = sum(float(np.max(np.abs(x - y))) <= 1e-6
                           for x, y in zip(solutions[f"{a}/{name}"], solutions[f"{b}/{name}"], strict=True))
                results[f"same_solutions_{name}"] = float(same)
                results[f"median_ratio_{b}_over_{a}_{name}"] = (results[f"{name}_{b}"]["median_ms"]
                                                                 / results[name]["median_ms"])
    if baseline:
        ms, ok, seeds = [], [], []
        brng = np.random.default_rng(seed + 1)
        for T in tqdm(targets, desc="baseline pinocchio-doc CLIK", leave=False):
            t0 = time.perf_counter()
            q, s = pinocchio_doc_clik(robot, T, brng, IkProblem(T).max_seeds)
            ms.append((time.perf_counter() - t0) * 1e3)
            ok.append(_ok(check, q, T, "pose"))
            seeds.append(s)
        results["baseline_pinocchio_doc_clik_pose_cold"] = _stats(ms, ok, seeds)
        results["speedup_median_pose_cold"] = (results["baseline_pinocchio_doc_clik_pose_cold"]["median_ms"]
                                               / results["pose_cold"]["median_ms"])
    return {"benchmark": "ik", "n_targets": n, "seed": seed, "backends": list(backends),
            "compile_or_cache_load_s": compile_s, "tolerance": {"position_m": POS_TOL_M,
            "rotation_rad": ROT_TOL_RAD}, "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "pinocchio": pin.__version__},
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "results": results}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pomona bench ik", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=200, help="number of random reachable targets")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="folder for ik.json")
    ap.add_argument("--no-baseline", action="store_true", help="skip the pinocchio-doc CLIK baseline")
    ap.add_argument("--backends", default="compiled,python",
                    help="IkSolver backends to time, comma-separated, the first one reported unsuffixed "
                         "(default compiled,python)")
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error("--n must be >= 1")
    names = [b.strip() for b in args.backends.split(",") if b.strip()]
    backends: tuple[IkBackend, ...] = tuple(b for b in ("compiled", "python") if b in names)
    if not names or len(set(names)) != len(names) or len(backends) != len(names):
        ap.error(f"--backends: expected distinct names from compiled, python; got {args.backends!r}")
    backends = tuple(sorted(backends, key=names.index))
    report = run(args.n, args.seed, baseline=not args.no_baseline, backends=backends)
    for name, r in report["results"].items():
        if isinstance(r, dict):
            print(f"{name:40s} success {r['success_rate']:6.1%}  median {r['median_ms']:7.2f} ms  "
                  f"p90 {r['p90_ms']:7.2f} ms  p99 {r['p99_ms']:7.2f} ms  seeds {r['mean_seeds']:.2f}")
        elif name.startswith("same_solutions"):
            print(f"{name:40s} {r:.0f} of {report['n_targets']}")
        else:
            print(f"{name:40s} {r:.2f}x")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "ik.json").write_text(json.dumps(report, indent=2))
        print(f"wrote {args.out / 'ik.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
