"""Labeled segmentation datasets: the on-disk format, twin generation, YOLO-seg and COCO import.

On-disk format ("pomona-dataset-v1", what ``pomona dataset generate|import`` writes)::

    DIR/dataset.json                 {"format": "pomona-dataset-v1", "source": ..., "classes": [...],
                                      "samples": [{"name": ..., ...per-sample metadata}]}
    DIR/images/<name>.png            RGB, 8 bit
    DIR/labels/<name>_class.png      uint8 PixelClass per pixel (0 leaves/other .. 4 background)
    DIR/labels/<name>_instance.png   uint16 apple instance per pixel: 0 = none, k = instance k-1
    DIR/depth/<name>.png             optional: uint16 depth aligned to the image, 0 = invalid; the
                                     sample's metadata then holds "depth_scale_m" (metres per unit)
                                     and "intrinsics" {"width", "height", "fx", "fy", "cx", "cy"}

Only apples carry instances; branches, wires and background are "stuff" (see metrics.py for how
their AP is defined). Imports map the source's class names to :class:`PixelClass` by
:data:`CLASS_ALIASES`; pixels no label covers are LEAVES ("leaves/other"), as in the thesis.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from pomona.common.messages import CameraIntrinsics, PixelClass

DATASET_FORMAT = "pomona-dataset-v1"
CLASS_NAMES = [c.name.lower() for c in PixelClass]

CLASS_ALIASES: dict[str, PixelClass] = {
    "apple": PixelClass.APPLE, "apples": PixelClass.APPLE, "fruit": PixelClass.APPLE,
    "branch": PixelClass.BRANCH, "branches": PixelClass.BRANCH, "trunk": PixelClass.BRANCH,
    "trunks": PixelClass.BRANCH, "pole": PixelClass.BRANCH, "wooden_pole": PixelClass.BRANCH,
    "metal_wire": PixelClass.METAL_WIRE, "wire": PixelClass.METAL_WIRE, "wires": PixelClass.METAL_WIRE,
    "metal_wires": PixelClass.METAL_WIRE, "iron_pole": PixelClass.METAL_WIRE,
    "background": PixelClass.BACKGROUND, "sky": PixelClass.BACKGROUND,
    "leaves": PixelClass.LEAVES, "leaf": PixelClass.LEAVES, "other": PixelClass.LEAVES,
}

# Paint order for overlapping polygons: later wins (thin and foreground objects on top).
PAINT_ORDER = (PixelClass.LEAVES, PixelClass.BACKGROUND, PixelClass.BRANCH, PixelClass.METAL_WIRE, PixelClass.APPLE)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class DatasetError(ValueError):
    """A dataset that cannot be read; the message names the file and what was expected."""


@dataclass
class LabeledSample:
    name: str
    rgb: np.ndarray  # uint8 (H, W, 3)
    class_map: np.ndarray  # uint8 (H, W)
    instance_map: np.ndarray  # int32 (H, W), apple instance id, -1 none
    meta: dict[str, Any] = field(default_factory=dict)
    # optional RGB-D: uint16 (H, W) depth aligned to rgb (0 invalid), its scale and the camera's intrinsics
    depth: np.ndarray | None = None
    depth_scale_m: float = 0.001
    intrinsics: CameraIntrinsics | None = None

    def validate(self) -> None:
        h, w = self.class_map.shape[:2]
        if self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise DatasetError(f"sample {self.name}: rgb must be uint8 ({h}, {w}, 3), got {self.rgb.dtype} {self.rgb.shape}")
        if self.instance_map.shape != (h, w):
            raise DatasetError(f"sample {self.name}: instance map shape {self.instance_map.shape} != {(h, w)}")
        if int(self.class_map.max(initial=0)) >= len(PixelClass):
            raise DatasetError(f"sample {self.name}: class ids must be < {len(PixelClass)}")
        if self.depth is not None:
            if self.depth.dtype != np.uint16 or self.depth.shape != (h, w):
                raise DatasetError(f"sample {self.name}: depth must be uint16 ({h}, {w}), got {self.depth.dtype} "
                                   f"{self.depth.shape}")
            intr = self.intrinsics
            if intr is None or (intr.height, intr.width) != (h, w):
                got = "none" if intr is None else f"{intr.width}x{intr.height}"
                raise DatasetError(f"sample {self.name}: depth needs intrinsics of {w}x{h}, got {got}")
            if not self.depth_scale_m > 0:
                raise DatasetError(f"sample {self.name}: depth_scale_m must be > 0, got {self.depth_scale_m}")

    def depth_meta(self) -> dict[str, Any]:
        """What the index stores about the sample's depth (empty without depth)."""
        if self.depth is None or self.intrinsics is None:
            return {}
        i = self.intrinsics
        return {"depth_scale_m": float(self.depth_scale_m),
                "intrinsics": {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}}


