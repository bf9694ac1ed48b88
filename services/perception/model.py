"""The segmentation network: a compact fully convolutional encoder-decoder (native design).

``PomonaSegNet`` maps an RGB image (N, 3, H, W), H and W multiples of 16, to

* ``semantic``: logits over the 5 :class:`~pomona.common.messages.PixelClass` values at FULL
  resolution: trellis wires are 1-3 px wide. The head sees the raw pixels losslessly
  (space-to-depth of the input, 2x2 pixels -> 12 channels at 1/2 resolution) beside the decoder
  features, and predicts 2x2 sub-pixel logits that a pixel shuffle puts back at full resolution
  (ESPCN style), so every input pixel gets its own logits while all convolutions run at <= 1/2
  resolution (full-resolution convolutions cost most of the CPU time);
* ``heatmap``: apple-centre heatmap logits, (N, 1, H/4, W/4) (Panoptic-DeepLab style);
* ``offset``: per-pixel offset to the apple centre, (N, 2, H/4, W/4), as (dy, dx) in full-resolution
  pixels divided by :data:`OFFSET_SCALE_PX`.

Encoder: a 3x3 stem on the space-to-depth input and stages of depthwise-separable residual blocks (1/2 .. 1/16), the
last stage with dilation for context. Decoder: upsample + add skip at 1/8, 1/4 (where the
instance heads branch off), 1/2 and 1/1. No pretrained weights exist for it; it is trained from
scratch on twin data by :mod:`pomona.services.perception.train`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as nnf
from torch import nn

N_CLASSES = 5
OFFSET_SCALE_PX = 32.0
"""Offsets are predicted in full-resolution pixels divided by this, so typical targets are ~1."""
STRIDE_MULTIPLE = 16
"""Input height and width must be multiples of this."""


@dataclass(frozen=True)
class ModelConfig:
    """Channel widths of the network; stored in every checkpoint."""

    full: int = 8  # head width per sub-pixel (the head has 4x this at 1/2 resolution)
    c2: int = 16  # 1/2
    c4: int = 32  # 1/4
    c8: int = 64  # 1/8
    c16: int = 128  # 1/16
    blocks4: int = 1
    blocks8: int = 2
    blocks16: int = 4
    inst_blocks: int = 0  # residual blocks at 1/4 resolution feeding only the centre and offset heads
    ctx_blocks: int = 0  # more residual blocks at 1/16 after stage16 (context for every head), dilated 2, 4, 8
    n_classes: int = N_CLASSES

    def to_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, int]) -> ModelConfig:
        known = {k: int(v) for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2)
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DSBlock(nn.Module):
    """Residual depthwise-separable block: dw3x3 -> BN -> ReLU -> pw1x1 -> BN, + input, ReLU."""

    def __init__(self, c: int, dilation: int = 1) -> None:
        super().__init__()
        self.dw = nn.Conv2d(c, c, 3, 1, dilation, dilation=dilation, groups=c, bias=False)
        self.bn1 = nn.BatchNorm2d(c)
        self.pw = nn.Conv2d(c, c, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = nnf.relu(self.bn1(self.dw(x)), inplace=True)
        y = self.bn2(self.pw(y))
        return nnf.relu(x + y, inplace=True)


class Down(nn.Module):
    """Stride-2 depthwise-separable downsampling to ``cout`` channels."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.dw = _conv_bn(cin, cin, 3, 2, groups=cin)
        self.pw = _conv_bn(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pw(self.dw(x))


class Fuse(nn.Module):
    """Upsample the coarse map x2, project to the skip's width, add, then a depthwise-separable conv."""

    def __init__(self, c_coarse: int, c_skip: int) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Conv2d(c_coarse, c_skip, 1, bias=False), nn.BatchNorm2d(c_skip))
        self.dw = _conv_bn(c_skip, c_skip, 3, groups=c_skip)
        self.pw = _conv_bn(c_skip, c_skip, 1)

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = nnf.interpolate(self.proj(coarse), scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.pw(self.dw(nnf.relu(up + skip, inplace=True)))


def _identity_blocks(c: int, n: int) -> list[DSBlock]:
    """``n`` residual blocks dilated 2, 4, 8, ... whose last BN starts at zero, so each is the identity
    on its (non-negative, post-ReLU) input until it trains."""
    blocks = [DSBlock(c, dilation=2 ** (i + 1)) for i in range(n)]
    for block in blocks:
        nn.init.zeros_(block.bn2.weight)
    return blocks


class PomonaSegNet(nn.Module):
    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        c = config or ModelConfig()
        self.config = c
        self.s2d = nn.PixelUnshuffle(2)  # (3, H, W) -> (12, H/2, W/2), lossless
        self.stem = _conv_bn(12, c.c2, 3)  # 1/2
        self.down4 = Down(c.c2, c.c4)
        self.stage4 = nn.Sequential(*[DSBlock(c.c4) for _ in range(c.blocks4)])
        self.down8 = Down(c.c4, c.c8)
        self.stage8 = nn.Sequential(*[DSBlock(c.c8) for _ in range(c.blocks8)])
        self.down16 = Down(c.c8, c.c16)
        self.stage16 = nn.Sequential(*[DSBlock(c.c16, dilation=1 + i) for i in range(c.blocks16)])
        # context blocks start as the identity too (see inst_blocks below): a wider view at 1/16, where a
        # block costs little, added to trained weights without changing what they compute
        self.ctx_blocks = nn.Sequential(*_identity_blocks(c.c16, c.ctx_blocks))
        self.fuse8 = Fuse(c.c16, c.c8)
        self.fuse4 = Fuse(c.c8, c.c4)
        self.fuse2 = Fuse(c.c4, c.c2)
        self.head_in = _conv_bn(c.c2 + 12, c.full * 4, 1)
        self.head_dw = _conv_bn(c.full * 4, c.full * 4, 3, groups=c.full * 4)
        self.head_out = nn.Conv2d(c.full * 4, c.n_classes * 4, 1)
        self.d2s = nn.PixelShuffle(2)
        # the instance heads' own blocks, dilated 2, 4, 8, ...: an offset must point up to an apple's
        # radius (100+ px when close) to its centre; their last BN starts at zero, so each block starts
        # as the identity and weights trained without them load unchanged (train.load_init_weights)
        self.inst_blocks = nn.Sequential(*_identity_blocks(c.c4, c.inst_blocks))
        self.inst = _conv_bn(c.c4, c.c4, 3, groups=c.c4)
        self.heat_head = nn.Conv2d(c.c4, 1, 1)
        self.offset_head = nn.Conv2d(c.c4, 2, 1)
        assert self.heat_head.bias is not None  # nn.Conv2d(..., bias=True) by default
        nn.init.constant_(self.heat_head.bias, -4.0)  # start near "no centre anywhere"

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        raw2 = self.s2d(x)
        f2 = self.stem(raw2)
        f4 = self.stage4(self.down4(f2))
        f8 = self.stage8(self.down8(f4))
        f16 = self.ctx_blocks(self.stage16(self.down16(f8)))
        d8 = self.fuse8(f16, f8)
        d4 = self.fuse4(d8, f4)
        d2 = self.fuse2(d4, f2)
        h = self.head_dw(self.head_in(torch.cat([d2, raw2], dim=1)))
        inst = self.inst(self.inst_blocks(d4))
        return {
            "semantic": self.d2s(self.head_out(h)),
            "heatmap": self.heat_head(inst),
            "offset": self.offset_head(inst),
        }


def fuse_for_inference(model: PomonaSegNet) -> nn.Module:
    """Fold every BatchNorm into its convolution (eval mode, torch.fx); same outputs, faster on CPU."""
    from torch.fx.experimental.optimization import fuse

    return fuse(model.eval())


def normalise_image(rgb_u8: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) or (N, 3, H, W) uint8 -> float (N, 3, H, W) in [-1, 1]."""
    x = rgb_u8
    if x.shape[-1] == 3 and x.shape[1] != 3:
        x = x.permute(0, 3, 1, 2)
    return x.float().div_(127.5).sub_(1.0)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def build_model(config: ModelConfig | dict[str, int] | None = None) -> PomonaSegNet:
    if isinstance(config, dict):
        config = ModelConfig.from_dict(config)
    return PomonaSegNet(config)
