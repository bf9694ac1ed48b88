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
from pomona.services.planner.checker import (
    CheckerConfig,
    CollisionChecker,
    apple_occupancy,
    single_apple_occupancy,
)
from pomona.sim.generate import START_JOINTS_RAD

SEED = 1003
LO, HI = rd.lower_limits_rad(), rd.upper_limits_rad()
NO_HOLE = np.array([0.0, 0.0, 0.0, -1.0])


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
        clear = certify._ball_clear(p, d, pyr.cells, pyr.offsets, pyr.shapes, pyr.origin, res, NO_HOLE, stack)
        assert clear == (exact > d)
        n_clear += clear
    assert 300 < n_clear < 2700


def test_the_pyramid_holds_every_hard_voxel_the_checkers_use(scene) -> None:
    """Hard voxels at the line re-check's 5 mm each lie in an occupied 1 cm cell."""
    pyr = certify.OccupancyPyramid.of_scene(scene)
    res = scene.config.resolution_m
    shape0 = pyr.shapes[0]
    occ = pyr.cells[: pyr.offsets[1]].reshape(shape0)
    k_lo = np.round(pyr.origin / res).astype(np.int64)
    for centres in (scene.hard_voxels_base_m, scene.hard_voxels_at(0.005)):
        keys = np.floor(centres / res).astype(np.int64) - k_lo
        assert np.all((keys >= 0) & (keys < shape0))
        assert np.all(occ[keys[:, 0], keys[:, 1], keys[:, 2]] == 1)


def test_apple_bounds_hold_every_apple_voxel_box_of_the_kept_apples(scene) -> None:
    """Every corner of every voxel box of a kept apple's octree voxels lies in its grown sphere or petiole
    capsule (the box is convex, and so are they... each box lies in one of the two, checked by its corners
    against the one its centre is nearer); the left-out apples are not in the bounds, nor the apples out of
    the workspace, which the checker's octree leaves out too (and they are in this scene)."""
    ids = sorted(scene.apples)
    left_out = (ids[0], ids[1])
    bounds = certify.AppleBounds(scene, left_out)
    kept = [aid for aid in ids[2:] if scene.apple_in_workspace(aid)]
    assert 0 < len(kept) < len(ids) - 2
    assert len(bounds.radius) == len(kept)
    octree_voxels = apple_occupancy(scene, left_out)
    assert len(octree_voxels) == sum(len(single_apple_occupancy(scene, aid)) for aid in kept)
    half = scene.config.apple_resolution_m / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    for k, aid in enumerate(kept):
        a = scene.apples[aid]
        assert np.allclose(bounds.centre[k], a.centre_base_m)
        boxes = single_apple_occupancy(scene, aid)[:, None, :] + corners[None]  # (n, 8, 3)
        d_sphere = np.linalg.norm(boxes - a.centre_base_m, axis=2) - bounds.radius[k]
        v = a.petiole_p1_base_m - a.petiole_p0_base_m
        t = np.clip((boxes - a.petiole_p0_base_m) @ v / (v @ v), 0.0, 1.0)
        axis = a.petiole_p0_base_m + t[..., None] * v
        d_petiole = np.linalg.norm(boxes - axis, axis=2) - bounds.petiole_radius
        inside = np.all(d_sphere <= 1e-12, axis=1) | np.all(d_petiole <= 1e-12, axis=1)
        assert np.all(inside), f"apple {aid}: {int(np.sum(~inside))} voxel boxes stick out of the bounds"


