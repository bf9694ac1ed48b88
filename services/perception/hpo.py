"""Hyper-parameter search with Optuna over the training settings, as in the thesis (section 6.1.1).

Objective (maximised): the mean over apple, branch, metal_wire and background of the validation
mask AP50-95 (the thesis minimised 1 - that). Search space: optimizer (sgd | adamw), learning
rate, the CE class weight of wires, and the thesis's augmentation settings (hsv_h/s/v, degrees,
translate, scale, shear, perspective, flipud, fliplr, mosaic, mixup, copy_paste). Ranges are the
thesis's where they are sane for a from-scratch model (rotation +-45 deg instead of +-180).
Storage: ``sqlite:///OUT/optuna.db`` by default, or any Optuna/SQLAlchemy URL
(``postgresql://...``) so trials on several machines share one study.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

from pomona.services.perception.augment import AugmentConfig
from pomona.services.perception.datasets import LabeledSample
from pomona.services.perception.train import TrainConfig, train


def suggest_config(trial, base: TrainConfig) -> TrainConfig:
    opt = trial.suggest_categorical("optimizer", ["sgd", "adamw"])
    lr = trial.suggest_float("lr", 1e-2, 2e-1, log=True) if opt == "sgd" else trial.suggest_float("lr", 5e-4, 1e-2, log=True)
    wire_w = trial.suggest_float("wire_weight", 1.0, 12.0, log=True)
    aug = AugmentConfig(
        hsv_h=trial.suggest_float("hsv_h", 0.0, 0.1),
        hsv_s=trial.suggest_float("hsv_s", 0.0, 0.9),
        hsv_v=trial.suggest_float("hsv_v", 0.0, 0.9),
        degrees=trial.suggest_float("degrees", 0.0, 45.0),
        translate=trial.suggest_float("translate", 0.0, 0.5),
        scale=trial.suggest_float("scale", 0.0, 0.6),
        shear=trial.suggest_float("shear", 0.0, 10.0),
        perspective=trial.suggest_float("perspective", 0.0, 0.001),
        flipud=trial.suggest_float("flipud", 0.0, 0.5),
        fliplr=trial.suggest_float("fliplr", 0.0, 1.0),
        mosaic=trial.suggest_float("mosaic", 0.0, 1.0),
        mixup=trial.suggest_float("mixup", 0.0, 0.5),
        copy_paste=trial.suggest_float("copy_paste", 0.0, 1.0),
    )
    weights = list(base.class_weights)
    weights[3] = wire_w
    return dataclasses.replace(base, optimizer=opt, lr=lr, class_weights=tuple(weights), augment=aug,
                               seed=base.seed + trial.number)


def run_study(train_samples: Sequence[LabeledSample], val_samples: Sequence[LabeledSample],
              out_dir: str | os.PathLike[str], base: TrainConfig, n_trials: int, storage: str | None = None,
              study_name: str = "pomona-seg", progress: bool = True) -> dict:
    """Run ``n_trials`` trainings; each trial's checkpoints go to OUT/trial_NNNN. Returns the best trial."""
    import optuna

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    storage = storage or f"sqlite:///{(out / 'optuna.db').resolve()}"
    study = optuna.create_study(study_name=study_name, storage=storage, direction="maximize", load_if_exists=True,
                                sampler=optuna.samplers.TPESampler(seed=base.seed))

    def objective(trial) -> float:
        cfg = suggest_config(trial, base)

        def report(epoch: int, val: dict) -> None:
            trial.report(val["mean_mask_ap50_95"] or 0.0, epoch)
            if trial.should_prune():
                raise optuna.TrialPruned()

        result = train(train_samples, val_samples, out / f"trial_{trial.number:04d}", cfg, progress=progress,
                       on_epoch=report)
        trial.set_user_attr("best", result["best"])
        return float(result["best"].get("mean_mask_ap50_95") or 0.0)

    study.optimize(objective, n_trials=n_trials)
    best = {"number": study.best_trial.number, "value": study.best_value, "params": study.best_params,
            "storage": storage, "study": study_name}
    (out / "best_trial.json").write_text(json.dumps(best, indent=1))
    return best
