"""Apple instances split, merged and grown by depth (services/perception/depth_grouping.py), on ray-cast spheres
with the D435 depth noise (tests/perception_synth.py), and in the scene update."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
from perception_synth import intrinsics, sphere_scene
from pomona.common.messages import PixelClass
from pomona.services.perception.depth_grouping import (
    STEP_SETS,
    DepthGroupingConfig,
    DepthGroupingError,
    add_arguments,
    config_from_args,
    depth_for_grouping,
    regroup_with_depth,
    step_set,
)
from pomona.services.perception.masks import Segmentation
from pomona.services.perception.pipeline import PerceptionConfig, run_scene_update

# a 4 cm apple, and a 3.2 cm one touching it on its right at the same depth
BIG = (np.array([0.0, 0.0, 0.5]), 0.04)
SMALL_BESIDE = (np.array([0.0721, 0.0, 0.5]), 0.032)
# a 3.5 cm apple behind the big one and to its left, partly hidden by it
SMALL_BEHIND = (np.array([-0.06, 0.01, 0.56]), 0.035)


def _scene(spheres, seed=0):
    frame, cls, inst, _ = sphere_scene(np.random.default_rng(seed), spheres)
    return frame, cls, inst


def _best_iou(mask: np.ndarray, labels: np.ndarray) -> float:
    return max(np.count_nonzero(mask & (labels == k)) / np.count_nonzero(mask | (labels == k))
               for k in range(int(labels.max()) + 1) if k >= 0)


def _regroup(frame, instance_map, scores=None):
    depth = depth_for_grouping(frame.depth, frame.depth_scale_m)
    return regroup_with_depth(instance_map, scores or {}, depth, frame.intrinsics, DepthGroupingConfig())


@pytest.mark.parametrize("neighbour", [SMALL_BESIDE, SMALL_BEHIND], ids=["beside", "behind"])
def test_one_mask_over_two_touching_apples_is_split_along_their_spheres(neighbour):
    frame, _, truth = _scene([BIG, neighbour])
    merged = np.where(truth >= 0, 0, -1).astype(np.int32)  # what the 2D grouping gives: one instance for both
    g = _regroup(frame, merged, {0: 0.9})
    assert g.n_split == 1 and g.n_merged == 0
    ids = sorted(set(np.unique(g.instance_map).tolist()) - {-1})
    assert ids == [0, 1]
    for k in ids:  # each part is one of the apples, to a few edge pixels
        assert _best_iou(g.instance_map == k, truth) > 0.95
    assert np.array_equal(g.instance_map >= 0, truth >= 0)  # no pixel lost or added
    assert g.scores[0] == pytest.approx(0.9)  # the part on the instance's own sphere keeps its score
    assert g.scores[1] == pytest.approx(0.9 * DepthGroupingConfig().split_score_factor)


def test_a_small_apple_mostly_hidden_behind_a_large_one_is_split_off():
    """401 visible pixels against the large apple's 22,900 (1.7 %): above min_split_fraction (0.01 since session
    17), which the 0.03 before refused."""
    big, hidden = (np.array([0.0, 0.0, 0.4]), 0.055), (np.array([0.055, 0.0, 0.55]), 0.03)
    frame, _, truth = _scene([big, hidden])
    assert 0.01 < np.count_nonzero(truth == 1) / np.count_nonzero(truth >= 0) < 0.03
    merged = np.where(truth >= 0, 0, -1).astype(np.int32)
    g = _regroup(frame, merged, {0: 0.9})
    assert g.n_split == 1
    for k in (0, 1):
        assert _best_iou(g.instance_map == k, truth) > 0.95
    depth = depth_for_grouping(frame.depth, frame.depth_scale_m)
    before = regroup_with_depth(merged, {0: 0.9}, depth, frame.intrinsics,
                                dataclasses.replace(DepthGroupingConfig(), min_split_fraction=0.03))
    assert before.n_split == 0


def test_one_apple_cut_in_two_by_a_leaf_is_merged():
    frame, _, truth = _scene([BIG])
    inst = truth.copy()
    x_mid = int(np.median(np.nonzero(truth == 0)[1]))
    col = np.arange(inst.shape[1])[None, :]
    inst[(truth == 0) & (col >= x_mid - 3) & (col < x_mid + 3)] = -1  # a 6 px leaf in front
    inst[(inst == 0) & (col >= x_mid)] = 1  # the right half: a second instance
    g = _regroup(frame, inst, {0: 0.7, 1: 0.8})
    assert g.n_merged == 1 and g.n_split == 0
    assert set(np.unique(g.instance_map).tolist()) == {-1, 0}
    assert np.array_equal(g.instance_map >= 0, inst >= 0)
    assert g.scores == {0: pytest.approx(0.8)}  # the higher score


def test_an_apple_grows_over_its_own_pixels_labelled_leaves_but_not_over_a_leaf_in_front():
    frame, cls, truth = _scene([BIG])
    depth = frame.depth.copy()
    col = np.arange(cls.shape[1])[None, :]
    row = np.arange(cls.shape[0])[:, None]
    ys, xs = np.nonzero(truth == 0)
    x_mid, y_mid = int(np.median(xs)), int(np.median(ys))
    model_cls, model_inst = cls.copy(), truth.copy()
    missed = (truth == 0) & (col < x_mid - 10)  # the model calls the apple's left part leaves
    model_cls[missed], model_inst[missed] = PixelClass.LEAVES, -1
    leaf = (truth == 0) & (col > x_mid + 5) & (row < y_mid - 5)  # a real leaf 7 cm in front of the apple
    depth[leaf] = 430
    model_cls[leaf], model_inst[leaf] = PixelClass.LEAVES, -1
    wall = (truth < 0) & (np.abs(col - x_mid) < 120) & (np.abs(row - y_mid) < 120)  # leaves behind, beside it
    model_cls[wall] = PixelClass.LEAVES
    frame = dataclasses.replace(frame, depth=depth)
    d = depth_for_grouping(frame.depth, frame.depth_scale_m)
    g = regroup_with_depth(model_inst, {0: 0.9}, d, frame.intrinsics, class_map=model_cls)
    apple_now = g.instance_map == 0
    assert g.class_map is not None and g.n_grown_px > 0.9 * np.count_nonzero(missed)
    assert np.count_nonzero(apple_now & missed) > 0.95 * np.count_nonzero(missed)  # its own surface, back
    assert not (apple_now & leaf).any() and not (apple_now & wall).any()
    assert np.array_equal(g.class_map == PixelClass.APPLE, (model_cls == PixelClass.APPLE) | (apple_now & missed))
    assert (model_cls[missed] == PixelClass.LEAVES).all()  # the input is not changed
    # without the class map, or with the step off, nothing grows
    plain = regroup_with_depth(model_inst, {0: 0.9}, d, frame.intrinsics)
    off = regroup_with_depth(model_inst, {0: 0.9}, d, frame.intrinsics, DepthGroupingConfig(grow_onto_leaves=False),
                             class_map=model_cls)
    for r in (plain, off):
        assert r.n_grown_px == 0 and np.array_equal(r.instance_map, model_inst)
    assert plain.class_map is None and np.array_equal(off.class_map, model_cls)


def _unsure_model(truth: np.ndarray, p_inner: float = 0.35) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a model unsure of apple 0 gives: all leaves, no instance, p(apple) = ``p_inner`` on the apple's
    inner pixels (within 0.6 of its image radius of its centroid) and 0.05 elsewhere."""
    ys, xs = np.nonzero(truth == 0)
    r_px = np.sqrt(ys.size / np.pi)
    row, col = np.indices(truth.shape)
    inner = (truth == 0) & ((row - ys.mean()) ** 2 + (col - xs.mean()) ** 2 <= (0.6 * r_px) ** 2)
    p = np.full(truth.shape, 0.05, np.float32)
    p[inner] = p_inner
    return np.full(truth.shape, int(PixelClass.LEAVES), np.uint8), np.full(truth.shape, -1, np.int32), p