def test_apples_test_matches_the_brute_force_distances() -> None:
    rng = np.random.default_rng(2)
    n = 12
    c = rng.uniform(-0.2, 0.2, (n, 3))
    r = rng.uniform(0.03, 0.05, n)
    p0 = c + np.array([0.0, 0.0, 0.04])
    p1 = p0 + rng.normal(0, 0.01, (n, 3)) + np.array([0.0, 0.0, 0.03])
    pr = 0.006
    n_clear = 0
    for _ in range(3000):
        p = rng.uniform(-0.3, 0.3, 3)
        d = rng.uniform(0.001, 0.08)
        v = p1 - p0
        t = np.clip(np.sum((p - p0) * v, axis=1) / np.sum(v * v, axis=1), 0.0, 1.0)
        gap = min(float(np.min(np.linalg.norm(p - c, axis=1) - r)),
                  float(np.min(np.linalg.norm(p - (p0 + t[:, None] * v), axis=1) - pr)))
        if abs(gap - d) < 1e-9:
            continue
        clear = certify._apples_clear(p, d, c, r, p0, p1, pr)
        assert clear == (gap > d)
        n_clear += clear
    assert 300 < n_clear < 2700


def test_a_gripper_at_its_target_apple_can_be_certified(scene) -> None:
    """The target apple and the hard voxels its checker drops around it are not obstacles of the
    certificate either: along planned approach lines (the fingers closing in on the apple), it certifies
    configurations, and none that coal finds colliding (with the 1 cm voxels, the lines' 5 mm ones, and
    an apple held, whose checker clears another margin)."""
    from pomona.common.messages import PlanRequest
    from pomona.services.planner.core import PlanFailure, Planner, build_problem

    planner = Planner(scene)
    cfg = CheckerConfig()
    n_planned = n_configs = n_certified = n_hit = 0
    for aid in sorted(scene.apples):
        try:
            res = planner.solve(build_problem(PlanRequest(f"c-{aid}", np.array(START_JOINTS_RAD), "apple",
                                                          apple_id=aid, timeout_s=5.0), scene, planner.config))
        except PlanFailure:
            continue
        qs = next(seg.positions_rad for seg in res.segments if seg.label == "approach")
        soft = planner.cluster_mates(aid)  # the planner's approach may brush the apples touching the target
        for c in (cfg, dataclasses.replace(cfg, voxel_m=0.005), dataclasses.replace(cfg, attached_radius_m=0.04)):
            chk = CollisionChecker(scene, aid, dataclasses.replace(c, certify=False), soft)
            cert = CollisionChecker(scene, aid, c, soft).certifier
            assert cert is not None
            hit = np.asarray(pin.computeCollisionsInParallel(1, chk.pool, np.asfortranarray(qs.T), True, False), bool)
            ok = cert.free(qs, c.pad_m, c.self_pad_m)
            assert not np.any(ok & hit), f"{int(np.sum(ok & hit))} certified configurations collide in coal ({c})"
            if c is cfg:
                n_planned, n_configs, n_certified = n_planned + 1, n_configs + len(qs), n_certified + int(ok.sum())
                n_hit += int(hit.sum())
        if n_planned == 4:
            break
    assert n_planned == 4
    # seen: 386 of the 618 (564 free for coal); 0 before the target and its cleared voxels were left out
    assert n_certified > 0.4 * (n_configs - n_hit), (n_certified, n_configs, n_hit)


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


@pytest.mark.parametrize("attached_radius_m", [0.0, 0.04])
def test_self_certified_configurations_have_no_self_collision_in_coal(scene, attached_radius_m: float) -> None:
    """The certificate's self part (``Certifier.self_free``, the dense self check of ``path_free``) never passes a
    configuration whose self pairs collide in coal, and passes most of those that do not."""
    cfg = CheckerConfig(attached_radius_m=attached_radius_m)
    on = CollisionChecker(scene, None, cfg)
    assert on.certifier is not None
    qs = _configs(4000, 13)
    cert = on.certifier.self_free(qs, cfg.self_pad_m)
    hit = np.asarray(pin.computeCollisionsInParallel(1, on.self_pool, np.asfortranarray(qs.T), True, False), bool)
    assert 0.1 * len(qs) < hit.sum() < 0.9 * len(qs)  # random configurations: many self-collide
    assert not np.any(cert & hit), f"{int(np.sum(cert & hit))} self-certified configurations self-collide in coal"
    assert cert.sum() > 0.6 * (~hit).sum()
    # the self pool has the self pairs alone: where the full check finds a configuration free, so does it
    full = np.asarray(pin.computeCollisionsInParallel(1, on.pool, np.asfortranarray(qs.T), True, False), bool)
    assert not np.any(hit & ~full)
    assert on.self_batch_free(qs[~hit][:50]) and not on.self_batch_free(qs[hit][:5])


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


