"""Apple instances split, merged and grown by depth (services/perception/depth_grouping.py), on ray-cast spheres
with the D435 depth noise (tests/perception_synth.py), and in the scene update."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from perception_synth import intrinsics, sphere_scene
from pomona.common.messages import PixelClass
from pomona.services.perception.depth_grouping import (
    DepthGroupingConfig,
    DepthGroupingError,
    depth_for_grouping,
    regroup_with_depth,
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


def test_right_instances_stay_as_they_are():
    """Separate apples, touching apples in separate instances and a lone apple: nothing split or merged."""
    far_apart = (np.array([0.2, -0.05, 0.7]), 0.035)
    frame, cls, truth = _scene([BIG, SMALL_BESIDE, far_apart], seed=3)
    g = regroup_with_depth(truth, {0: 0.9, 1: 0.8, 2: 0.7}, depth_for_grouping(frame.depth, frame.depth_scale_m),
                           frame.intrinsics, class_map=cls)
    assert (g.n_split, g.n_merged, g.n_grown_px) == (0, 0, 0)
    assert np.array_equal(g.instance_map, truth) and np.array_equal(g.class_map, cls)
    assert g.scores == {0: 0.9, 1: 0.8, 2: 0.7}


def test_without_depth_nothing_changes():
    frame, _, truth = _scene([BIG, SMALL_BESIDE])
    merged = np.where(truth >= 0, 0, -1).astype(np.int32)
    frame = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
    g = _regroup(frame, merged, {0: 0.5})
    assert (g.n_split, g.n_merged) == (0, 0)
    assert np.array_equal(g.instance_map, merged) and g.scores == {0: 0.5}
    empty = regroup_with_depth(np.full(merged.shape, -1, np.int32), {}, np.zeros(merged.shape, np.float32),
                               frame.intrinsics)
    assert empty.scores == {} and not (empty.instance_map >= 0).any()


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
