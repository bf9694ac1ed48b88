"""Training of the segmentation network: ``pomona train --data DIR --out DIR --epochs N ...``.

* data: a pomona-dataset-v1 folder (``pomona dataset generate|import``); a seeded split keeps
  ``--val-fraction`` of the samples (at least 1) for validation, or ``--val DIR`` gives a folder.
* augmentations: :mod:`augment` (thesis list), on random crops of ``--crop HxW`` at native scale
  (no resizing: wires stay 1-3 px wide);
* losses: class-weighted cross-entropy (+ soft Dice on wires) for the semantic map, CenterNet
  focal loss on the apple-centre heatmap and L1 on centre offsets;
* optimisers: SGD (momentum, nesterov) or AdamW, cosine learning-rate decay with warm-up;
* after each epoch the validation set is evaluated with :class:`metrics.SegmentationEvaluator`;
  ``last.pt`` is always written, ``best.pt`` when the validation metric (mean mask AP50-95,
  the thesis's objective) improves; ``history.json`` and ``training.png`` (loss and metric curves);
  with ``--ema DECAY`` both hold a moving average of the weights instead of the last step's;
* ``--device cuda`` trains (and validates) on a GPU; ``--workers N`` makes the augmented batches in N
  processes, which a GPU needs to be kept busy (the default, 0, makes them in the training process).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as nnf
from pomona.common.messages import PixelClass
from pomona.services.perception.augment import AugmentConfig, Augmenter
from pomona.services.perception.datasets import LabeledSample, open_dataset
from pomona.services.perception.infer import (
    CHECKPOINT_FORMAT,
    GroupingParams,
    postprocess,
    resolve_thresholds,
)
from pomona.services.perception.metrics import SegmentationEvaluator
from pomona.services.perception.model import (
    OFFSET_SCALE_PX,
    ModelConfig,
    PomonaSegNet,
    build_model,
    fuse_for_inference,
)
from torch import nn

HEAT_STRIDE = 4
HEAT_SIGMA_PX = 8.0  # Gaussian of the centre target, full-resolution pixels
DEFAULT_CLASS_WEIGHTS = (1.0, 2.0, 2.0, 6.0, 1.0)  # leaves, apple, branch, metal_wire, background


@dataclass
class TrainConfig:
    epochs: int = 10
    steps_per_epoch: int = 100
    batch: int = 8
    crop_hw: tuple[int, int] = (192, 256)
    optimizer: str = "adamw"
    lr: float = 3e-3
    weight_decay: float = 1e-4
    momentum: float = 0.9
    warmup_steps: int = 50
    class_weights: tuple[float, ...] = DEFAULT_CLASS_WEIGHTS
    dice_weight: float = 0.5
    # > 1: the cross-entropy of an apple's pixels is weighted up the smaller the apple is in the crop, by
    # min(small_apple_boost, sqrt(small_apple_ref_px / area)) (1: every apple pixel alike, the plain
    # class-weighted mean); small and border-cut apples are most of the semantic misses
    small_apple_boost: float = 1.0
    small_apple_ref_px: float = 3000.0
    heat_weight: float = 1.0
    offset_weight: float = 1.0
    # > 0: validate and save an exponential moving average of the weights (this decay per step; BatchNorm
    # statistics copied), which smooths the step-to-step noise of fine-tuning at a small batch
    ema_decay: float = 0.0
    device: str = "cpu"  # 'cpu', 'cuda' or 'cuda:N'
    workers: int = 0  # > 0: batches made (augmented) in this many worker processes
    seed: int = 0
    threads: int = 1  # on a shared 2-core machine, 2 torch threads were 5-8x slower than 1
    val_fraction: float = 0.1
    max_val: int = 16
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    model: ModelConfig = field(default_factory=ModelConfig)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["crop_hw"] = list(self.crop_hw)
        d["class_weights"] = list(self.class_weights)
        return d


# ----------------------------------------------------------------------------- targets and losses


def make_targets(inst: np.ndarray, stride: int = HEAT_STRIDE, sigma_px: float = HEAT_SIGMA_PX
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apple instance map (H, W) -> heatmap (h, w), offsets (2, h, w) /OFFSET_SCALE_PX, offset weight (h, w).

    The centre of an instance is the centroid of its visible pixels; the heatmap is the max of
    Gaussians (sigma ``sigma_px``) at the centres, exactly 1 at each centre's cell.
    """
    H, W = inst.shape
    h, w = H // stride, W // stride
    heat = np.zeros((h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    weight = np.zeros((h, w), np.float32)
    ids = np.unique(inst)
    ids = ids[ids >= 0]
    if ids.size == 0:
        return heat, offset, weight
    cell = inst[stride // 2:: stride, stride // 2:: stride][:h, :w]
    gy = (np.arange(h, dtype=np.float32) + 0.5) * stride - 0.5
    gx = (np.arange(w, dtype=np.float32) + 0.5) * stride - 0.5
    for i in ids:
        ys, xs = np.nonzero(inst == i)
        if ys.size < 4:
            continue
        cy, cx = float(ys.mean()), float(xs.mean())
        g = np.exp(-((gy[:, None] - cy) ** 2 + (gx[None, :] - cx) ** 2) / (2 * sigma_px ** 2))
        iy = min(h - 1, max(0, int(cy // stride)))
        ix = min(w - 1, max(0, int(cx // stride)))
        g[iy, ix] = 1.0
        np.maximum(heat, g.astype(np.float32), out=heat)
        sel = cell == i
        offset[0][sel] = (cy - gy[:, None].repeat(w, 1)[sel]) / OFFSET_SCALE_PX
        offset[1][sel] = (cx - gx[None, :].repeat(h, 0)[sel]) / OFFSET_SCALE_PX
        weight[sel] = 1.0
    return heat, offset, weight


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of centres."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target >= 1.0
    pos_loss = -(torch.log(p) * (1 - p) ** alpha)[pos].sum()
    neg_loss = -(torch.log(1 - p) * p ** alpha * (1 - target) ** beta)[~pos].sum()
    return (pos_loss + neg_loss) / pos.sum().clamp(min=1)


def soft_dice(logits: torch.Tensor, labels: torch.Tensor, cls: int) -> torch.Tensor:
    p = torch.softmax(logits, dim=1)[:, cls]
    t = (labels == cls).float()
    inter = (p * t).sum()
    return 1 - (2 * inter + 1) / (p.sum() + t.sum() + 1)


def small_apple_boost(inst: np.ndarray, boost: float, ref_px: float) -> np.ndarray:
    """(H, W) float32 factor on each pixel's cross-entropy: ``min(boost, sqrt(ref_px / area))`` on the pixels
    of an apple instance of ``area`` pixels (never below 1), 1 elsewhere."""
    out = np.ones(inst.size, np.float32)
    flat = inst.ravel()
    sel = flat >= 0
    if boost > 1.0 and sel.any():
        _, inverse, counts = np.unique(flat[sel], return_inverse=True, return_counts=True)
        out[sel] = np.clip(np.sqrt(ref_px / counts), 1.0, boost)[inverse]
    return out.reshape(inst.shape)


def weighted_cross_entropy(logits: torch.Tensor, labels: torch.Tensor, class_weights: torch.Tensor,
                           pixel_factor: torch.Tensor | None) -> torch.Tensor:
    """Class-weighted cross-entropy, the mean over pixels weighted by ``class_weights[label]`` times
    ``pixel_factor`` (None: 1, torch's own weighted mean)."""
    if pixel_factor is None:
        return nnf.cross_entropy(logits, labels, weight=class_weights)
    w = class_weights[labels] * pixel_factor
    return (nnf.cross_entropy(logits, labels, reduction="none") * w).sum() / w.sum()


def compute_losses(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], cfg: TrainConfig) -> dict[str, torch.Tensor]:
    weights = torch.tensor(cfg.class_weights, dtype=torch.float32, device=out["semantic"].device)
    ce = weighted_cross_entropy(out["semantic"], batch["class"], weights, batch.get("pixel_factor"))
    dice = soft_dice(out["semantic"], batch["class"], int(PixelClass.METAL_WIRE))
    heat = focal_heatmap_loss(out["heatmap"][:, 0], batch["heat"])
    w = batch["offset_weight"]
    l1 = (nnf.l1_loss(out["offset"], batch["offset"], reduction="none").sum(1) * w).sum() / w.sum().clamp(min=1)
    total = ce + cfg.dice_weight * dice + cfg.heat_weight * heat + cfg.offset_weight * l1
    return {"loss": total, "ce": ce, "dice": dice, "heat": heat, "offset": l1}


# ----------------------------------------------------------------------------- data


def _triple(s: LabeledSample) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return s.rgb, s.class_map, s.instance_map


class BatchSampler:
    """Endless stream of augmented, target-bearing training batches (single process)."""

    def __init__(self, samples: Sequence[LabeledSample], cfg: TrainConfig) -> None:
        if not samples:
            raise ValueError("training set is empty")
        self.samples = samples
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.aug = Augmenter(cfg.augment, cfg.crop_hw, seed=cfg.seed + 1)

    def _other(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _triple(self.samples[int(self.rng.integers(len(self.samples)))])

    def next(self) -> dict[str, torch.Tensor]:
        imgs, clss, heats, offs, ws, factors = [], [], [], [], [], []
        boost = self.cfg.small_apple_boost > 1.0
        for _ in range(self.cfg.batch):
            s = self.samples[int(self.rng.integers(len(self.samples)))]
            rgb, cls, inst = self.aug(_triple(s), self._other)
            heat, off, w = make_targets(inst)
            imgs.append(rgb)
            clss.append(cls)
            heats.append(heat)
            offs.append(off)
            ws.append(w)
            if boost:
                factors.append(small_apple_boost(inst, self.cfg.small_apple_boost, self.cfg.small_apple_ref_px))
        x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
        batch = {
            "image": x.contiguous(memory_format=torch.channels_last),
            "class": torch.from_numpy(np.stack(clss)).long(),
            "heat": torch.from_numpy(np.stack(heats)),
            "offset": torch.from_numpy(np.stack(offs)),
            "offset_weight": torch.from_numpy(np.stack(ws)),
        }
        if boost:
            batch["pixel_factor"] = torch.from_numpy(np.stack(factors))
        return batch


class _WorkerBatches(torch.utils.data.IterableDataset):
    """``BatchSampler`` batches made in DataLoader workers: worker ``k`` draws with seed ``seed + 1000 (k + 1)``,
    so the workers' streams differ and a run is repeatable for a given number of workers."""

    def __init__(self, samples: Sequence[LabeledSample], cfg: TrainConfig) -> None:
        self.samples, self.cfg = samples, cfg

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        k = 0 if info is None else info.id
        torch.set_num_threads(1)
        sampler = BatchSampler(self.samples, replace(self.cfg, seed=self.cfg.seed + 1000 * (k + 1)))
        while True:
            yield sampler.next()


def batch_stream(samples: Sequence[LabeledSample], cfg: TrainConfig) -> Iterator[dict[str, torch.Tensor]]:
    """Endless training batches: made here (``workers`` 0) or in ``cfg.workers`` processes."""
    if cfg.workers <= 0:
        sampler = BatchSampler(samples, cfg)
        while True:
            yield sampler.next()
    loader = torch.utils.data.DataLoader(_WorkerBatches(samples, cfg), batch_size=None, num_workers=cfg.workers,
                                         pin_memory=cfg.device.startswith("cuda"), persistent_workers=True,
                                         prefetch_factor=4)
    yield from loader


def resolve_device(device: str) -> torch.device:
    """``device`` checked: 'cpu', 'cuda' or 'cuda:N', the latter only where torch sees CUDA."""
    if device != "cpu" and device != "cuda" and not (device.startswith("cuda:") and device[5:].isdigit()):
        raise ValueError(f"device: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but torch sees no CUDA device (torch {torch.__version__})")
    return torch.device(device)


def load_samples(path: str | os.PathLike[str], fmt: str | None = None, limit: int | None = None) -> list[LabeledSample]:
    ds = open_dataset(path, fmt, with_depth=False)  # the model sees colour only
    n = len(ds) if limit is None else min(limit, len(ds))
    return [ds[i] for i in range(n)]


def split_samples(samples: list[LabeledSample], val_fraction: float, seed: int, max_val: int
                  ) -> tuple[list[LabeledSample], list[LabeledSample]]:
    if len(samples) < 2:
        return samples, samples
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(samples))
    n_val = min(max_val, max(1, round(val_fraction * len(samples))))
    return [samples[i] for i in order[n_val:]], [samples[i] for i in order[:n_val]]


# ----------------------------------------------------------------------------- evaluation and checkpoints


def evaluate_model(model: PomonaSegNet, samples: Sequence[LabeledSample], thresholds: np.ndarray | None = None,
                   grouping: GroupingParams | None = None) -> dict:
    """Run the model on full images and return the metrics dict (see metrics.py)."""
    from pomona.services.perception.infer import pad_to_multiple

    thr = resolve_thresholds(None) if thresholds is None else thresholds
    grouping = grouping or GroupingParams()
    ev = SegmentationEvaluator()
    model.eval()
    device = next(model.parameters()).device
    fused = fuse_for_inference(model).to(memory_format=torch.channels_last)
    with torch.inference_mode():
        for s in samples:
            padded = pad_to_multiple(s.rgb)
            x = torch.from_numpy(padded).to(device).permute(2, 0, 1)[None].float().div_(127.5).sub_(1.0)
            out = fused(x.contiguous(memory_format=torch.channels_last))
            out = {k: v.float().cpu() for k, v in out.items()}  # the grouping runs on the CPU
            res = postprocess(out, thr, grouping, s.rgb.shape[:2])
            ev.add(res.class_map, res.confidence, res.instance_map, {i.id: i.score for i in res.instances},
                   s.class_map, s.instance_map)
    return ev.result()


def save_checkpoint(path: Path, model: PomonaSegNet, cfg: TrainConfig, extra: dict) -> None:
    write_checkpoint(path, model, json.dumps(cfg.to_dict()), extra)


def write_checkpoint(path: Path, model: PomonaSegNet, train_json: str, extra: dict) -> None:
    """A ``CHECKPOINT_FORMAT`` file: the model's configuration and weights (on the CPU), the training
    configuration as JSON text, and ``extra`` as JSON."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    torch.save({
        "format": CHECKPOINT_FORMAT,
        "config": model.config.to_dict(),
        "state_dict": state,
        "train": train_json,
        "info": json.dumps(extra),
    }, path)


def plot_history(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ep = [h["epoch"] for h in history]
    for key in ("loss", "ce", "dice", "heat", "offset"):
        axes[0].plot(ep, [h["train"][key] for h in history], label=key, marker=".")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("epoch")
    axes[0].set_title("training losses (epoch means)")
    axes[0].legend()
    for key, label in (("mean_mask_ap50_95", "mean mask AP50-95"), ("apple_instance_ap50", "apple AP50"),
                       ("wire_iou", "wire IoU"), ("apple_iou", "apple IoU")):
        axes[1].plot(ep, [h["val"].get(key) if h["val"].get(key) is not None else np.nan for h in history],
                     label=label, marker=".")
    axes[1].set_ylim(0, 1)
    axes[1].set_xlabel("epoch")
    axes[1].set_title("validation")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _val_summary(m: dict) -> dict:
    pc = m["per_class"]
    return {
        "mean_mask_ap50_95": m["mean_mask_ap50_95"],
        "apple_instance_ap50": m["apple_instance_ap50"],
        "wire_iou": pc["metal_wire"]["iou"],
        "apple_iou": pc["apple"]["iou"],
        "branch_iou": pc["branch"]["iou"],
    }


def lr_at(step: int, total: int, cfg: TrainConfig, progress: float | None = None) -> float:
    """Linear warm-up, then cosine decay to 2 % over ``progress`` (default step / total) in [0, 1]."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps) if progress is None else progress
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def make_optimizer(model: PomonaSegNet, cfg: TrainConfig) -> torch.optim.Optimizer:
    decay = [p for n, p in model.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum, nesterov=True)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=cfg.lr)
    raise ValueError(f"optimizer: expected 'sgd' or 'adamw', got {cfg.optimizer!r}")


INIT_NEW_PREFIXES = ("inst_blocks.", "ctx_blocks.")
"""Layers that weights from a smaller configuration may lack: they start as built (the identity)."""


class WeightAverage:
    """An exponential moving average of a network's weights: ``avg = decay * avg + (1 - decay) * w``
    after each step for the parameters; buffers (BatchNorm statistics and counters) are copied as they
    are. ``decay`` in [0, 1); the average starts as a copy of the network."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay: expected a number in [0, 1), got {decay!r}")
        self.decay = decay
        self.model = copy.deepcopy(model)
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        for avg, w in zip(self.model.parameters(), model.parameters(), strict=True):
            avg.lerp_(w.detach(), 1.0 - self.decay)
        for avg_b, b in zip(self.model.buffers(), model.buffers(), strict=True):
            avg_b.copy_(b)


def load_init_weights(model: nn.Module, source: nn.Module) -> list[str]:
    """Copy ``source``'s weights into ``model``; returns the keys ``model`` has and ``source`` lacks.

    Only layers under :data:`INIT_NEW_PREFIXES` may be missing (they start as the identity, so the
    network computes what ``source`` did). Any other missing or extra key, or a shape mismatch, raises.
    """
    result = model.load_state_dict(source.state_dict(), strict=False)
    bad_missing = [k for k in result.missing_keys if not k.startswith(INIT_NEW_PREFIXES)]
    if bad_missing or result.unexpected_keys:
        raise ValueError(f"--init weights do not fit this model: missing {bad_missing}, unexpected "
                         f"{list(result.unexpected_keys)} (only {INIT_NEW_PREFIXES} layers may be new)")
    return list(result.missing_keys)


def train(
    train_samples: Sequence[LabeledSample],
    val_samples: Sequence[LabeledSample],
    out_dir: str | os.PathLike[str],
    cfg: TrainConfig,
    progress: bool = True,
    init_weights: str | os.PathLike[str] | None = None,
    on_epoch: Callable[[int, dict], None] | None = None,
    time_limit_s: float | None = None,
) -> dict:
    """Train; returns {'best': metrics summary, 'history': [...], 'best_path': str}."""
    from tqdm import tqdm

    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = build_model(cfg.model)
    if init_weights:
        from pomona.services.perception.infer import load_checkpoint

        load_init_weights(model, load_checkpoint(init_weights)[0])
    model = model.to(device).to(memory_format=torch.channels_last)
    opt = make_optimizer(model, cfg)
    ema = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
    if not train_samples:
        raise ValueError("training set is empty")
    batches = batch_stream(train_samples, cfg)
    total = cfg.epochs * cfg.steps_per_epoch
    history: list[dict] = []
    best_metric = -1.0
    best_summary: dict = {}
    step = 0
    t_start = time.perf_counter()
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        sums: dict[str, float] = {}
        bar = tqdm(range(cfg.steps_per_epoch), desc=f"epoch {epoch}/{cfg.epochs}", disable=not progress,
                   leave=False, file=sys.stderr)
        n_steps = 0
        for _ in bar:
            # with a time limit the schedule follows whichever runs out first: steps or time
            frac = step / total
            if time_limit_s is not None:
                frac = max(frac, (time.perf_counter() - t_start) / time_limit_s)
                if frac >= 1.0:
                    break
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, cfg, frac)
            batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
            losses = compute_losses(model(batch["image"]), batch, cfg)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            if ema is not None:
                ema.update(model)
            step += 1
            n_steps += 1
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            bar.set_postfix(loss=f"{float(losses['loss'].detach()):.3f}")
        if n_steps == 0:  # the time budget ran out at an epoch boundary
            break
        train_means = {k: v / n_steps for k, v in sums.items()}
        kept = ema.model if ema is not None else model  # what is validated and saved
        val = _val_summary(evaluate_model(kept, val_samples))
        entry = {"epoch": epoch, "step": step, "elapsed_s": time.perf_counter() - t_start,
                 "lr": opt.param_groups[0]["lr"], "train": train_means, "val": val}
        history.append(entry)
        info = {"epoch": epoch, "val": val, "n_train": len(train_samples), "n_val": len(val_samples)}
        save_checkpoint(out / "last.pt", kept, cfg, info)
        metric = val["mean_mask_ap50_95"] if val["mean_mask_ap50_95"] is not None else 0.0
        if metric > best_metric:
            best_metric = metric
            best_summary = dict(val, epoch=epoch)
            save_checkpoint(out / "best.pt", kept, cfg, info)
        (out / "history.json").write_text(json.dumps({"config": cfg.to_dict(), "history": history,
                                                      "best": best_summary}, indent=1))
        plot_history(history, out / "training.png")
        if progress:
            print(f"epoch {epoch}: loss {train_means['loss']:.4f}  val mAP50-95 {metric:.3f}  "
                  f"apple AP50 {val['apple_instance_ap50']}  wire IoU {val['wire_iou']}", file=sys.stderr)
        if on_epoch is not None:
            on_epoch(epoch, val)
        if time_limit_s is not None and time.perf_counter() - t_start >= time_limit_s:
            break
    return {"best": best_summary, "history": history, "best_path": str(out / "best.pt")}


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona train", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="training dataset folder (pomona-dataset-v1) or yolo/coco path")
    p.add_argument("--format", choices=("twin", "yolo", "coco"), default=None)
    p.add_argument("--val", default=None, help="separate validation dataset (default: split --data)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, history.json, training.png)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--steps-per-epoch", type=int, default=100)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", default="192x256", help="training crop HxW (multiples of 16)")
    p.add_argument("--optimizer", choices=("sgd", "adamw"), default="adamw")
    p.add_argument("--lr", type=float, default=None, help="default 3e-3 (adamw) or 0.05 (sgd)")
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (training and its validation)")
    p.add_argument("--workers", type=int, default=0,
                   help="processes that make the augmented batches (0: the training process itself)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup-steps", type=int, default=50)
    p.add_argument("--limit", type=int, default=None, help="use at most this many samples")
    p.add_argument("--time-limit-min", type=float, default=None,
                   help="wall-clock budget: the LR schedule follows it and training stops when it is spent")
    p.add_argument("--init", default=None, help="start from these weights")
    p.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="validate and save a moving average of the weights with this decay per step (0: off)")
    p.add_argument("--class-weights", default=None, metavar="W,W,W,W,W",
                   help="cross-entropy weights of leaves, apple, branch, metal_wire, background "
                        f"(default {','.join(f'{w:g}' for w in DEFAULT_CLASS_WEIGHTS)})")
    p.add_argument("--dice-weight", type=float, default=None, help="weight of the wires' soft Dice (default 0.5)")
    p.add_argument("--small-apple-boost", type=float, default=None, metavar="B",
                   help="weigh up the cross-entropy of small apples' pixels, at most B times (default 1: off)")
    p.add_argument("--small-apple-ref-px", type=float, default=None, metavar="A",
                   help="an apple of A pixels or more in the crop gets no boost (default 3000)")
    p.add_argument("--augment", default=None, help="JSON dict overriding AugmentConfig fields")
    p.add_argument("--model", default=None, help="JSON dict overriding ModelConfig fields")
    p.add_argument("--hpo", type=int, default=0, metavar="N", help="run an Optuna search of N trials instead")
    p.add_argument("--storage", default=None, help="Optuna storage URL (default sqlite:///OUT/optuna.db)")
    p.add_argument("--study", default="pomona-seg")
    p.add_argument("--no-progress", action="store_true")
    return p


def parse_crop(s: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in s.lower().split("x"))
    except ValueError as e:
        raise SystemExit(f"--crop: expected HxW like 256x320, got {s!r}") from e
    if h % 16 or w % 16:
        raise SystemExit(f"--crop: H and W must be multiples of 16, got {s!r}")
    return h, w


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    aug = AugmentConfig.from_dict(json.loads(a.augment)) if a.augment else AugmentConfig()
    model = ModelConfig.from_dict(json.loads(a.model)) if a.model else ModelConfig()
    lr = a.lr if a.lr is not None else (0.05 if a.optimizer == "sgd" else 3e-3)
    loss: dict = {}
    if a.class_weights is not None:
        loss["class_weights"] = parse_class_weights(a.class_weights)
    if a.dice_weight is not None:
        loss["dice_weight"] = a.dice_weight
    if a.small_apple_boost is not None:
        if not (math.isfinite(a.small_apple_boost) and a.small_apple_boost >= 1.0):
            raise SystemExit(f"--small-apple-boost: expected a number >= 1 (1: off), got {a.small_apple_boost}")
        loss["small_apple_boost"] = a.small_apple_boost
    if a.small_apple_ref_px is not None:
        if not (math.isfinite(a.small_apple_ref_px) and a.small_apple_ref_px > 0):
            raise SystemExit(f"--small-apple-ref-px: expected a positive number of pixels, got {a.small_apple_ref_px}")
        loss["small_apple_ref_px"] = a.small_apple_ref_px
    return TrainConfig(epochs=a.epochs, steps_per_epoch=a.steps_per_epoch, batch=a.batch, crop_hw=parse_crop(a.crop),
                       optimizer=a.optimizer, lr=lr, weight_decay=a.weight_decay, seed=a.seed, threads=a.threads,
                       warmup_steps=a.warmup_steps, ema_decay=a.ema, device=a.device, workers=a.workers,
                       augment=aug, model=model, **loss)


def parse_class_weights(s: str) -> tuple[float, ...]:
    try:
        w = tuple(float(v) for v in s.split(","))
    except ValueError as e:
        raise SystemExit(f"--class-weights: expected {len(DEFAULT_CLASS_WEIGHTS)} numbers like 1,2,2,6,1, got {s!r}") from e
    if len(w) != len(DEFAULT_CLASS_WEIGHTS) or not all(math.isfinite(v) and v > 0 for v in w):
        raise SystemExit(f"--class-weights: expected {len(DEFAULT_CLASS_WEIGHTS)} positive numbers "
                         f"(leaves, apple, branch, metal_wire, background), got {s!r}")
    return w


def main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    cfg = config_from_args(a)
    try:
        resolve_device(cfg.device)
    except ValueError as exc:
        raise SystemExit(f"--device: {exc}") from exc
    if cfg.workers < 0:
        raise SystemExit(f"--workers: expected 0 or more, got {cfg.workers}")
    torch.set_num_threads(cfg.threads)
    samples = load_samples(a.data, a.format, a.limit)
    if a.val:
        train_s, val_s = samples, load_samples(a.val)
    else:
        train_s, val_s = split_samples(samples, cfg.val_fraction, cfg.seed, cfg.max_val)
    if a.hpo:
        from pomona.services.perception.hpo import run_study

        best = run_study(train_s, val_s, a.out, cfg, n_trials=a.hpo, storage=a.storage, study_name=a.study,
                         progress=not a.no_progress)
        print(json.dumps(best, indent=1))
        return 0
    result = train(train_s, val_s, a.out, cfg, progress=not a.no_progress, init_weights=a.init,
                   time_limit_s=None if a.time_limit_min is None else 60 * a.time_limit_min)
    print(json.dumps({"best": result["best"], "best_path": result["best_path"]}, indent=1))
    return 0