def test_batch_free_stops_at_the_first_collision_with_the_verdict_of_every_configuration(scene) -> None:
    """batch_free works in doubling chunks and stops at the first collision; its verdict must be that of
    checking every configuration in coal, wherever in the batch the collision lies (first chunk, a later
    chunk, the last configuration) or when there is none."""
    aid = sorted(scene.apples)[5]
    on = CollisionChecker(scene, aid, CheckerConfig())
    off = CollisionChecker(scene, aid, CheckerConfig(certify=False))
    qs = _configs(3000, 13)
    hit = np.asarray(pin.computeCollisionsInParallel(1, off.pool, np.asfortranarray(qs.T), True, False), dtype=bool)
    free_q, hit_q = qs[~hit], qs[hit]
    assert len(free_q) > 200 and len(hit_q) > 10
    for n in (1, 7, 8, 9, 24, 25, 100, 200):
        batch = free_q[:n]
        assert on.batch_free(batch) and off.batch_free(batch)
        for at in sorted({0, n // 2, n - 1, min(n - 1, 8), min(n - 1, 23)}):
            bad = batch.copy()
            bad[at] = hit_q[at % len(hit_q)]
            assert not on.batch_free(bad), (n, at)
            assert not off.batch_free(bad), (n, at)
    # a collision at the start costs the first chunk only, not a check of the whole batch
    bad = free_q[:200].copy()
    bad[0] = hit_q[0]
    n0 = on.n_checks
    assert not on.batch_free(bad)
    assert on.n_checks - n0 <= 8


# An edge of 7.4 cm (motion bound) whose ends are free but whose middle has the gripper body inside the forearm
# (6 of its 8 dense samples collide), found by a search in this scene (docs/BENCHMARKS.md, Planner, session 17).
# The sparse level stands for half a coarse step (3.8 cm) either side of a sample, with the obstacles at the
# coarse margin (4 cm) but self pairs at the fine one (8 mm); since session 18 path_free checks the dense
# samples that it stands for for self-collision alone, which closed the gap that coal alone had here.
SELF_GAP_EDGE = np.array([[-0.04653, -0.2902, -1.07151, -0.81309, -2.42741, -2.15358],
                          [-0.01009, -0.27127, -1.07769, -0.81519, -2.40977, -2.07743]])


def _dense_self_hits(chk: CollisionChecker) -> int:
    qf, _ = chk.param_samples(SELF_GAP_EDGE, chk.config.step_m)
    return int(np.sum(pin.computeCollisionsInParallel(1, chk.pool, np.asfortranarray(qf.T), True, False)))


def test_the_planners_checker_refuses_an_edge_through_a_self_collision_between_sparse_samples(scene) -> None:
    chk = CollisionChecker(scene, None, CheckerConfig())
    assert not chk.in_collision(SELF_GAP_EDGE[0]) and not chk.in_collision(SELF_GAP_EDGE[1])
    assert _dense_self_hits(chk) >= 4
    assert ("forearm_link_capsule", "gripper_body_box") in chk.colliding_pairs(SELF_GAP_EDGE.mean(axis=0))
    assert not chk.path_free(SELF_GAP_EDGE)  # the certificate's sparse samples are not free: dense level


def test_coal_alone_refuses_an_edge_through_a_self_collision_between_sparse_samples(scene) -> None:
    chk = CollisionChecker(scene, None, CheckerConfig(certify=False))
    assert _dense_self_hits(chk) >= 4
    assert not chk.path_free(SELF_GAP_EDGE)
