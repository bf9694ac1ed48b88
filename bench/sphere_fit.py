"""``pomona bench sphere_fit``: the robust sphere fit with its compiled loops against their numpy references.

    pomona bench sphere_fit --out DIR [--clouds 20] [--repeats 5]

Seeded synthetic apples: the camera-facing cap of a sphere (radius 3-5 cm, 0.4-1.2 m away), D435 depth
noise along the ray and 10 % flying pixels pushed behind, with 200, 800 and 3000 points (``--clouds`` of
each). Two fit settings are timed: the scene update's apple estimate (``RobustFitConfig()``) and the
depth grouping's lighter one (``DepthGroupingConfig().fit``). Each runs with ``compiled=True`` (the numba
loops of ``sphere_kernel``) and ``compiled=False`` (their numpy references), interleaved, ``--repeats``
times; the median time per fit is kept. The fits of the two must agree (to 1e-9 m), or the bench fails.
Writes ``DIR/sphere_fit.json``.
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


def synthetic_apples(n_per_size: int, seed: int = 0) -> list[np.ndarray]:
    """Point clouds (n, 3) in the optical frame, as described in the module docstring."""
    rng = np.random.default_rng(seed)
    clouds = []
    for n in (200, 800, 3000):
        for _ in range(n_per_size):
            c = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(0.4, 1.2)])
            r = rng.uniform(0.03, 0.05)
            v = rng.normal(size=(8 * n, 3))
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            v = v[v @ (-c / np.linalg.norm(c)) > np.cos(np.radians(70.0))][:n]
            p = c + r * v
            ray = p / np.linalg.norm(p, axis=1, keepdims=True)
            sigma = p[:, 2] ** 2 * 0.08 / (615.0 * 0.05)
            p = p + ray * (rng.normal(size=len(p)) * sigma / ray[:, 2])[:, None]
            k = rng.choice(len(p), len(p) // 10, replace=False)
            p[k] += ray[k] * rng.uniform(0.02, 0.3, len(k))[:, None]
            clouds.append(p)
    return clouds


def main(argv: list[str] | None = None) -> int:
    from pomona.services.perception import sphere_kernel
    from pomona.services.perception.apples import RobustFitConfig, fit_sphere_robust
    from pomona.services.perception.depth_grouping import DepthGroupingConfig
    from tqdm import tqdm

    p = argparse.ArgumentParser(prog="pomona bench sphere_fit", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--clouds", type=int, default=20, help="clouds of each size (200, 800, 3000 points)")
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)
    if a.clouds < 1 or a.repeats < 1:
        raise SystemExit("--clouds and --repeats must be >= 1")
    sphere_kernel.warm_up()
    clouds = synthetic_apples(a.clouds)
    settings = {"apple_estimate": RobustFitConfig(), "depth_grouping": DepthGroupingConfig().fit}
    report: dict = {"benchmark": "sphere_fit", "n_clouds": len(clouds), "repeats": a.repeats,
                    "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                    "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "settings": {}}
    for name, cfg in settings.items():
        times: dict[str, list[float]] = {"compiled": [], "numpy": []}
        fits: dict[str, list] = {}
        for _ in tqdm(range(a.repeats), desc=f"sphere fit, {name}"):
            for label, compiled in (("compiled", True), ("numpy", False)):
                c = dataclasses.replace(cfg, compiled=compiled)
                t0 = time.perf_counter()
                fits[label] = [fit_sphere_robust(x, cfg=c, rng=np.random.default_rng(i)) for i, x in enumerate(clouds)]
                times[label].append(1e3 * (time.perf_counter() - t0) / len(clouds))
        worst = max(float(np.linalg.norm(f.centre_m - g.centre_m)) for f, g in zip(fits["compiled"], fits["numpy"],
                                                                                    strict=True))
        if worst > 1e-9:
            raise SystemExit(f"sphere_fit: the compiled and numpy fits differ by {worst:.3g} m ({name})")
        med = {k: float(np.median(v)) for k, v in times.items()}
        report["settings"][name] = {"ms_per_fit_median": med, "ratio_compiled_over_numpy": med["compiled"] / med["numpy"],
                                    "max_centre_difference_m": worst, "config": dataclasses.asdict(cfg)}
        print(f"{name}: {med['compiled']:.3f} ms per fit compiled, {med['numpy']:.3f} numpy "
              f"({med['compiled'] / med['numpy']:.2f}x); fits equal within {worst:.1e} m")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sphere_fit.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out / 'sphere_fit.json'}")
    return 0
