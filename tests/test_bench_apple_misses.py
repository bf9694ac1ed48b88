"""The apple-miss analysis names the right cause for each kind of miss (synthetic label and prediction maps)."""

from __future__ import annotations

import numpy as np
import pytest
from pomona.bench.apple_misses import best_iou, miss_cause, oracle_grouping, summarise

H, W = 40, 60


def _disc(cy: int, cx: int, r: int) -> np.ndarray:
    y, x = np.mgrid[:H, :W]
    return (y - cy) ** 2 + (x - cx) ** 2 <= r * r


@pytest.fixture()
def two_apples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labelled: a large apple 0 and a small apple 1 touching it."""
    big, small = _disc(20, 20, 12), _disc(20, 37, 5) & ~_disc(20, 20, 12)
    gt = np.full((H, W), -1, np.int32)
    gt[big], gt[small] = 0, 1
    return gt, big, small


def test_matched_apple_has_high_iou(two_apples):
    _, big, small = two_apples
    pred = np.where(big, 0, np.where(small, 1, -1)).astype(np.int32)
    assert best_iou(small, pred) == pytest.approx(1.0)
    assert best_iou(big, np.full((H, W), -1, np.int32)) == 0.0


def test_each_cause(two_apples):
    gt, big, small = two_apples
    apple = big | small
    # the semantic map lost the small apple
    assert miss_cause(small, gt, big, np.where(big, 0, -1).astype(np.int32)) == "semantic"
    # seen, but the neighbour's instance took it
    assert miss_cause(small, gt, apple, np.where(apple, 0, -1).astype(np.int32)) == "absorbed"
    # seen, but its pixels belong to no instance
    assert miss_cause(small, gt, apple, np.where(big, 0, -1).astype(np.int32)) == "unassigned"
    # seen, halved between two instances
    left = np.zeros((H, W), bool)
    left[:, :20] = True
    halves = np.where(big & left, 0, np.where(big, 1, -1)).astype(np.int32)
    assert miss_cause(big, gt, apple, halves) == "split"
    # one instance, mostly pixels of no labelled apple
    blob = small | _disc(20, 50, 9)
    assert miss_cause(small, gt, apple | blob, np.where(blob, 0, -1).astype(np.int32)) == "bleeds"
    with pytest.raises(ValueError, match="empty"):
        miss_cause(np.zeros((H, W), bool), gt, apple, gt)


def test_oracle_grouping_is_the_labelled_split_and_components_outside(two_apples):
    gt, big, small = two_apples
    stray = _disc(5, 55, 3)
    pred_apple = big | small | stray
    out, scores = oracle_grouping(gt, pred_apple, np.full((H, W), 0.8, np.float32))
    assert np.array_equal(out[big], np.zeros(big.sum())) and np.all(out[small] == 1)
    assert np.all(out[stray] == 2) and np.all(out[~pred_apple] == -1)
    assert scores == pytest.approx({0: 0.8, 1: 0.8, 2: 0.4})


def test_summary_counts():
    rows = [{"image": "a", "apple": 0, "area_px": 100, "at_border": True, "apple_px_fraction": 0.1,
             "best_iou": 0.0, "cause": "semantic"},
            {"image": "a", "apple": 1, "area_px": 5000, "at_border": False, "apple_px_fraction": 1.0,
             "best_iou": 0.9, "cause": "matched"}]
    m = {"apple_instance_ap50": 0.5}
    s = summarise(rows, m, {"apple_instance_ap50": 0.6})
    assert s["recall_at_iou50"] == 0.5 and s["causes"]["semantic"] == 1 and s["semantic_misses_at_border"] == 1
    assert s["by_area"][0] == {"area_px": [0, 200], "n": 1, "matched": 0, "semantic": 1}


def test_plot_writes_a_png(tmp_path):
    from pomona.bench.apple_misses import plot

    rows = [{"image": "a", "apple": i, "area_px": a, "at_border": False, "apple_px_fraction": 1.0,
             "best_iou": 0.9 if c == "matched" else 0.1, "cause": c}
            for i, (a, c) in enumerate([(150, "semantic"), (800, "absorbed"), (5000, "matched"), (20000, "split")])]
    plot(summarise(rows, {"apple_instance_ap50": 0.25}, {"apple_instance_ap50": 0.5}), tmp_path / "m.png")
    assert (tmp_path / "m.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
