"""``pomona gallery``: what the wrist camera sees in generated scenes, from the start pose.

For each seed: ``rgb_<seed>.png``, ``depth_<seed>.png`` (the noisy D435i depth, colourised,
black = invalid) and ``labels_<seed>.png`` (the ground-truth classes over the image, apple
instances outlined), plus one ``gallery.png`` with a row per scene for the README.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from pomona.common.messages import PixelClass, SimRenderReply, SimRequest
from pomona.common.seeds import parse_seeds
from tqdm import tqdm

from .generate import generate_scene
from .server import Twin

CLASS_BGR = {
    PixelClass.LEAVES: (60, 170, 40),
    PixelClass.APPLE: (40, 40, 230),
    PixelClass.BRANCH: (40, 90, 150),
    PixelClass.METAL_WIRE: (230, 230, 230),
    PixelClass.BACKGROUND: (160, 110, 60),
}


def depth_png(depth: np.ndarray, max_m: float = 3.0) -> np.ndarray:
    d = depth.astype(np.float32) * 1e-3
    scaled = np.clip(d / max_m * 255.0, 0, 255).astype(np.uint8)
    col = cv2.applyColorMap(255 - scaled, cv2.COLORMAP_TURBO)
    col[depth == 0] = 0
    return col


def labels_png(rgb: np.ndarray, class_id: np.ndarray, instance_id: np.ndarray) -> np.ndarray:
    bgr = rgb[..., ::-1].astype(np.float32)
    lut = np.zeros((256, 3), np.float32)
    for c, col in CLASS_BGR.items():
        lut[int(c)] = col
    over = (0.45 * bgr + 0.55 * lut[class_id]).astype(np.uint8)
    for aid in np.unique(instance_id):
        if aid < 0:
            continue
        mask = (instance_id == aid).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(over, contours, -1, (255, 255, 255), 1)
    return over


def render_seed(seed: int) -> SimRenderReply:
    twin = Twin(generate_scene(seed), reachability=False)
    try:
        return twin.render(SimRequest(action="render", with_labels=True))
    finally:
        twin.close()


def write_gallery(seeds: list[int], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in tqdm(seeds, desc="gallery"):
        r = render_seed(seed)
        rgb = r.frame.color
        panels = [rgb[..., ::-1], depth_png(r.frame.depth), labels_png(rgb, r.class_id, r.instance_id)]
        for name, img in zip(("rgb", "depth", "labels"), panels, strict=True):
            cv2.imwrite(str(out_dir / f"{name}_{seed}.png"), img)
        small = [cv2.resize(p, (p.shape[1] // 2, p.shape[0] // 2), interpolation=cv2.INTER_AREA) for p in panels]
        row = np.hstack(small)
        cv2.putText(row, f"seed {seed}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        rows.append(row)
    path = out_dir / "gallery.png"
    cv2.imwrite(str(path), np.vstack(rows))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona gallery", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs/gallery", help="output folder (default %(default)s)")
    p.add_argument("--seeds", default="1-6", help="seeds, e.g. 1-6 or 4,8,15 (default %(default)s)")
    args = p.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        p.error(str(exc))
    path = write_gallery(seeds, Path(args.out))
    print(f"wrote {len(seeds) * 3} images and {path}")
    return 0
