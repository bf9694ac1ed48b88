"""Masks: erosion, the per-class masks, leaves = the rest, touching apples kept apart."""

from __future__ import annotations

import numpy as np
import pytest
from pomona.common.messages import PixelClass
from pomona.services.perception.masks import (
    Segmentation,
    SegmentationError,
    as_segmentation,
    build_masks,
    erode_mask,
)


def _disc(h, w, cy, cx, r):
    v, u = np.mgrid[:h, :w]
    return (v - cy) ** 2 + (u - cx) ** 2 <= r * r


@pytest.mark.parametrize("k", [0, 1, 3, 5])
def test_erosion_shrinks_a_disc_by_k_pixels(k):
    m = _disc(80, 80, 40, 40, 20)
    e = erode_mask(m, k)
    assert e.sum() <= m.sum() and not (e & ~m).any()
    r_eff = np.sqrt(e.sum() / np.pi)
    assert abs(r_eff - (20 - k)) < 1.0


def test_erosion_does_not_eat_from_the_image_border():
    m = np.zeros((20, 20), bool)
    m[:, :6] = True  # an apple cut by the left border
    e = erode_mask(m, 2)
    assert e[:, :4].all() and not e[:, 4:].any()


def _seg():
    h, w = 60, 90
    cm = np.full((h, w), int(PixelClass.LEAVES), np.uint8)
    im = np.full((h, w), -1, np.int32)
    a, b = _disc(h, w, 30, 30, 12), _disc(h, w, 30, 53, 12)  # touching apples
    b &= ~a
    cm[a | b] = PixelClass.APPLE
    im[a], im[b] = 4, 9
    cm[:5, :] = PixelClass.BACKGROUND
    cm[50:53, :] = PixelClass.METAL_WIRE
    cm[:, 80:84] = PixelClass.BRANCH
    cm[5:8, 5:8] = PixelClass.APPLE  # apple pixels with no instance id
    tiny = _disc(h, w, 45, 70, 2)
    cm[tiny] = PixelClass.APPLE
    im[tiny] = 11
    return Segmentation(cm, im)


def test_build_masks_classes_and_leaves_are_the_rest():
    seg = _seg()
    m = build_masks(seg, apple_erosion_px=2, min_apple_pixels=30)
    assert [a.instance_id for a in m.apples] == [4, 9]
    assert m.dropped_instances == [11]
    a4, a9 = m.apples
    assert not (a4.mask & a9.mask).any()
    # erosion separated the touching pair by at least 2 * 2 pixels along the row
    row = 30
    gap = np.flatnonzero(~(a4.mask[row] | a9.mask[row]))
    assert ((gap > 30) & (gap < 53)).sum() >= 4
    cm = seg.class_map
    np.testing.assert_array_equal(m.branch, cm == PixelClass.BRANCH)
    np.testing.assert_array_equal(m.metal_wire, cm == PixelClass.METAL_WIRE)
    np.testing.assert_array_equal(m.background, cm == PixelClass.BACKGROUND)
    np.testing.assert_array_equal(m.leaves, cm == PixelClass.LEAVES)
    assert not m.leaves[5:8, 5:8].any()  # unassigned apple pixels are not leaves


def test_segmentation_validates_its_arrays():
    cm = np.zeros((4, 4), np.uint8)
    with pytest.raises(SegmentationError, match="instance_map"):
        Segmentation(cm, np.zeros((4, 5), np.int32))
    with pytest.raises(SegmentationError, match="PixelClass"):
        Segmentation(cm + 9, np.zeros((4, 4), np.int32))
    with pytest.raises(SegmentationError, match="uint8"):
        Segmentation(cm.astype(np.int64), np.zeros((4, 4), np.int32))


def test_as_segmentation_takes_the_models_instance_scores():
    from pomona.services.perception.infer import InstanceMask, SegmentationResult

    seg = _seg()
    result = SegmentationResult(class_map=seg.class_map, confidence=np.full(seg.class_map.shape, 0.9, np.float32),
                                instance_map=seg.instance_map,
                                instances=[InstanceMask(4, seg.instance_map == 4, 0.37)])
    m = build_masks(as_segmentation(result))
    conf = {a.instance_id: a.confidence for a in m.apples}
    assert conf[4] == pytest.approx(0.37)  # the model's score
    assert conf[9] == pytest.approx(0.9)  # no score: the mean pixel confidence
