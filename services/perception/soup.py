"""Weight-space interpolation of two checkpoints: ``pomona soup --a A.pt --b B.pt --weight W --out OUT.pt``.

A "model soup" of two networks fine-tuned from one another lies in one basin of the loss, so the
straight line between their weights is a family of working networks: ``(1 - W) * a + W * b`` for every
float tensor, BatchNorm running statistics included (integer tensors, the BatchNorm batch counters, are
taken from ``b``). The ``b`` checkpoint fixes the architecture. ``a`` may come from a smaller
configuration that lacks only the layers that start as the identity (``train.INIT_NEW_PREFIXES``): it is
loaded into ``b``'s architecture first (``train.load_init_weights``), so the missing layers count as
their identity initialisation.

The output is an ordinary checkpoint; its ``info`` names both inputs (path and sha256) and the weight.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from pomona.services.perception.infer import load_checkpoint, sha256_file
from pomona.services.perception.model import PomonaSegNet, build_model
from pomona.services.perception.train import load_init_weights, write_checkpoint


class SoupError(ValueError):
    """The two checkpoints cannot be interpolated (names the mismatch)."""


def interpolate_state_dicts(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], weight_b: float
                            ) -> dict[str, torch.Tensor]:
    """``(1 - weight_b) * a + weight_b * b`` for float tensors; non-float tensors from ``b``.

    Raises :class:`SoupError` when the keys, shapes or dtypes differ, or ``weight_b`` is outside [0, 1].
    """
    if not 0.0 <= weight_b <= 1.0:
        raise SoupError(f"weight_b: expected a number in [0, 1], got {weight_b!r}")
    if set(a) != set(b):
        raise SoupError(f"the checkpoints have different layers: only in a {sorted(set(a) - set(b))[:5]}, "
                        f"only in b {sorted(set(b) - set(a))[:5]}")
    out: dict[str, torch.Tensor] = {}
    for k, tb in b.items():
        ta = a[k]
        if ta.shape != tb.shape or ta.dtype != tb.dtype:
            raise SoupError(f"{k}: a has {tuple(ta.shape)} {ta.dtype}, b has {tuple(tb.shape)} {tb.dtype}; "
                            "expected the same shape and dtype")
        if tb.is_floating_point():
            out[k] = torch.lerp(ta, tb, weight_b) if 0.0 < weight_b < 1.0 else (tb if weight_b else ta).clone()
        else:
            out[k] = tb.clone()
    return out


def soup_model(model_a: PomonaSegNet, model_b: PomonaSegNet, weight_b: float) -> PomonaSegNet:
    """A new network of ``model_b``'s configuration with the interpolated weights."""
    a_in_b = build_model(model_b.config.to_dict())
    try:
        load_init_weights(a_in_b, model_a)
    except (ValueError, RuntimeError) as exc:  # missing/extra layers, or a shape mismatch
        raise SoupError(f"checkpoint a does not fit b's architecture: {exc}") from exc
    out = build_model(model_b.config.to_dict())
    out.load_state_dict(interpolate_state_dicts(a_in_b.state_dict(), model_b.state_dict(), weight_b))
    out.eval()
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona soup", description=__doc__.split("\n\n")[0])
    p.add_argument("--a", required=True, type=Path, help="first checkpoint (weight 1 - W)")
    p.add_argument("--b", required=True, type=Path, help="second checkpoint (weight W); its architecture is kept")
    p.add_argument("--weight", required=True, type=float, help="W, the weight of --b, in [0, 1]")
    p.add_argument("--out", required=True, type=Path, help="output checkpoint (.pt)")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    model_a, _ = load_checkpoint(args.a)
    model_b, ckpt_b = load_checkpoint(args.b)
    try:
        model = soup_model(model_a, model_b, args.weight)
    except SoupError as exc:
        print(f"pomona soup: {exc}", file=sys.stderr)
        return 2
    info = {"soup": {"a": str(args.a), "a_sha256": sha256_file(args.a), "b": str(args.b),
                     "b_sha256": sha256_file(args.b), "weight_b": args.weight}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_checkpoint(args.out, model, ckpt_b.get("train", "{}"), info)
    print(f"wrote {args.out} = {1 - args.weight:g} x {args.a} + {args.weight:g} x {args.b}")
    return 0