def _intrinsics_from_meta(meta: dict[str, Any], where: str) -> CameraIntrinsics:
    d = meta.get("intrinsics")
    keys = ("width", "height", "fx", "fy", "cx", "cy")
    if not isinstance(d, dict) or any(k not in d for k in keys):
        raise DatasetError(f"{where}: a sample with depth needs 'intrinsics' with {list(keys)}, got {d!r}")
    try:
        return CameraIntrinsics(width=int(d["width"]), height=int(d["height"]), fx=float(d["fx"]), fy=float(d["fy"]),
                                cx=float(d["cx"]), cy=float(d["cy"]), model="none", coeffs=[0.0] * 5)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: bad intrinsics {d!r}: {exc}") from exc


def class_from_name(name: str) -> PixelClass:
    key = name.strip().lower().replace(" ", "_").replace("-", "_")
    if key not in CLASS_ALIASES:
        raise DatasetError(f"unknown class name {name!r}; expected one of {sorted(CLASS_ALIASES)}")
    return CLASS_ALIASES[key]


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- native format


def write_sample(out_dir: Path, sample: LabeledSample) -> None:
    sample.validate()
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "labels").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_dir / "images" / f"{sample.name}.png"), cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out_dir / "labels" / f"{sample.name}_class.png"), sample.class_map.astype(np.uint8))
    inst = (sample.instance_map.astype(np.int64) + 1).clip(0, 65535).astype(np.uint16)
    cv2.imwrite(str(out_dir / "labels" / f"{sample.name}_instance.png"), inst)
    if sample.depth is not None:
        (out_dir / "depth").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out_dir / "depth" / f"{sample.name}.png"), sample.depth)


def write_index(out_dir: Path, source: str, samples_meta: list[dict[str, Any]], extra: dict[str, Any] | None = None) -> None:
    index = {"format": DATASET_FORMAT, "source": source, "classes": CLASS_NAMES, "samples": samples_meta}
    index.update(extra or {})
    (out_dir / "dataset.json").write_text(json.dumps(index, indent=1))