def test_an_apple_the_model_was_unsure_of_is_seeded_from_depth_and_grown():
    frame, _, truth = _scene([BIG])
    cls, inst, p = _unsure_model(truth)
    d = depth_for_grouping(frame.depth, frame.depth_scale_m)
    g = regroup_with_depth(inst, {}, d, frame.intrinsics, class_map=cls, apple_probability=p)
    assert g.n_seeded == 1 and set(np.unique(g.instance_map).tolist()) == {-1, 0}
    assert _best_iou(g.instance_map == 0, truth) > 0.95  # the seed, grown over the apple's leaves pixels
    assert g.scores == {0: pytest.approx(DepthGroupingConfig().seed_score_factor * 0.35)}
    assert g.class_map is not None and np.array_equal(g.class_map == PixelClass.APPLE, g.instance_map == 0)
    # below the seed probability, without the probability, or with the step off: nothing
    for kw in ({"apple_probability": np.where(p > 0.1, 0.25, p).astype(np.float32)}, {},
               {"apple_probability": p, "cfg": DepthGroupingConfig(seed_min_probability=None)}):
        cfg = kw.pop("cfg", DepthGroupingConfig())
        r = regroup_with_depth(inst, {}, d, frame.intrinsics, cfg, class_map=cls, **kw)
        assert r.n_seeded == 0 and not (r.instance_map >= 0).any(), kw


