"""``pomona dataset generate|import``: build labeled datasets in the pomona-dataset-v1 format.

    pomona dataset generate --seeds 10000-10299 --out data/twin-train [--views 2] [--no-randomise] [--no-depth]
    pomona dataset import --src ../shared/data/thesis-samples --format yolo --out data/thesis [--max-width 640]
    pomona dataset import --src annotations.json --format coco --out data/salt
"""

from __future__ import annotations

import argparse
import sys

from pomona.common import seeds as seeds_mod
from pomona.services.perception.datasets import DatasetError, import_dataset


def parse_seeds(text: str) -> list[int]:
    """``--seeds`` for this command line: the shared parser, exiting with its reason."""
    try:
        return seeds_mod.parse_seeds(text)
    except seeds_mod.SeedListError as exc:
        raise SystemExit(f"--seeds: {exc}") from None


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="pomona dataset", description="generate or import labeled datasets")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="render labeled frames from the digital twin")
    g.add_argument("--seeds", required=True, help="scene seeds, e.g. 10000-10299 (training) or 1000-1019 (held out)")
    g.add_argument("--out", required=True)
    g.add_argument("--views", type=int, default=1, help="camera views per scene (the first is the start pose)")
    g.add_argument("--no-randomise", action="store_true", help="no domain randomisation")
    g.add_argument("--no-depth", action="store_true",
                   help="leave out the depth images (training uses colour only; evaluation uses depth to split and "
                        "merge apple instances)")
    g.add_argument("--no-progress", action="store_true")
    im = sub.add_parser("import", help="convert a YOLO-seg or COCO dataset")
    im.add_argument("--src", required=True, help="YOLO folder / data.yaml, or COCO .json")
    im.add_argument("--format", choices=("yolo", "coco"), default=None)
    im.add_argument("--out", required=True)
    im.add_argument("--max-width", type=int, default=None, help="downscale wider images to this width")
    im.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.cmd == "generate":
            from pomona.services.perception.twin_data import generate_dataset

            n = generate_dataset(parse_seeds(a.seeds), a.out, views_per_scene=a.views,
                                 randomise=not a.no_randomise, progress=not a.no_progress, depth=not a.no_depth)
        else:
            n = import_dataset(a.src, a.out, fmt=a.format, max_width=a.max_width, progress=not a.no_progress)
    except DatasetError as e:
        print(f"pomona dataset: {e}", file=sys.stderr)
        return 2
    print(f"wrote {n} samples to {a.out}")
    return 0
