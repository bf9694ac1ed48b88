"""Which observation poses show the most reachable apples? A greedy choice among candidate views.

    pomona bench views --seeds LIST [--min-pixels 200] [--out FILE]

A candidate view is either a joint offset from the start pose (the orchestrator's current
``DEFAULT_VIEW_OFFSETS_RAD``) or a camera pose (position in world, elevation and yaw of the
optical axis, image rows level) turned into a joint offset by IK on ``camera_color_optical_frame``.
For every scene the twin renders each candidate with its exact labels, and an apple counts as
seen from a view when the twin calls it reachable and at least ``--min-pixels`` of it show.
Views are then picked greedily, the start pose first: each next one is the candidate that adds
the most reachable apples not seen by the views already picked.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pomona.common.seeds import parse_seeds


@dataclass(frozen=True)
class CameraTarget:
    """A camera pose in world: optical centre ``position_m``, axis ``elevation_deg`` above the
    horizontal and ``yaw_deg`` from world +y towards +x (0 = straight at the row)."""

    name: str
    position_m: tuple[float, float, float]
    elevation_deg: float
    yaw_deg: float = 0.0

    def matrix_world(self) -> np.ndarray:
        from pomona.common import frames

        e, y = math.radians(self.elevation_deg), math.radians(self.yaw_deg)
        z = np.array([math.sin(y) * math.cos(e), math.cos(y) * math.cos(e), math.sin(e)])
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)  # image x level (points right); image y = z cross x points down
        return frames.make_transform(np.stack([x, np.cross(z, x), z], axis=1), np.asarray(self.position_m, float))


# Camera poses around the start pose's camera (0, 0.15, 1.25 m in generated scenes, 15 deg up),
# looking up into the canopy and down at its front, where the start views do not look.
CAMERA_TARGETS: tuple[CameraTarget, ...] = tuple(
    CameraTarget(f"cam_y{y:+.2f}_z{z:.2f}_el{el:+d}_yaw{yaw:+d}", (0.0, y, z), el, yaw)
    for y, z in ((0.0, 1.30), (-0.05, 1.35), (0.10, 1.15))
    for el in (-50, -35, -20)
    for yaw in (-30, 0, 30)
)


def offsets_for_targets(targets: tuple[CameraTarget, ...], T_world_base: np.ndarray,
                        start_rad: np.ndarray) -> dict[str, np.ndarray]:
    """Joint offsets from ``start_rad`` that put the camera at each target (targets IK cannot reach are left out)."""
    from pomona.common.ik import IkProblem, IkSolver
    from pomona.common.robot import Gen3Lite
    from pomona.services.camera.pose import CAMERA_OPTICAL_FRAME

    solver = IkSolver(Gen3Lite())
    out = {}
    for t in targets:
        problem = IkProblem.from_world(t.matrix_world(), T_world_base, frame=CAMERA_OPTICAL_FRAME)
        res = solver.solve(problem, [start_rad], rng=0)
        if res.success:
            out[t.name] = np.round(res.q - start_rad, 2)
    return out


def seen_apples(seed: int, views: dict[str, np.ndarray], min_pixels: int) -> tuple[dict[str, set[int]], int]:
    """For one generated scene: candidate name -> reachable apple ids showing >= ``min_pixels``; and the number reachable."""
    from pomona.common.messages import SimRequest
    from pomona.sim.generate import START_JOINTS_RAD, generate_scene
    from pomona.sim.server import Twin

    twin = Twin(generate_scene(seed), reachability=True)
    try:
        reachable = {k for k, r in twin.world.reachable.items() if r}
        seen: dict[str, set[int]] = {}
        for name, offset in views.items():
            twin.world.set_arm(np.asarray(START_JOINTS_RAD) + offset)
            if any(twin.world.built.geoms.hard[c.other_geom] for c in twin.world.contacts()):
                seen[name] = set()  # the arm cannot stand there
                continue
            inst = twin.render(SimRequest("render", with_labels=True)).instance_id
            ids, counts = np.unique(inst[inst >= 0], return_counts=True)
            seen[name] = {int(i) for i, n in zip(ids, counts, strict=True) if n >= min_pixels} & reachable
        return seen, len(reachable)
    finally:
        twin.close()


def greedy(seen_per_scene: list[dict[str, set[int]]], first: str, n_views: int) -> list[tuple[str, int]]:
    """Views picked one by one (``first`` first), each with the total of reachable apples seen so far."""
    names = list(seen_per_scene[0])
    picked: list[tuple[str, int]] = []
    covered: list[set[int]] = [set() for _ in seen_per_scene]
    for k in range(n_views):
        def gain(name: str) -> int:
            return sum(len(s[name] - c) for s, c in zip(seen_per_scene, covered, strict=True))
        best = first if k == 0 else max((n for n in names if n not in dict(picked)), key=gain)
        for s, c in zip(seen_per_scene, covered, strict=True):
            c |= s[best]
        picked.append((best, sum(len(c) for c in covered)))
    return picked


def cumulative(seen_per_scene: list[dict[str, set[int]]], names: list[str]) -> list[tuple[str, int]]:
    """The total of reachable apples seen after each of ``names``, in that order."""
    covered: list[set[int]] = [set() for _ in seen_per_scene]
    out = []
    for name in names:
        for s, c in zip(seen_per_scene, covered, strict=True):
            c |= s[name]
        out.append((name, sum(len(c) for c in covered)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona bench views", description=__doc__.split("\n")[0])
    p.add_argument("--seeds", required=True, help="generated scenes, e.g. 1090-1097")
    p.add_argument("--min-pixels", type=int, default=200)
    p.add_argument("--n-views", type=int, default=6)
    p.add_argument("--out", help="write candidates, per-scene counts and the greedy order as JSON here")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from pomona.services.orchestrator.service import DEFAULT_VIEW_OFFSETS_RAD
    from pomona.services.planner.scene import base_pose
    from pomona.sim.generate import START_JOINTS_RAD, generate_scene

    seeds = parse_seeds(args.seeds)
    st = generate_scene(seeds[0]).station  # generated scenes share the station
    T_world_base = base_pose(st.base_m, st.base_yaw_rad)
    views = {f"default_{k}": np.asarray(v, float) for k, v in enumerate(DEFAULT_VIEW_OFFSETS_RAD)}
    views |= offsets_for_targets(CAMERA_TARGETS, T_world_base, np.asarray(START_JOINTS_RAD))
    print(f"{len(views)} candidate views ({len(CAMERA_TARGETS)} camera targets, "
          f"{len(views) - len(DEFAULT_VIEW_OFFSETS_RAD)} reachable by IK)", flush=True)
    per_scene, n_reachable = [], 0
    for i, seed in enumerate(seeds, start=1):
        seen, n = seen_apples(seed, views, args.min_pixels)
        per_scene.append(seen)
        n_reachable += n
        print(f"[{i}/{len(seeds)}] seed {seed}: {n} reachable, default views see "
              f"{len(set().union(*(seen[f'default_{k}'] for k in range(len(DEFAULT_VIEW_OFFSETS_RAD)))))}",
              flush=True)
    defaults = cumulative(per_scene, [f"default_{k}" for k in range(len(DEFAULT_VIEW_OFFSETS_RAD))])
    order = greedy(per_scene, "default_0", args.n_views)
    print(f"reachable apples: {n_reachable}")
    print("default views, in order: " + ", ".join(f"{n} -> {c}" for n, c in defaults))
    print("greedy: " + ", ".join(f"{n} -> {c}" for n, c in order))
    for name, _ in order:
        print(f"  {name}: offset {','.join(f'{x:g}' for x in views[name])}")
    if args.out:
        Path(args.out).write_text(json.dumps({
            "seeds": seeds, "min_pixels": args.min_pixels, "n_reachable": n_reachable,
            "views": {k: v.tolist() for k, v in views.items()},
            "seen": [{k: sorted(v) for k, v in s.items()} for s in per_scene],
            "default_order": defaults, "greedy_order": order}, indent=1))
    return 0