def test_no_seed_where_the_background_shows_through_the_sphere_or_on_hard_pixels_or_a_plane():
    frame, _, truth = _scene([BIG])
    cls, inst, p = _unsure_model(truth)
    # a leaf shaped like the apple's cap, and the wall seen around it where the apple's body would be
    hollow = frame.depth.copy()
    hollow[(truth == 0) & (p < 0.1)] = 1600
    d = depth_for_grouping(hollow, frame.depth_scale_m)
    g = regroup_with_depth(inst, {}, d, frame.intrinsics, class_map=cls, apple_probability=p)
    assert g.n_seeded == 0 and not (g.instance_map >= 0).any()
    # the real apple, but labelled branch: a hard obstacle is never taken
    d = depth_for_grouping(frame.depth, frame.depth_scale_m)
    hard = np.full(cls.shape, int(PixelClass.BRANCH), np.uint8)
    g = regroup_with_depth(inst, {}, d, frame.intrinsics, class_map=hard, apple_probability=p)
    assert g.n_seeded == 0 and np.array_equal(g.class_map, hard)
    # a flat patch (a wall 0.6 m away) with the same probability
    flat, _, _ = _scene([], seed=1)
    flat = dataclasses.replace(flat, depth=np.full_like(flat.depth, 600))
    g = regroup_with_depth(inst, {}, depth_for_grouping(flat.depth, 0.001), frame.intrinsics, class_map=cls,
                           apple_probability=p)
    assert g.n_seeded == 0


def test_right_instances_stay_as_they_are():
    """Separate apples, touching apples in separate instances and a lone apple: nothing split or merged."""
    far_apart = (np.array([0.2, -0.05, 0.7]), 0.035)
    frame, cls, truth = _scene([BIG, SMALL_BESIDE, far_apart], seed=3)
    g = regroup_with_depth(truth, {0: 0.9, 1: 0.8, 2: 0.7}, depth_for_grouping(frame.depth, frame.depth_scale_m),
                           frame.intrinsics, class_map=cls)
    assert (g.n_split, g.n_merged, g.n_grown_px) == (0, 0, 0)
    assert np.array_equal(g.instance_map, truth) and np.array_equal(g.class_map, cls)
    assert g.scores == {0: 0.9, 1: 0.8, 2: 0.7}


def test_without_depth_nothing_changes_but_the_score():
    frame, _, truth = _scene([BIG, SMALL_BESIDE])
    merged = np.where(truth >= 0, 0, -1).astype(np.int32)
    frame = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
    g = _regroup(frame, merged, {0: 0.5})
    assert (g.n_split, g.n_merged) == (0, 0)
    # no sphere confirms the instance: its score is lowered, nothing else changes
    assert np.array_equal(g.instance_map, merged) and g.scores == {0: 0.5 * DepthGroupingConfig().unconfirmed_score_factor}
    empty = regroup_with_depth(np.full(merged.shape, -1, np.int32), {}, np.zeros(merged.shape, np.float32),
                               frame.intrinsics)
    assert empty.scores == {} and not (empty.instance_map >= 0).any()


def test_instances_no_apple_like_sphere_confirms_rank_lower():
    """A flat patch labelled apple (a leaf, a box) and a real apple: only the apple keeps its score."""
    frame, _, truth = _scene([BIG])
    depth = frame.depth.copy()
    flat = np.zeros(truth.shape, bool)
    flat[40:100, 40:100] = True
    depth[flat] = 500  # a flat patch 0.5 m away
    inst = truth.copy()
    inst[flat] = 1
    g = regroup_with_depth(inst, {0: 0.6, 1: 0.9}, depth_for_grouping(depth, frame.depth_scale_m), frame.intrinsics)
    factor = DepthGroupingConfig().unconfirmed_score_factor
    assert g.scores == {0: pytest.approx(0.6), 1: pytest.approx(0.9 * factor)}
    off = regroup_with_depth(inst, {0: 0.6, 1: 0.9}, depth_for_grouping(depth, frame.depth_scale_m), frame.intrinsics,
                             DepthGroupingConfig(unconfirmed_score_factor=1.0))
    assert off.scores == {0: pytest.approx(0.6), 1: pytest.approx(0.9)}


