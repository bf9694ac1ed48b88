"""certify.py: the free-space certificate never calls a configuration free that coal finds colliding, so
the checker's verdicts are those of coal alone; and it does certify much of the free space."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from planner_scenes import oracle_scene
from pomona.common import robot_description as rd
from pomona.services.planner import certify
from pomona.services.planner.checker import CheckerConfig, CollisionChecker, single_apple_occupancy
from pomona.sim.generate import START_JOINTS_RAD

SEED = 1003
LO, HI = rd.lower_limits_rad(), rd.upper_limits_rad()


@pytest.fixture(scope="module")
def scene():
    return oracle_scene(SEED)[3]


def _configs(n: int, seed: int) -> np.ndarray:
    """Half uniform in the limits, half around the start pose (near the canopy and the platform)."""
    rng = np.random.default_rng(seed)
    q0 = np.array(START_JOINTS_RAD)
    return np.concatenate([rng.uniform(LO, HI, (n // 2, 6)), np.clip(q0 + rng.normal(0, 0.5, (n // 2, 6)), LO, HI)])


def test_covers_contain_their_shapes() -> None:
    rng = np.random.default_rng(0)
    for r, h in ((0.047, 0.12), (0.03, 0.0), (0.02, 0.005)):
        c, rad = certify._sphere_cover_capsule(r, h)
        u = rng.normal(size=(4000, 3))
        u *= (rng.uniform(0, 1, (4000, 1)) ** (1 / 3)) * r / np.linalg.norm(u, axis=1, keepdims=True)
        pts = u + np.c_[np.zeros((4000, 2)), rng.uniform(-h, h, 4000)]  # inside the capsule
        d = np.linalg.norm(pts[:, None, :] - c[None], axis=2) - rad[None]
        assert np.all(d.min(axis=1) <= 1e-12)
    for half in (np.array([0.01, 0.045, 0.06]), np.array([0.03, 0.03, 0.03]), np.array([0.005, 0.02, 0.09])):
        c, rad = certify._sphere_cover_box(half)
        pts = rng.uniform(-half, half, (4000, 3))
        d = np.linalg.norm(pts[:, None, :] - c[None], axis=2) - rad[None]
        assert np.all(d.min(axis=1) <= 1e-12)


def test_ball_test_matches_the_brute_force_distance_to_voxel_boxes() -> None:
    rng = np.random.default_rng(1)
    res = 0.01
    keys = np.unique(rng.integers(-20, 20, (300, 3)), axis=0)
    pyr = certify.OccupancyPyramid(keys, res)
    lo, hi = keys * res, (keys + 1) * res
    stack = np.empty((64 * (len(pyr.shapes) + 1) + 64, 4), dtype=np.int64)
    n_clear = 0
    for _ in range(3000):
        p = rng.uniform(-0.3, 0.3, 3)
        d = rng.uniform(0.001, 0.1)
        exact = float(np.min(np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)))
        if abs(exact - d) < 1e-9:
            continue
        clear = certify._ball_clear(p, d, pyr.cells, pyr.offsets, pyr.shapes, pyr.origin, res, stack)
        assert clear == (exact > d)
        n_clear += clear
    assert 300 < n_clear < 2700


def test_the_pyramid_holds_every_voxel_the_checkers_use(scene) -> None:
    """Hard voxels at the line re-check's 5 mm and the apples' octree voxels each lie in an occupied 1 cm cell."""
    pyr = certify.OccupancyPyramid.of_scene(scene)
    res = scene.config.resolution_m
    shape0 = pyr.shapes[0]
    occ = pyr.cells[: pyr.offsets[1]].reshape(shape0)
    k_lo = np.round(pyr.origin / res).astype(np.int64)
    fine = [scene.hard_voxels_at(0.005), *(single_apple_occupancy(scene, aid) for aid in scene.apples)]
    for centres in fine:
        keys = np.floor(centres / res).astype(np.int64) - k_lo
        assert np.all((keys >= 0) & (keys < shape0))
        assert np.all(occ[keys[:, 0], keys[:, 1], keys[:, 2]] == 1)


@pytest.mark.parametrize("case", ["no_target", "target_cluster_soft", "held_apple", "fine_voxels"])
def test_certified_configurations_are_free_for_coal(scene, case: str) -> None:
    aid = sorted(scene.apples)[3]
    target, soft, cfg = {
        "no_target": (None, (), CheckerConfig()),
        "target_cluster_soft": (aid, tuple(sorted(scene.apples))[:2], CheckerConfig()),
        "held_apple": (aid, (), CheckerConfig(attached_radius_m=0.04)),
        "fine_voxels": (aid, (), CheckerConfig(voxel_m=0.005)),
    }[case]
    on = CollisionChecker(scene, target, cfg, soft)
    off = CollisionChecker(scene, target, dataclasses.replace(cfg, certify=False), soft)
    assert on.certifier is not None and off.certifier is None
    qs = _configs(4000, 7)
    for pool, margin in ((off.pool, cfg.pad_m), (off.coarse_pool, cfg.coarse_pad_m)):
        cert = on.certifier.free(qs, margin, cfg.self_pad_m)
        hit = np.asarray(pin.computeCollisionsInParallel(1, pool, np.asfortranarray(qs.T), True, False), dtype=bool)
        assert not np.any(cert & hit), f"{int(np.sum(cert & hit))} certified configurations collide in coal"
        assert cert.sum() > 0.6 * (~hit).sum()  # and most of the free space is certified


def test_checker_verdicts_are_unchanged_by_the_certificate(scene) -> None:
    aid = sorted(scene.apples)[5]
    on = CollisionChecker(scene, aid, CheckerConfig())
    off = CollisionChecker(scene, aid, CheckerConfig(certify=False))
    qs = _configs(600, 11)
    assert [on.in_collision(q) for q in qs] == [off.in_collision(q) for q in qs]
    edges = [np.stack([a, b]) for a, b in zip(qs[:300], qs[300:], strict=True)]
    assert [on.path_free(e) for e in edges] == [off.path_free(e) for e in edges]
    assert on.batch_free(qs[:40]) == off.batch_free(qs[:40])
    assert any(on.path_free(e) for e in edges) and not all(on.path_free(e) for e in edges)
