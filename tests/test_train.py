"""Training: targets, augmentation consistency, a tiny run that learns and writes its outputs, HPO."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from pomona.common.messages import PixelClass
from pomona.services.perception.augment import (
    NO_AUGMENT,
    AugmentConfig,
    Augmenter,
    copy_paste,
    mixup,
    mosaic,
)
from pomona.services.perception.infer import Segmenter
from pomona.services.perception.model import OFFSET_SCALE_PX, ModelConfig, build_model
from pomona.services.perception.toy_scenes import toy_sample
from pomona.services.perception.train import TrainConfig, load_init_weights, make_targets, train

# class colours that survive the image warp: a pixel's colour tells its class
PALETTE = np.array([(0, 200, 0), (250, 0, 0), (120, 60, 0), (255, 255, 255), (0, 0, 250)], np.uint8)


def _coded(seed: int):
    s = toy_sample(seed, 96, 128)
    return PALETTE[s.class_map], s.class_map, s.instance_map


def _class_of_colour(rgb: np.ndarray) -> np.ndarray:
    d = ((rgb[:, :, None, :].astype(int) - PALETTE[None, None].astype(int)) ** 2).sum(-1)
    return d.argmin(-1)


def test_make_targets_peak_at_centroid_and_offsets_point_there():
    inst = np.full((64, 64), -1, np.int32)
    yy, xx = np.mgrid[0:64, 0:64]
    inst[(yy - 20) ** 2 + (xx - 30) ** 2 <= 100] = 0
    heat, off, w = make_targets(inst)
    assert heat.shape == (16, 16) and off.shape == (2, 16, 16)
    iy, ix = np.unravel_index(heat.argmax(), heat.shape)
    assert (iy, ix) == (20 // 4, 30 // 4) and heat.max() == 1.0
    cy, cx = np.nonzero(w)
    vote_y = (cy + 0.5) * 4 - 0.5 + off[0, cy, cx] * OFFSET_SCALE_PX
    vote_x = (cx + 0.5) * 4 - 0.5 + off[1, cy, cx] * OFFSET_SCALE_PX
    np.testing.assert_allclose(vote_y, 20.0, atol=1e-4)
    np.testing.assert_allclose(vote_x, 30.0, atol=1e-4)


@pytest.mark.parametrize("cfg", [
    AugmentConfig(hsv_h=0, hsv_s=0, hsv_v=0, mosaic=0, mixup=0, copy_paste=0, degrees=30, shear=10, perspective=0.001),
    AugmentConfig(hsv_h=0, hsv_s=0, hsv_v=0, mosaic=1.0, mixup=0, copy_paste=1.0, fliplr=0.5, flipud=0.5),
])
def test_geometric_augmentations_keep_labels_aligned(cfg):
    aug = Augmenter(cfg, (80, 112), seed=3)
    others = iter(range(100, 200))
    for k in range(6):
        rgb, cls, inst = aug(_coded(k), lambda: _coded(next(others)))
        assert rgb.shape == (80, 112, 3) and cls.shape == (80, 112) and inst.shape == (80, 112)
        agree = (_class_of_colour(rgb) == cls).mean()
        assert agree > 0.97, agree  # only interpolated edge pixels may disagree
        assert (cls[inst >= 0] == PixelClass.APPLE).all()


def test_mixup_mosaic_copy_paste_labels():
    rng = np.random.default_rng(0)
    a, b = _coded(1), _coded(2)
    rgb, cls, inst = mixup(a, b, rng)
    fg_b = np.isin(b[1], [1, 2, 3]) & np.isin(a[1], [0, 4])
    assert (cls[fg_b] == b[1][fg_b]).all()
    assert (cls[~fg_b] == a[1][~fg_b]).all()
    rgb, cls, inst = mosaic([a, b, a, b], (96, 128), rng)
    assert (_class_of_colour(rgb) == cls).all()
    n_before = a[2].max() + 1
    rgb, cls, inst = copy_paste(a, b, rng)
    assert inst.max() + 1 > n_before
    assert (_class_of_colour(rgb) == cls).mean() > 0.99


def test_tiny_training_run_learns_and_writes_outputs(tmp_path):
    samples = [toy_sample(i, 96, 128) for i in range(6)]
    cfg = TrainConfig(epochs=3, steps_per_epoch=12, batch=4, crop_hw=(96, 128), lr=5e-3, warmup_steps=3,
                      augment=NO_AUGMENT, threads=2, seed=0)
    result = train(samples, samples[:2], tmp_path, cfg, progress=False)
    hist = result["history"]
    assert len(hist) == 3
    assert hist[-1]["train"]["loss"] < 0.8 * hist[0]["train"]["loss"]
    assert hist[-1]["train"]["ce"] < hist[0]["train"]["ce"]
    for name in ("best.pt", "last.pt", "training.png", "history.json"):
        assert (tmp_path / name).is_file()
    assert (tmp_path / "training.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((tmp_path / "history.json").read_text())
    assert saved["best"]["epoch"] in (1, 2, 3)
    seg = Segmenter(tmp_path / "best.pt")  # the checkpoint loads in the inference API
    assert seg.infer(samples[0].rgb).class_map.shape == (96, 128)


def test_new_blocks_start_as_identity_from_smaller_weights():
    """Weights without the instance or context blocks load into a model with them: the same outputs."""
    import torch

    torch.manual_seed(0)
    small = build_model(ModelConfig()).eval()
    for p in small.parameters():  # move every BN off its default so the copy is really tested
        p.data.add_(0.05 * torch.randn_like(p))
    big = build_model(ModelConfig(inst_blocks=2, ctx_blocks=2)).eval()
    new = load_init_weights(big, small)
    assert {k.split(".")[0] for k in new} == {"inst_blocks", "ctx_blocks"}
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        a, b = small(x), big(x)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    # the blocks train: after a step away from zero, the heads' outputs change
    for blk in big.inst_blocks:
        blk.bn2.weight.data.fill_(0.5)
    with torch.no_grad():
        assert not torch.equal(big(x)["offset"], a["offset"])
        assert torch.equal(big(x)["semantic"], a["semantic"])  # the semantic path does not see them
    for blk in big.ctx_blocks:
        blk.bn2.weight.data.fill_(0.5)
    with torch.no_grad():
        assert not torch.equal(big(x)["semantic"], a["semantic"])  # context blocks feed every head


def test_init_weights_that_do_not_fit_are_refused():
    wider = build_model(ModelConfig(c4=48))
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_init_weights(build_model(ModelConfig()), wider)
    with pytest.raises(ValueError, match="unexpected"):
        load_init_weights(build_model(ModelConfig()), build_model(ModelConfig(inst_blocks=1)))


def test_sgd_optimizer_runs(tmp_path):
    samples = [toy_sample(i, 64, 96) for i in range(2)]
    cfg = TrainConfig(epochs=1, steps_per_epoch=2, batch=2, crop_hw=(64, 96), optimizer="sgd", lr=0.05,
                      augment=NO_AUGMENT)
    assert train(samples, samples, tmp_path, cfg, progress=False)["history"][0]["step"] == 2
    with pytest.raises(ValueError, match="optimizer"):
        train(samples, samples, tmp_path, dataclasses.replace(cfg, optimizer="lbfgs"), progress=False)


@pytest.mark.slow
def test_hpo_runs_trials_into_sqlite(tmp_path):
    pytest.importorskip("optuna")
    from pomona.services.perception.hpo import run_study

    samples = [toy_sample(i, 64, 96) for i in range(3)]
    base = TrainConfig(epochs=1, steps_per_epoch=2, batch=2, crop_hw=(64, 96))
    best = run_study(samples, samples[:1], tmp_path, base, n_trials=2, progress=False)
    assert (tmp_path / "optuna.db").is_file() and (tmp_path / "best_trial.json").is_file()
    assert best["params"]["optimizer"] in ("sgd", "adamw") and 0.0 <= best["value"] <= 1.0
    import optuna

    study = optuna.load_study(study_name="pomona-seg", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    assert len(study.trials) == 2


def test_apple_recolouring_changes_only_apples_and_keeps_the_shading():
    import cv2
    from pomona.services.perception.augment import APPLE_HUE_RANGE, recolour_apples

    s = toy_sample(3, 96, 128)
    rgb = s.rgb.copy()
    apples = s.instance_map >= 0
    assert apples.any()
    rgb[apples] = (200, 30, 30)  # red apples
    rng = np.random.default_rng(0)
    assert recolour_apples(rgb, s.instance_map, rng, 0.0) is rgb  # off: untouched, no draws
    assert rng.random() == np.random.default_rng(0).random()
    out = recolour_apples(rgb, s.instance_map, np.random.default_rng(1), 1.0)
    grown = cv2.dilate(apples.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert np.array_equal(out[~grown], rgb[~grown])
    hsv_in, hsv_out = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
    hue = hsv_out[..., 0][apples].astype(int)
    assert hue.min() >= APPLE_HUE_RANGE[0] - 1 and hue.max() <= APPLE_HUE_RANGE[1] + 1
    assert np.abs(hsv_out[..., 2][apples].astype(int) - hsv_in[..., 2][apples]).max() <= 2  # shading kept


def test_weight_average_follows_the_recurrence_and_copies_buffers():
    import torch
    from pomona.services.perception.train import WeightAverage

    torch.manual_seed(1)
    model = build_model(ModelConfig())
    avg = WeightAverage(model, 0.9)
    start = [p.detach().clone() for p in model.parameters()]
    expected = [s.clone() for s in start]
    for _ in range(3):  # three "steps": move the weights, update, and the closed form by hand
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.1 * torch.randn_like(p))
            for b in model.buffers():
                if b.is_floating_point():
                    b.add_(1.0)
        avg.update(model)
        expected = [0.9 * e + 0.1 * p.detach() for e, p in zip(expected, model.parameters(), strict=True)]
    for e, a in zip(expected, avg.model.parameters(), strict=True):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-6)  # float32
    for b, a in zip(model.buffers(), avg.model.buffers(), strict=True):
        assert torch.equal(a, b)
    assert not any(p.requires_grad for p in avg.model.parameters())
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        WeightAverage(model, 1.0)


def test_training_with_ema_saves_the_average(tmp_path):
    import torch
    from pomona.services.perception.infer import load_checkpoint

    samples = [toy_sample(i, 64, 96) for i in range(2)]
    cfg = TrainConfig(epochs=1, steps_per_epoch=3, batch=2, crop_hw=(64, 96), lr=5e-3, warmup_steps=1,
                      augment=NO_AUGMENT, ema_decay=0.5, seed=3)
    train(samples, samples, tmp_path / "ema", cfg, progress=False)
    train(samples, samples, tmp_path / "raw", dataclasses.replace(cfg, ema_decay=0.0), progress=False)
    ema, _ = load_checkpoint(tmp_path / "ema" / "last.pt")
    raw, _ = load_checkpoint(tmp_path / "raw" / "last.pt")
    torch.manual_seed(3)  # train() seeds, then builds: the same start
    init = build_model(ModelConfig())
    # the same run (seeded) with the average saved: each weight moved the same way as the raw one
    k = next(n for n, p in raw.named_parameters() if p.ndim > 1)
    e, r, s = ema.state_dict()[k], raw.state_dict()[k], init.state_dict()[k]
    assert not torch.equal(e, r)
    assert torch.all((e - s) * (r - s) >= -1e-7)  # on the same side of the start as the raw weight


def test_class_weight_and_ema_flags_parse_and_refuse_bad_values():
    from pomona.services.perception.train import build_parser, config_from_args

    a = build_parser().parse_args(["--data", "d", "--out", "o", "--class-weights", "1,2,2,10,1",
                                   "--dice-weight", "1.0", "--ema", "0.998"])
    cfg = config_from_args(a)
    assert cfg.class_weights == (1.0, 2.0, 2.0, 10.0, 1.0) and cfg.dice_weight == 1.0 and cfg.ema_decay == 0.998
    assert config_from_args(build_parser().parse_args(["--data", "d", "--out", "o"])).class_weights == (1.0, 2.0, 2.0, 6.0, 1.0)
    for bad in ("1,2,2,6", "1,2,x,6,1", "1,2,2,-6,1"):
        with pytest.raises(SystemExit, match="class-weights"):
            config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--class-weights", bad]))


def test_batches_from_worker_processes_train_and_devices_are_checked(tmp_path):
    import torch
    from pomona.services.perception.train import batch_stream, resolve_device

    samples = [toy_sample(i, 64, 96) for i in range(3)]
    cfg = TrainConfig(epochs=1, steps_per_epoch=2, batch=2, crop_hw=(64, 96), lr=5e-3, warmup_steps=1,
                      augment=NO_AUGMENT, workers=2, seed=5)
    stream = batch_stream(samples, cfg)
    a, b = next(stream), next(stream)
    assert a["image"].shape == (2, 3, 64, 96) and a["class"].dtype == torch.int64
    assert not torch.equal(a["image"], b["image"])  # two workers, two streams (or two draws of one)
    del stream
    assert train(samples, samples[:1], tmp_path, cfg, progress=False)["history"][0]["step"] == 2
    assert resolve_device("cpu") == torch.device("cpu")
    for bad in ("gpu", "cuda:x", "tpu:0"):
        with pytest.raises(ValueError, match="expected 'cpu', 'cuda' or 'cuda:N'"):
            resolve_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")
        with pytest.raises(ValueError, match="no CUDA device"):
            train(samples, samples[:1], tmp_path, dataclasses.replace(cfg, device="cuda", workers=0), progress=False)


def test_small_apple_boost_grows_as_the_apple_shrinks_and_is_capped():
    from pomona.services.perception.train import small_apple_boost

    inst = np.full((60, 80), -1, np.int32)
    inst[0:50, 0:60] = 0  # 3000 px: no boost at ref 3000
    inst[0:10, 70:80] = 1  # 100 px: sqrt(30) = 5.48, capped at 4
    inst[50:60, 0:75] = 2  # 750 px: sqrt(4) = 2
    f = small_apple_boost(inst, 4.0, 3000.0)
    assert f.dtype == np.float32 and f.shape == inst.shape
    assert np.all(f[inst == 0] == 1.0) and np.all(f[inst == 1] == 4.0)
    np.testing.assert_allclose(f[inst == 2], 2.0, rtol=1e-6)
    assert np.all(f[inst < 0] == 1.0)
    assert np.all(small_apple_boost(inst, 1.0, 3000.0) == 1.0)  # off


def test_weighted_cross_entropy_is_torchs_with_a_unit_factor_and_the_weighted_mean_otherwise():
    import torch
    from pomona.services.perception.train import weighted_cross_entropy

    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 5, 7, 9, generator=g, dtype=torch.float64)
    labels = torch.randint(0, 5, (2, 7, 9), generator=g)
    cw = torch.tensor([1.0, 2.0, 2.0, 6.0, 1.0], dtype=torch.float64)
    ref = torch.nn.functional.cross_entropy(logits, labels, weight=cw)
    ones = torch.ones(2, 7, 9, dtype=torch.float64)
    torch.testing.assert_close(weighted_cross_entropy(logits, labels, cw, ones), ref, rtol=1e-12, atol=0)
    assert weighted_cross_entropy(logits, labels, cw, None) == ref
    factor = 1.0 + torch.rand(2, 7, 9, generator=g, dtype=torch.float64)
    logp = torch.log_softmax(logits, dim=1)
    num = den = 0.0
    for b in range(2):  # the weighted mean written out pixel by pixel
        for y in range(7):
            for x in range(9):
                c = int(labels[b, y, x])
                w = float(cw[c] * factor[b, y, x])
                num += -float(logp[b, c, y, x]) * w
                den += w
    assert abs(float(weighted_cross_entropy(logits, labels, cw, factor)) - num / den) < 1e-12


def test_small_apple_boost_flags_train_and_refuse_bad_values(tmp_path):
    from pomona.services.perception.train import build_parser, config_from_args

    cfg = config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", "--small-apple-boost", "3",
                                                      "--small-apple-ref-px", "2000"]))
    assert cfg.small_apple_boost == 3.0 and cfg.small_apple_ref_px == 2000.0
    assert config_from_args(build_parser().parse_args(["--data", "d", "--out", "o"])).small_apple_boost == 1.0
    for flag, bad in (("--small-apple-boost", "0.5"), ("--small-apple-boost", "nan"), ("--small-apple-ref-px", "0")):
        with pytest.raises(SystemExit, match=flag.lstrip("-")):
            config_from_args(build_parser().parse_args(["--data", "d", "--out", "o", flag, bad]))
    samples = [toy_sample(i, 96, 128) for i in range(4)]
    cfg = TrainConfig(epochs=1, steps_per_epoch=3, batch=2, crop_hw=(96, 128), warmup_steps=1, augment=NO_AUGMENT,
                      seed=0, small_apple_boost=4.0)
    result = train(samples, samples[:1], tmp_path, cfg, progress=False)  # the boosted loss trains
    assert np.isfinite(result["history"][-1]["train"]["ce"])
