"""Shared helper of the planner tests: a held-out generated scene with oracle perception clouds and
the planning scene built from them (cached per seed, so test modules share one build)."""

from __future__ import annotations

from functools import lru_cache

from pomona.bench import planner as bench
from pomona.services.planner.scene import build_scene
from pomona.sim.generate import generate_scene


@lru_cache(maxsize=4)
def oracle_scene(seed: int):
    """(generated scene, oracle clouds, oracle apple list, planning scene) for ``seed``."""
    sc = generate_scene(seed)
    clouds, apples = bench.oracle_perception(sc)
    return sc, clouds, apples, build_scene(bench.scene_config_for(sc), clouds, apples)


def twin_contacts(sc, segments) -> tuple[list[str], list[str]]:
    """Execute ``segments`` in a fresh twin of ``sc``, each from its own start (every one must be
    accepted); the hard and the soft contacts as ``label:link~object``."""
    from pomona.sim import judge as sim_judge
    from pomona.sim.world import World

    w = World(sc)
    hard: list[str] = []
    soft: list[str] = []
    for seg in segments:
        w.set_arm(seg.positions_rad[0])
        j = sim_judge.execute(w, seg)
        assert j.success, j.message
        for c in j.contacts:
            (hard if c.hard else soft).append(f"{seg.label}:{c.link}~{c.object_name}")
    return hard, soft
