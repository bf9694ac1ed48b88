"""Tiny procedural 2-D label scenes (discs, lines): a :class:`~twin_data.FrameSource` for tests and
smoke runs of the training and evaluation code. NOT a substitute for the twin: the shipped weights
are trained on twin renders only.
"""

from __future__ import annotations

import cv2
import numpy as np
from pomona.common.messages import PixelClass
from pomona.services.perception.datasets import LabeledSample


def toy_sample(seed: int, height: int = 240, width: int = 320, touching_pair: bool = True) -> LabeledSample:
    rng = np.random.default_rng(seed)
    h, w = height, width
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[:] = (40, 110, 40)
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-20, 20, (h, w, 3)), 0, 255).astype(np.uint8)
    cls = np.zeros((h, w), np.uint8)
    inst = np.full((h, w), -1, np.int32)
    sky = h // 6
    cls[:sky] = int(PixelClass.BACKGROUND)
    rgb[:sky] = (150, 180, 230)
    y = int(rng.integers(h // 4, h - 10))
    for img, val in ((rgb, (90, 60, 30)), (cls, int(PixelClass.BRANCH))):
        cv2.line(img, (0, y), (w - 1, y + 8), val, 7)
    y = int(rng.integers(h // 4, h - 10))
    for img, val in ((rgb, (215, 215, 215)), (cls, int(PixelClass.METAL_WIRE))):
        cv2.line(img, (0, y), (w - 1, y - 15), val, 2)
    r = int(rng.integers(14, 22))
    cy, cx = int(rng.integers(r + sky, h - r)), int(rng.integers(r, w - 3 * r))
    centres = [(cy, cx), (cy, cx + 2 * r)] if touching_pair else [(cy, cx)]
    for _ in range(2):
        centres.append((int(rng.integers(r + sky, h - r)), int(rng.integers(r, w - r))))
    for k, (yy, xx) in enumerate(centres):
        m = np.zeros((h, w), np.uint8)
        cv2.circle(m, (xx, yy), r, 1, -1)
        sel = m.astype(bool)
        shade = 180 + 15 * (k % 3)
        rgb[sel] = (shade, 30, 35)
        cls[sel] = int(PixelClass.APPLE)
        inst[sel] = k
    # renumber (later discs may cover earlier ones)
    ids = np.unique(inst)
    ids = ids[ids >= 0]
    out = np.full_like(inst, -1)
    for k, i in enumerate(ids):
        out[inst == i] = k
    return LabeledSample(f"toy{seed:05d}", rgb, cls, out, {"seed": seed, "toy": True})


def toy_source(seed: int, view: int, rng: np.random.Generator) -> LabeledSample:
    """FrameSource signature: the toy scene of ``seed`` (``view`` varies it)."""
    return toy_sample(seed * 100 + view)
