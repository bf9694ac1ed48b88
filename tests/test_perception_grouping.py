"""Apple instance grouping (centre heatmap + offsets -> instances) and its instance scores."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pomona.common.messages import PixelClass
from pomona.services.perception.infer import GroupingParams, group_instances
from pomona.services.perception.model import OFFSET_SCALE_PX


def _discs(h, w, discs):
    yy, xx = np.mgrid[0:h, 0:w]
    gt = np.full((h, w), -1, np.int32)
    for k, (cy, cx, r) in enumerate(discs):
        gt[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = k
    return gt


def _heads(h, w, discs, peak_logits, with_centre):
    """Heatmap with a one-cell peak per disc (if asked) and offsets pointing at the nearest disc centre."""
    heat = np.full((1, h // 4, w // 4), -8.0, np.float32)
    gy, gx = np.mgrid[0: h // 4, 0: w // 4] * 4 + 1.5
    d2 = np.stack([(gy - cy) ** 2 + (gx - cx) ** 2 for cy, cx, _ in discs])
    owner = d2.argmin(0)
    off = np.zeros((2, h // 4, w // 4), np.float32)
    for k, (cy, cx, _) in enumerate(discs):
        if with_centre[k]:
            heat[0, cy // 4, cx // 4] = peak_logits[k]
        sel = owner == k
        off[0][sel] = ((cy - gy) / OFFSET_SCALE_PX)[sel]
        off[1][sel] = ((cx - gx) / OFFSET_SCALE_PX)[sel]
    return torch.from_numpy(heat), torch.from_numpy(off)


def _group(gt, heat, off, conf=0.9, params=None):
    params = params or GroupingParams()
    cls = torch.from_numpy(np.where(gt >= 0, int(PixelClass.APPLE), 0).astype(np.uint8))
    return group_instances(cls, torch.full(gt.shape, conf), heat, off, params)[1]


def _best_iou(instances, gt, k):
    return max(np.logical_and(i.mask, gt == k).sum() / np.logical_or(i.mask, gt == k).sum() for i in instances)


def test_touching_apples_with_unequal_peaks_separate():
    h, w = 160, 224
    discs = [(80, 70, 32), (80, 134, 32)]  # touch at x = 102; centres 64 px = 16 cells apart
    gt = _discs(h, w, discs)
    heat, off = _heads(h, w, discs, peak_logits=[4.0, -0.5], with_centre=[True, True])  # sigmoid 0.98 and 0.38
    inst = _group(gt, heat, off)
    assert len(inst) == 2
    assert min(_best_iou(inst, gt, k) for k in range(2)) > 0.95


def test_scores_rank_whole_confident_apples_above_small_blobs():
    h, w = 192, 256
    discs = [(60, 60, 40), (60, 190, 6), (150, 120, 30)]  # big, tiny (113 px), and one without a centre peak
    gt = _discs(h, w, discs)
    heat, off = _heads(h, w, discs, peak_logits=[3.0, 3.0, 3.0], with_centre=[True, True, False])
    inst = _group(gt, heat, off)
    assert len(inst) == 3
    by_disc = {int(np.argmax([np.logical_and(i.mask, gt == k).sum() for k in range(3)])): i.score for i in inst}
    assert all(0.0 < s <= 1.0 for s in by_disc.values())
    p = GroupingParams()
    c = float(torch.sigmoid(torch.tensor(3.0)))
    big_area = int((gt == 0).sum())
    assert by_disc[0] == pytest.approx(p.instance_score(c, 0.9, big_area), rel=1e-5)
    assert by_disc[0] > by_disc[1]  # same centre score and confidence, far smaller
    # the component without a peak gets leftover_score in place of the centre term
    assert by_disc[2] == pytest.approx(p.leftover_score * 0.9 * min(1.0, (gt == 2).sum() / p.area_score_px)
                                       ** p.area_score_power, rel=1e-5)
    assert by_disc[2] < by_disc[0]


def test_instance_score_formula_and_validation():
    p = GroupingParams(centre_score_power=0.5, area_score_px=1000.0, area_score_power=0.5, leftover_score=0.4)
    assert p.instance_score(0.64, 0.5, 250) == pytest.approx(0.8 * 0.5 * 0.5)
    assert p.instance_score(0.64, 0.5, 5000) == pytest.approx(0.8 * 0.5)  # area term saturates at 1
    assert p.instance_score(None, 0.5, 5000) == pytest.approx(0.4 * 0.5)
    with pytest.raises(ValueError, match="nms_kernel"):
        GroupingParams(nms_kernel=8)
    with pytest.raises(ValueError, match="area_score_px"):
        GroupingParams(area_score_px=0.0)