class NativeDataset:
    """A folder in the pomona-dataset-v1 format, read lazily (depth too, unless ``with_depth`` is False)."""

    def __init__(self, root: str | os.PathLike[str], with_depth: bool = True) -> None:
        self.root = Path(root)
        self.with_depth = with_depth
        index_path = self.root / "dataset.json"
        if not index_path.is_file():
            raise DatasetError(f"{self.root}: no dataset.json (expected a {DATASET_FORMAT} folder)")
        self.index = json.loads(index_path.read_text())
        if self.index.get("format") != DATASET_FORMAT:
            raise DatasetError(f"{index_path}: format {self.index.get('format')!r}, expected {DATASET_FORMAT!r}")
        self.samples_meta: list[dict[str, Any]] = list(self.index["samples"])

    def __len__(self) -> int:
        return len(self.samples_meta)

    def __getitem__(self, i: int) -> LabeledSample:
        meta = self.samples_meta[i]
        name = meta["name"]
        rgb = _read_rgb(self.root / "images" / f"{name}.png")
        cls = cv2.imread(str(self.root / "labels" / f"{name}_class.png"), cv2.IMREAD_UNCHANGED)
        inst = cv2.imread(str(self.root / "labels" / f"{name}_instance.png"), cv2.IMREAD_UNCHANGED)
        if cls is None or inst is None:
            raise DatasetError(f"{self.root}: labels of sample {name} missing")
        s = LabeledSample(name, rgb, cls.astype(np.uint8), inst.astype(np.int32) - 1, dict(meta))
        if self.with_depth and "depth_scale_m" in meta:
            where = f"{self.root}: sample {name}"
            depth = cv2.imread(str(self.root / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
            if depth is None:
                raise DatasetError(f"{where}: the index says it has depth, but depth/{name}.png is missing")
            s.depth, s.depth_scale_m = depth, float(meta["depth_scale_m"])
            s.intrinsics = _intrinsics_from_meta(meta, where)
        s.validate()
        return s

    def __iter__(self) -> Iterator[LabeledSample]:
        for i in range(len(self)):
            yield self[i]


# ----------------------------------------------------------------------------- YOLO segmentation


def yolo_class_map(names: dict[int, str] | list[str]) -> dict[int, PixelClass]:
    items = names.items() if isinstance(names, dict) else enumerate(names)
    return {int(k): class_from_name(str(v)) for k, v in items}


def rasterise_polygons(
    shape_hw: tuple[int, int], polygons: Sequence[tuple[PixelClass, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """Paint (class, (N, 2) xy pixel polygon) pairs; returns (class_map, apple instance_map)."""
    h, w = shape_hw
    class_map = np.zeros((h, w), np.uint8)
    instance_map = np.full((h, w), -1, np.int32)
    n_apple = 0
    for cls in PAINT_ORDER:
        for c, poly in polygons:
            if c != cls or len(poly) < 3:
                continue
            pts = np.round(poly).astype(np.int32).reshape(-1, 1, 2)
            if cls == PixelClass.APPLE:
                m = np.zeros((h, w), np.uint8)
                cv2.fillPoly(m, [pts], 1)
                sel = m.astype(bool)
                class_map[sel] = int(cls)
                instance_map[sel] = n_apple
                n_apple += 1
            else:
                cv2.fillPoly(class_map, [pts], int(cls))
                instance_map[class_map == int(cls)] = -1
    return class_map, _compact_ids(instance_map)


def _compact_ids(instance_map: np.ndarray) -> np.ndarray:
    """Renumber apple instances 0..K-1 (instances fully painted over vanish)."""
    ids = np.unique(instance_map)
    ids = ids[ids >= 0]
    out = np.full_like(instance_map, -1)
    for k, i in enumerate(ids):
        out[instance_map == i] = k
    return out


def parse_yolo_label(path: Path, width: int, height: int, classes: dict[int, PixelClass]) -> list[tuple[PixelClass, np.ndarray]]:
    polys: list[tuple[PixelClass, np.ndarray]] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            cid = int(parts[0])
            coords = np.array([float(v) for v in parts[1:]], np.float64)
        except ValueError as e:
            raise DatasetError(f"{path}:{lineno}: expected 'class x1 y1 x2 y2 ...' numbers") from e
        if cid not in classes:
            raise DatasetError(f"{path}:{lineno}: class id {cid} not in data.yaml names {sorted(classes)}")
        if coords.size < 6 or coords.size % 2:
            raise DatasetError(f"{path}:{lineno}: a polygon needs an even number (>= 6) of coordinates, got {coords.size}")
        xy = coords.reshape(-1, 2) * np.array([width, height])
        polys.append((classes[cid], xy))
    return polys


class YoloSegDataset:
    """A YOLO segmentation dataset: ``data.yaml`` (``names``, ``path``, split folders) + polygon txts."""

    def __init__(self, data_yaml: str | os.PathLike[str], split: str | None = None) -> None:
        p = Path(data_yaml)
        if p.is_dir():
            p = p / "data.yaml"
        if not p.is_file():
            raise DatasetError(f"{p}: no data.yaml (expected a YOLO segmentation dataset)")
        cfg = yaml.safe_load(p.read_text()) or {}
        if "names" not in cfg:
            raise DatasetError(f"{p}: data.yaml has no 'names'")
        self.classes = yolo_class_map(cfg["names"])
        root = (p.parent / cfg.get("path", ".")).resolve()
        splits = [split] if split else [s for s in ("train", "val", "test") if s in cfg]
        self.items: list[tuple[Path, Path]] = []
        for s in splits:
            if s not in cfg:
                raise DatasetError(f"{p}: no split {s!r}")
            entries = cfg[s] if isinstance(cfg[s], list) else [cfg[s]]
            for entry in entries:
                img_dir = root / entry
                for img in sorted(img_dir.iterdir()):
                    if img.suffix.lower() in IMAGE_SUFFIXES:
                        label = _yolo_label_path(img)
                        self.items.append((img, label))
        if not self.items:
            raise DatasetError(f"{p}: no images found in splits {splits}")

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> LabeledSample:
        img_path, label_path = self.items[i]
        rgb = _read_rgb(img_path)
        h, w = rgb.shape[:2]
        polys = parse_yolo_label(label_path, w, h, self.classes) if label_path.is_file() else []
        cls, inst = rasterise_polygons((h, w), polys)
        counts: dict[str, int] = {}
        for c, _ in polys:
            counts[c.name.lower()] = counts.get(c.name.lower(), 0) + 1
        return LabeledSample(img_path.stem, rgb, cls, inst, {"source": str(img_path), "polygons_per_class": counts})

    def __iter__(self) -> Iterator[LabeledSample]:
        for i in range(len(self)):
            yield self[i]


def _yolo_label_path(img: Path) -> Path:
    parts = list(img.parts)
    for k in range(len(parts) - 1, -1, -1):
        if parts[k] == "images":
            parts[k] = "labels"
            break
    return Path(*parts).with_suffix(".txt")


# ----------------------------------------------------------------------------- COCO


def rle_decode_string(s: str | bytes) -> list[int]:
    """COCO's compressed RLE string (maskApi.c rleFrString) -> run lengths."""
    cnts: list[int] = []
    p = 0
    data = s.encode("ascii") if isinstance(s, str) else bytes(s)
    while p < len(data):
        x = 0
        k = 0
        more = True
        while more:
            if p >= len(data):
                raise DatasetError("COCO RLE string ends inside a number")
            c = data[p] - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(cnts) > 2:
            x += cnts[-2]
        cnts.append(x)
    return cnts


def rle_encode_string(cnts: Sequence[int]) -> str:
    """Run lengths -> COCO compressed RLE string (maskApi.c rleToString)."""
    out = []
    for i, v in enumerate(cnts):
        x = int(v)
        if i > 2:
            x -= int(cnts[i - 2])
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def rle_decode(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE ({'size': [h, w], 'counts': list | str}) -> bool (h, w). Runs are column-major, zeros first."""
    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"RLE: expected {{'size': [h, w], 'counts': ...}}, got {str(rle)[:80]}") from e
    cnts = rle_decode_string(counts) if isinstance(counts, str | bytes) else [int(c) for c in counts]
    if any(c < 0 for c in cnts) or sum(cnts) != h * w:
        raise DatasetError(f"RLE: run lengths sum to {sum(cnts)}, expected h*w = {h * w}")
    values = np.zeros(len(cnts), np.uint8)
    values[1::2] = 1
    flat = np.repeat(values, cnts)
    return flat.reshape((w, h)).T.astype(bool)


def rle_encode(mask: np.ndarray) -> dict[str, Any]:
    """bool (h, w) -> uncompressed COCO RLE (counts as a list)."""
    flat = np.asarray(mask, bool).T.reshape(-1)
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        runs = [0, *runs]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": runs}


def coco_segmentation_mask(seg: Any, h: int, w: int) -> np.ndarray:
    """A COCO ``segmentation`` (polygon list, RLE dict or uncompressed RLE) -> bool (h, w)."""
    if isinstance(seg, dict):
        m = rle_decode(seg)
        if m.shape != (h, w):
            raise DatasetError(f"RLE size {m.shape} does not match image size {(h, w)}")
        return m
    if isinstance(seg, list):
        m = np.zeros((h, w), np.uint8)
        for poly in seg:
            xy = np.asarray(poly, np.float64).reshape(-1, 2)
            if len(xy) >= 3:
                cv2.fillPoly(m, [np.round(xy).astype(np.int32).reshape(-1, 1, 2)], 1)
        return m.astype(bool)
    raise DatasetError(f"segmentation: expected a polygon list or an RLE dict, got {type(seg).__name__}")


class CocoDataset:
    """COCO instance annotations (polygons and RLE), e.g. as exported by SAM-based tools (SALT)."""

    def __init__(self, json_path: str | os.PathLike[str], image_dir: str | os.PathLike[str] | None = None) -> None:
        p = Path(json_path)
        if not p.is_file():
            raise DatasetError(f"{p}: no such COCO json")
        data = json.loads(p.read_text())
        for key in ("images", "annotations", "categories"):
            if key not in data:
                raise DatasetError(f"{p}: COCO json has no {key!r}")
        self.classes = {int(c["id"]): class_from_name(c["name"]) for c in data["categories"]}
        self.images = sorted(data["images"], key=lambda im: im["id"])
        self.anns: dict[int, list[dict]] = {}
        for a in data["annotations"]:
            self.anns.setdefault(int(a["image_id"]), []).append(a)
        self.image_dir = Path(image_dir) if image_dir else p.parent

    def __len__(self) -> int:
        return len(self.images)

    def _image_path(self, file_name: str) -> Path:
        for cand in (self.image_dir / file_name, self.image_dir / "images" / file_name):
            if cand.is_file():
                return cand
        raise DatasetError(f"image {file_name!r} not found under {self.image_dir}")

    def __getitem__(self, i: int) -> LabeledSample:
        im = self.images[i]
        rgb = _read_rgb(self._image_path(im["file_name"]))
        h, w = rgb.shape[:2]
        if (int(im.get("height", h)), int(im.get("width", w))) != (h, w):
            raise DatasetError(f"image {im['file_name']}: size {(h, w)} differs from the json's {(im.get('height'), im.get('width'))}")
        class_map = np.zeros((h, w), np.uint8)
        instance_map = np.full((h, w), -1, np.int32)
        anns = self.anns.get(int(im["id"]), [])
        n_apple = 0
        for cls in PAINT_ORDER:
            for a in anns:
                cid = int(a["category_id"])
                if cid not in self.classes:
                    raise DatasetError(f"annotation {a.get('id')}: category {cid} not in categories")
                if self.classes[cid] != cls:
                    continue
                m = coco_segmentation_mask(a["segmentation"], h, w)
                class_map[m] = int(cls)
                if cls == PixelClass.APPLE:
                    instance_map[m] = n_apple
                    n_apple += 1
                else:
                    instance_map[m] = -1
        name = Path(im["file_name"]).stem
        return LabeledSample(name, rgb, class_map, _compact_ids(instance_map), {"source": im["file_name"]})

    def __iter__(self) -> Iterator[LabeledSample]:
        for i in range(len(self)):
            yield self[i]


# ----------------------------------------------------------------------------- opening any of them


def detect_format(path: str | os.PathLike[str]) -> str:
    p = Path(path)
    if p.is_dir():
        if (p / "dataset.json").is_file():
            return "twin"
        if (p / "data.yaml").is_file():
            return "yolo"
        jsons = list(p.glob("*.json"))
        if len(jsons) == 1:
            return "coco"
    elif p.suffix in (".yaml", ".yml"):
        return "yolo"
    elif p.suffix == ".json":
        return "twin" if p.name == "dataset.json" else "coco"
    raise DatasetError(f"{p}: cannot tell the dataset format; pass --format yolo|coco|twin")


def open_dataset(path: str | os.PathLike[str], fmt: str | None = None, with_depth: bool = True):
    """Open a dataset folder/file as a sequence of :class:`LabeledSample` (lazy); only the native format
    carries depth."""
    p = Path(path)
    fmt = fmt or detect_format(p)
    if fmt == "twin":
        return NativeDataset(p.parent if p.is_file() else p, with_depth=with_depth)
    if fmt == "yolo":
        return YoloSegDataset(p)
    if fmt == "coco":
        if p.is_dir():
            jsons = list(p.glob("*.json"))
            if len(jsons) != 1:
                raise DatasetError(f"{p}: expected exactly one COCO .json, found {len(jsons)}")
            p = jsons[0]
        return CocoDataset(p)
    raise DatasetError(f"format: expected yolo, coco or twin, got {fmt!r}")


def resize_sample(sample: LabeledSample, max_width: int) -> LabeledSample:
    """Downscale a sample so its width is at most ``max_width`` (labels nearest-neighbour)."""
    h, w = sample.class_map.shape
    if w <= max_width:
        return sample
    nw, nh = max_width, round(h * max_width / w)
    rgb = cv2.resize(sample.rgb, (nw, nh), interpolation=cv2.INTER_AREA)
    cls = cv2.resize(sample.class_map, (nw, nh), interpolation=cv2.INTER_NEAREST)
    inst = cv2.resize(sample.instance_map, (nw, nh), interpolation=cv2.INTER_NEAREST)
    out = LabeledSample(sample.name, rgb, cls, inst, dict(sample.meta, resized_from=[h, w]))
    if sample.depth is not None and sample.intrinsics is not None:  # nearest depth, intrinsics scaled with it
        i, sx, sy = sample.intrinsics, nw / w, nh / h
        out.depth = cv2.resize(sample.depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
        out.depth_scale_m = sample.depth_scale_m
        out.intrinsics = CameraIntrinsics(width=nw, height=nh, fx=i.fx * sx, fy=i.fy * sy, cx=(i.cx + 0.5) * sx - 0.5,
                                          cy=(i.cy + 0.5) * sy - 0.5, model=i.model, coeffs=i.coeffs)
        out.meta.update(out.depth_meta())
    return out


def import_dataset(src: str | os.PathLike[str], out_dir: str | os.PathLike[str], fmt: str | None = None,
                   max_width: int | None = None, progress: bool = True) -> int:
    """Convert a YOLO or COCO dataset to the native format; returns the number of samples."""
    from tqdm import tqdm

    ds = open_dataset(src, fmt)
    out = Path(out_dir)
    metas = []
    for sample in tqdm(ds, total=len(ds), desc="import", disable=not progress):
        if max_width:
            sample = resize_sample(sample, max_width)
        write_sample(out, sample)
        metas.append({"name": sample.name, **{k: v for k, v in sample.meta.items() if k != "name"}})
    write_index(out, source=f"import:{fmt or detect_format(src)}:{src}", samples_meta=metas)
    return len(metas)