def test_named_step_sets():
    base = DepthGroupingConfig()
    assert step_set("all") == base and base.seed_min_probability is not None and base.grow_onto_background
    sets = {name: step_set(name) for name in STEP_SETS}
    assert sets["grow_leaves"].seed_min_probability is None and not sets["grow_leaves"].grow_onto_background
    assert sets["grow_leaves"].grow_onto_leaves and not sets["split_merge"].grow_onto_leaves
    assert sets["grow_leaves_background"].grow_onto_background and sets["grow_leaves_background"].seed_min_probability is None
    assert base.unconfirmed_score_factor < 1 and all(sets[n].unconfirmed_score_factor == 1 for n in STEP_SETS[:-1])
    off = step_set("grow_leaves", enabled=False)
    assert not off.enabled and dataclasses.replace(off, enabled=True) == sets["grow_leaves"]
    with pytest.raises(ValueError, match="expected one of"):
        step_set("everything")


def test_the_tools_options_name_the_step_sets():
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert config_from_args(p.parse_args([])) == step_set("all")
    assert config_from_args(p.parse_args(["--depth-grouping-steps", "grow_leaves"])) == step_set("grow_leaves")
    off = config_from_args(p.parse_args(["--no-depth-grouping", "--depth-grouping-steps", "split_merge"]))
    assert off == step_set("split_merge", enabled=False)
    with pytest.raises(SystemExit):
        p.parse_args(["--depth-grouping-steps", "everything"])


def test_bad_inputs_are_refused_with_what_was_expected():
    intr = intrinsics(64, 48)
    ok_map = np.full((48, 64), -1, np.int32)
    ok_depth = np.zeros((48, 64), np.float32)
    with pytest.raises(DepthGroupingError, match="instance_map: expected an integer"):
        regroup_with_depth(ok_map.astype(np.float32), {}, ok_depth, intr)
    with pytest.raises(DepthGroupingError, match=r"depth_m: expected float metres of shape \(48, 64\)"):
        regroup_with_depth(ok_map, {}, np.zeros((48, 63), np.float32), intr)
    with pytest.raises(DepthGroupingError, match="intrinsics: expected 64x48"):
        regroup_with_depth(ok_map, {}, ok_depth, intrinsics(640, 480))
    with pytest.raises(DepthGroupingError, match=r"class_map: expected uint8 of shape \(48, 64\)"):
        regroup_with_depth(ok_map, {}, ok_depth, intr, class_map=np.zeros((48, 64), np.int32))
    with pytest.raises(DepthGroupingError, match="raw integer"):
        depth_for_grouping(ok_depth, 0.001)
    with pytest.raises(ValueError, match="min_points"):
        DepthGroupingConfig(min_points=3)
    with pytest.raises(ValueError, match="max_parts"):
        DepthGroupingConfig(max_parts=0)
    with pytest.raises(DepthGroupingError, match=r"apple_probability: expected floats of shape \(48, 64\)"):
        regroup_with_depth(ok_map, {}, ok_depth, intr, class_map=np.zeros((48, 64), np.uint8),
                           apple_probability=np.zeros((48, 63), np.float32))
    with pytest.raises(ValueError, match="seed_min_probability must be in"):
        DepthGroupingConfig(seed_min_probability=1.5)


def test_the_scene_update_splits_the_model_instances_but_not_the_oracle_ones():
    frame, cls, truth = _scene([BIG, SMALL_BESIDE])
    merged = np.where(truth >= 0, 0, -1).astype(np.int32)
    on = run_scene_update(frame, Segmentation(cls, merged, source="model"))
    off = run_scene_update(frame, Segmentation(cls, merged, source="model"),
                           PerceptionConfig(depth_grouping=DepthGroupingConfig(enabled=False)))
    oracle = run_scene_update(frame, Segmentation(cls, merged, source="oracle"))
    assert len(on.detections) == 2 and "depth_grouping" in on.timings_ms
    assert on.segmentation is not None  # the estimates' ids are the regrouped segmentation's
    for est in on.estimates:
        assert _best_iou(on.segmentation.instance_map == est.instance_id, truth) > 0.95
    radii = sorted(d.radius_m for d in on.detections)
    assert radii == pytest.approx([SMALL_BESIDE[1], BIG[1]], abs=0.002)
    # without it, one instance over two apples is one detection (or none, if the fit is implausible)
    assert len(off.detections) <= 1 and "depth_grouping" not in off.timings_ms
    assert len(oracle.detections) <= 1 and "depth_grouping" not in oracle.timings_ms
    assert (cls == PixelClass.APPLE).sum() == (truth >= 0).sum()
