"""Metrics against hand-computed cases, and ``pomona evaluate`` writing metrics.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pomona.common.messages import PixelClass
from pomona.services.perception.datasets import write_index, write_sample
from pomona.services.perception.evaluate import main as evaluate_main
from pomona.services.perception.metrics import (
    SegmentationEvaluator,
    average_precision,
    components,
    iou_matrix,
    match_image,
    touching_instances,
)
from pomona.services.perception.model import ModelConfig, build_model
from pomona.services.perception.toy_scenes import toy_sample
from pomona.services.perception.train import TrainConfig, save_checkpoint


def test_average_precision_hand_computed():
    # TP, FP, TP against 2 GT: precision envelope 1.0 up to recall 0.5, then 2/3 up to recall 1
    # 101-point sampling: 51 points at 1.0 (r = 0..0.5) and 50 at 2/3 -> (51 + 50 * 2/3) / 101
    ap = average_precision(np.array([True, False, True]), np.array([0.9, 0.8, 0.7]), 2)
    assert ap == pytest.approx((51 + 50 * 2 / 3) / 101)
    assert average_precision(np.array([True, True]), np.array([0.5, 0.4]), 2) == pytest.approx(1.0)
    # the FP ranked first: precision 1/2 at recall 1/2, 2/3 at recall 1 -> envelope 2/3 everywhere
    assert average_precision(np.array([False, True, True]), np.array([0.9, 0.8, 0.7]), 2) == pytest.approx(2 / 3)
    assert average_precision(np.zeros(0, bool), np.zeros(0), 3) == 0.0
    assert np.isnan(average_precision(np.zeros(0, bool), np.zeros(0), 0))
    # only one of two GT found: recall never passes 0.5 -> 51 of 101 points
    assert average_precision(np.array([True]), np.array([0.9]), 2) == pytest.approx(51 / 101)


def test_iou_matrix_and_matching_hand_made():
    gt = np.full((4, 6), -1, np.int32)
    gt[:, 0:3] = 0  # 12 px
    gt[:, 3:6] = 1  # 12 px
    pred = np.full((4, 6), -1, np.int32)
    pred[:, 0:2] = 0  # 8 px inside gt 0: IoU 8/12
    pred[:, 2:6] = 1  # 16 px: 4 in gt 0, 12 in gt 1: IoU 12/16 with gt 1, 4/24 with gt 0
    iou = iou_matrix(pred, 2, gt, 2)
    np.testing.assert_allclose(iou, [[8 / 12, 0.0], [4 / 24, 12 / 16]])
    tp, ign = match_image(iou, np.array([0.9, 0.8]), 0.5)
    assert tp.tolist() == [True, True] and not ign.any()
    tp, _ = match_image(iou, np.array([0.9, 0.8]), 0.7)
    assert tp.tolist() == [False, True]
    # ignored GT absorbs a prediction without it counting as FP
    tp, ign = match_image(iou, np.array([0.9, 0.8]), 0.5, gt_ignore=np.array([True, False]))
    assert tp.tolist() == [False, True] and ign.tolist() == [True, False]


def test_components_and_touching():
    m = np.zeros((10, 10), bool)
    m[0:3, 0:3] = True
    m[6:9, 6:9] = True
    m[0, 9] = True  # 1 px: below min area
    lab, n = components(m, min_area_px=4)
    assert n == 2 and (lab[0, 9] == -1)
    inst = np.full((10, 10), -1, np.int32)
    inst[0:3, 0:3] = 0
    inst[0:3, 3:6] = 1  # touches 0
    inst[3, 6] = 2  # touches 1 diagonally
    inst[8:10, 8:10] = 3
    assert touching_instances(inst).tolist() == [True, True, True, False]


def test_evaluator_perfect_and_merged_apples():
    s = toy_sample(3)
    ev = SegmentationEvaluator()
    scores = {int(i): 0.9 for i in np.unique(s.instance_map) if i >= 0}
    conf = np.full(s.class_map.shape, 0.9, np.float32)
    ev.add(s.class_map, conf, s.instance_map, scores, s.class_map, s.instance_map)
    r = ev.result()
    assert r["n_images"] == 1
    for c in ("apple", "branch", "metal_wire", "background"):
        assert r["per_class"][c]["iou"] == pytest.approx(1.0)
        assert r["per_class"][c]["mask_ap50_95"] == pytest.approx(1.0)
    assert r["apple_instance_ap50"] == pytest.approx(1.0)
    assert r["n_gt_touching_apples"] >= 2 and r["apple_touching_ap50"] == pytest.approx(1.0)
    # merge the touching pair into one predicted instance: both touching apples are missed at IoU 0.5
    merged = s.instance_map.copy()
    touch = touching_instances(s.instance_map)
    ids = np.flatnonzero(touch)
    merged[np.isin(merged, ids)] = ids[0]
    ev2 = SegmentationEvaluator()
    ev2.add(s.class_map, conf, merged, scores, s.class_map, s.instance_map)
    r2 = ev2.result()
    assert r2["per_class"]["apple"]["iou"] == pytest.approx(1.0)  # semantics unchanged
    assert r2["apple_touching_ap50"] < 0.6 and r2["apple_instance_ap50"] < 1.0


def test_apple_ap50_by_area_follows_cocos_size_ranges():
    """One small (20x20 px) and one large (120x120 px) labelled apple; the prediction finds only the large
    one, plus a false small blob: small AP50 0, large AP50 1, no medium apples (None)."""
    h, w = 300, 400
    cls = np.zeros((h, w), np.uint8)
    inst = np.full((h, w), -1, np.int32)
    cls[10:30, 10:30], inst[10:30, 10:30] = PixelClass.APPLE, 0
    cls[100:220, 200:320], inst[100:220, 200:320] = PixelClass.APPLE, 1
    pred_inst = np.full((h, w), -1, np.int32)
    pred_inst[100:220, 200:320] = 5
    pred_inst[250:270, 10:30] = 6  # a small false positive (outside every labelled apple)
    pred_cls = np.where(pred_inst >= 0, int(PixelClass.APPLE), 0).astype(np.uint8)
    ev = SegmentationEvaluator()
    ev.add(pred_cls, np.full((h, w), 0.9, np.float32), pred_inst, {5: 0.9, 6: 0.8}, cls, inst)
    r = ev.result()
    assert r["n_gt_apples_by_area"] == {"small": 1, "medium": 0, "large": 1}
    assert r["apple_ap50_by_area"]["small"] == pytest.approx(0.0)
    assert r["apple_ap50_by_area"]["large"] == pytest.approx(1.0)  # the small false blob is not counted here
    assert r["apple_ap50_by_area"]["medium"] is None
    # all sizes: 1 of 2 found, ranked first: precision 1 at the 51 of 101 recall points up to 0.5
    assert r["apple_instance_ap50"] == pytest.approx(51 / 101)


@pytest.fixture()
def tiny_dataset_and_weights(tmp_path):
    for i in range(3):
        write_sample(tmp_path / "data", toy_sample(i, 96, 128))
    write_index(tmp_path / "data", "toy", [{"name": f"toy{i:05d}"} for i in range(3)])
    torch.manual_seed(0)
    w = tmp_path / "w.pt"
    save_checkpoint(w, build_model(ModelConfig()), TrainConfig(), {})
    return tmp_path / "data", w


def test_evaluate_writes_metrics_json(tiny_dataset_and_weights, tmp_path, capsys):
    data, w = tiny_dataset_and_weights
    out = tmp_path / "eval"
    assert evaluate_main(["--data", str(data), "--format", "twin", "--out", str(out), "--weights", str(w),
                          "--no-progress", "--threshold", "metal_wire=0.2"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_images"] == 3
    for c in PixelClass:
        entry = m["per_class"][c.name.lower()]
        assert "iou" in entry
    for c in ("apple", "branch", "metal_wire", "background"):
        assert {"iou", "mask_ap50", "mask_ap50_95"} <= set(m["per_class"][c])
    assert "apple_instance_ap50" in m and "apple_touching_ap50" in m
    assert m["model"]["name"] == "w" and len(m["model"]["sha256"]) == 64
    assert m["thresholds"]["metal_wire"] == pytest.approx(0.2) and m["thresholds"]["apple"] == 0.5
    assert len(list((out / "overlays").glob("*.png"))) == 3
    assert "mask AP50" in capsys.readouterr().out


@pytest.fixture(scope="module")
def twin_frames(tmp_path_factory):
    """Two labeled frames rendered by the twin (held-out seed 1000, never trained on)."""
    from pomona.services.perception.twin_data import generate_dataset

    out = tmp_path_factory.mktemp("twin") / "data"
    assert generate_dataset([1000], out, views_per_scene=2, progress=False) == 2
    return out


def test_tune_grouping_starts_where_evaluate_is_and_never_ends_lower(twin_frames, tmp_path):
    """With the shipped weights on twin frames: its starting score is `pomona evaluate`'s apple AP50."""
    from pomona.bench import tune_grouping
    from pomona.services.perception.infer import DEFAULT_WEIGHTS

    data, w = twin_frames, DEFAULT_WEIGHTS
    assert tune_grouping.main(["--weights", str(w), "--data", str(data), "--format", "twin", "--passes", "1",
                               "--out", str(tmp_path / "tg")]) == 0
    r = json.loads((tmp_path / "tg" / "grouping.json").read_text())
    assert r["n_images"] == 2
    assert len(r["tried"]) >= 1 + sum(len(v) - 1 for v in tune_grouping.GRID.values())  # one full pass at least
    assert r["best"]["ap50"] >= r["start"]["ap50"]
    assert set(r["changed"]) <= set(tune_grouping.GRID)
    # its starting score is the apple instance AP50 that `pomona evaluate` reports for these weights
    assert evaluate_main(["--data", str(data), "--format", "twin", "--out", str(tmp_path / "ev"), "--weights", str(w),
                          "--no-progress"]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    # the twin frames carry depth, so evaluate also reports the 2D grouping alone, which is what tune_grouping tunes
    flat = m["apple_2d_grouping"]
    assert m["depth_grouping"]["n_images_with_depth"] == 2 and m["depth_grouping"]["enabled"]
    assert flat["apple_instance_ap50"] > 0.2  # not a vacuous comparison
    assert r["start"]["ap50"] == pytest.approx(flat["apple_instance_ap50"], abs=1e-9)
    # with --with-depth it starts where the scene update ends: evaluate's figure after the depth grouping
    assert tune_grouping.main(["--weights", str(w), "--data", str(data), "--format", "twin", "--passes", "1",
                               "--with-depth", "--out", str(tmp_path / "tgd")]) == 0
    rd = json.loads((tmp_path / "tgd" / "grouping.json").read_text())
    assert m["apple_instance_ap50"] != pytest.approx(flat["apple_instance_ap50"], abs=1e-6)  # depth changed it here
    assert rd["with_depth"] and rd["start"]["ap50"] == pytest.approx(m["apple_instance_ap50"], abs=1e-9)


def test_depth_grouping_bench_times_every_step_set_and_counts_what_evaluate_counts(twin_frames, tmp_path):
    """`pomona bench depth_grouping` on twin frames: every named step set, and the default's counts are
    `pomona evaluate`'s; `--depth-grouping-steps split_merge` grows nothing and seeds nothing."""
    from pomona.bench import depth_grouping as bench
    from pomona.services.perception.depth_grouping import STEP_SETS

    assert bench.main(["--data", str(twin_frames), "--out", str(tmp_path / "b"), "--repeats", "1"]) == 0
    r = json.loads((tmp_path / "b" / "depth_grouping.json").read_text())
    assert r["n_frames"] == 2 and list(r["variants"]) == list(STEP_SETS)
    assert r["variants"]["grow_leaves"]["ratio_to_grow_leaves"] == pytest.approx(1.0)
    assert all(v["ms_median"] > 0 for v in r["variants"].values())
    assert r["variants"]["split_merge"]["n_grown_px"] == 0 and r["variants"]["split_merge"]["n_seeded"] == 0
    assert evaluate_main(["--data", str(twin_frames), "--format", "twin", "--out", str(tmp_path / "ev"),
                          "--no-progress", "--overlays", "0"]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())["depth_grouping"]
    for key in ("n_split", "n_merged", "n_grown_px", "n_seeded"):
        assert r["variants"]["all"][key] == m[key], key
    assert evaluate_main(["--data", str(twin_frames), "--format", "twin", "--out", str(tmp_path / "ev2"),
                          "--no-progress", "--overlays", "0", "--depth-grouping-steps", "split_merge"]) == 0
    m2 = json.loads((tmp_path / "ev2" / "metrics.json").read_text())["depth_grouping"]
    assert m2["n_grown_px"] == 0 and m2["n_seeded"] == 0 and m2["config"]["seed_min_probability"] is None
