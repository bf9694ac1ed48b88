"""Inference API of the segmentation model: ``Segmenter(weights).infer(rgb) -> SegmentationResult``.

Post-processing (pure functions below, shared by the torch and ONNX backends):

1. ``confidence`` = max softmax probability per pixel; a pixel gets the arg-max class ``c`` only if
   its probability reaches ``thresholds[c]`` (thesis defaults: apple 0.5, branch 0.33,
   metal_wire 0.1, background 0.1); every other pixel is LEAVES ("leaves/other").
2. Apple instances (Panoptic-DeepLab grouping): peaks of the 1/4-resolution centre heatmap
   (max-pool NMS over a window of ``nms_kernel`` x ``nms_kernel`` cells, score >= ``centre_threshold``, at most
   ``max_instances``); every APPLE pixel votes for the centre ``pixel + offset`` and joins the
   nearest peak, so two touching apples with two centres separate. Instances smaller than
   ``min_instance_px`` are dropped from ``instance_map`` (their pixels stay APPLE). If the
   heatmap has no peak at all, connected components of the apple mask are the instances; apple
   pixels whose vote lands farther than ``max_vote_dist_px`` from every peak (a missed centre)
   form instances of their own, one per connected component.
   An instance's score is ``centre_score ** 0.5 * mean pixel confidence * min(1, area / 10000 px) ** 0.15``
   (:meth:`GroupingParams.instance_score`; a component without a centre gets ``leftover_score`` = 0.5 in
   place of the centre term), so small, uncertain blobs rank below whole apples.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
from pomona.common.messages import PixelClass
from pomona.services.perception.backends import BACKENDS
from pomona.services.perception.model import (
    OFFSET_SCALE_PX,
    STRIDE_MULTIPLE,
    PomonaSegNet,
    build_model,
    fuse_for_inference,
)

CHECKPOINT_FORMAT = "pomona-segnet-v1"
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "models" / "pomona_segnet.pt"
"""The shipped weights (see models/README.md). Override with the env var POMONA_SEG_WEIGHTS."""

THESIS_THRESHOLDS: dict[PixelClass, float] = {
    PixelClass.APPLE: 0.5,
    PixelClass.BRANCH: 0.33,
    PixelClass.METAL_WIRE: 0.1,
    PixelClass.BACKGROUND: 0.1,
}


class InstanceMask(NamedTuple):
    id: int
    mask: np.ndarray  # bool (H, W)
    score: float


@dataclass
class SegmentationResult:
    class_map: np.ndarray  # uint8 (H, W), PixelClass values
    confidence: np.ndarray  # float32 (H, W), max softmax probability
    instance_map: np.ndarray  # int32 (H, W), apple instance id, -1 none
    instances: list[InstanceMask] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    # float32 (H, W), the softmax probability of APPLE (before the threshold); None where not computed
    apple_probability: np.ndarray | None = None


@dataclass(frozen=True)
class GroupingParams:
    """How apple instances are formed (see the module docstring).

    Defaults tuned for apple instance AP50 on twin validation seeds 10120-10149 (60 frames; neither
    training nor held-out seeds), each time for the weights shipped then. Session 1 (11:00 UTC):
    centre_threshold 0.1 -> 0.2, nms_kernel 7 -> 13, max_vote_dist_px 64 -> 32 and the score below
    (AP50 0.457 -> 0.556). Session 3, stage-5 weights, with ``pomona bench tune_grouping``
    (docs/BENCHMARKS.md): centre_threshold 0.2 -> 0.1, nms_kernel 13 -> 9, max_vote_dist_px
    32 -> 48 (AP50 0.678 -> 0.700).
    """

    centre_threshold: float = 0.1
    nms_kernel: int = 9  # cells at 1/4 resolution (36 px: one peak per apple of the usual 30-60 px radius)
    max_instances: int = 64
    min_instance_px: int = 30
    max_vote_dist_px: float = 48.0  # a vote farther than this from every centre joins no centre
    # instance score = centre_score ** centre_score_power * mean pixel confidence
    #                  * min(1, area_px / area_score_px) ** area_score_power
    centre_score_power: float = 0.5
    area_score_px: float = 10000.0
    area_score_power: float = 0.15
    leftover_score: float = 0.5  # replaces centre_score ** centre_score_power for a component without a centre

    def __post_init__(self) -> None:
        if self.nms_kernel < 1 or self.nms_kernel % 2 == 0:
            raise ValueError(f"nms_kernel must be a positive odd number of cells, got {self.nms_kernel}")
        if self.area_score_px <= 0 or min(self.centre_score_power, self.area_score_power) < 0:
            raise ValueError("area_score_px must be > 0 and the score powers >= 0")

    def instance_score(self, centre_score: float | None, mean_confidence: float, area_px: int) -> float:
        """The score of an instance; ``centre_score`` None for a component without a centre peak."""
        area = min(1.0, area_px / self.area_score_px) ** self.area_score_power
        centre = self.leftover_score if centre_score is None else float(centre_score) ** self.centre_score_power
        return centre * float(mean_confidence) * area


class InferenceError(ValueError):
    """Bad input to the segmenter (names what was expected)."""


def resolve_thresholds(thresholds: dict[PixelClass | int | str, float] | None) -> np.ndarray:
    """Per-class probability thresholds as an array indexed by PixelClass (LEAVES gets 0)."""
    out = np.zeros(len(PixelClass), np.float32)
    for c, v in THESIS_THRESHOLDS.items():
        out[int(c)] = v
    for key, value in (thresholds or {}).items():
        if isinstance(key, str):
            try:
                cls = PixelClass[key.upper()]
            except KeyError as e:
                raise InferenceError(f"unknown class {key!r} in thresholds; expected one of "
                                     f"{[c.name.lower() for c in PixelClass]}") from e
        else:
            cls = PixelClass(int(key))
        if not 0.0 <= float(value) <= 1.0:
            raise InferenceError(f"threshold for {cls.name.lower()} must be in [0, 1], got {value}")
        out[int(cls)] = float(value)
    return out


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[PomonaSegNet, dict]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"segmentation weights not found: {path} (expected a {CHECKPOINT_FORMAT} .pt file)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InferenceError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
    model = build_model(ckpt["config"])
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def check_rgb(rgb: np.ndarray) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        got = f"{type(rgb).__name__} {getattr(rgb, 'dtype', '')} {getattr(rgb, 'shape', '')}"
        raise InferenceError(f"rgb: expected a uint8 array of shape (H, W, 3), got {got}")
    if rgb.shape[0] < 16 or rgb.shape[1] < 16:
        raise InferenceError(f"rgb: expected at least 16x16 pixels, got {rgb.shape[:2]}")


def pad_to_multiple(rgb: np.ndarray, m: int = STRIDE_MULTIPLE) -> np.ndarray:
    h, w = rgb.shape[:2]
    ph, pw = (-h) % m, (-w) % m
    if ph == 0 and pw == 0:
        return rgb
    return cv2.copyMakeBorder(rgb, 0, ph, 0, pw, cv2.BORDER_REFLECT_101)


class Semantic(NamedTuple):
    class_map: torch.Tensor  # uint8 (H, W), thresholds applied
    confidence: torch.Tensor  # float32 (H, W), max softmax probability
    apple_probability: torch.Tensor  # float32 (H, W), softmax probability of APPLE


def semantic_from_logits(logits: torch.Tensor, thresholds: np.ndarray) -> Semantic:
    """(C, H, W) logits -> class map (thresholds applied), confidence and the apple probability.

    confidence = max softmax probability = 1 / sum_c exp(l_c - l_max) (no full softmax needed);
    p(apple) = exp(l_apple - l_max) * confidence.
    """
    logits = logits.float()
    lmax, cls = logits.max(dim=0)
    e = torch.sub(logits, lmax)  # one temporary, exponentiated in place
    e.exp_()
    conf = e.sum(dim=0).reciprocal_()
    p_apple = e[int(PixelClass.APPLE)].mul_(conf)
    thr = torch.from_numpy(thresholds)[cls]
    cls = cls.masked_fill_(conf < thr, 0)
    return Semantic(cls.to(torch.uint8), conf, p_apple)


def find_centres(heat_logits: torch.Tensor, params: GroupingParams) -> tuple[torch.Tensor, torch.Tensor]:
    """(1, h, w) heatmap logits -> (K, 2) peak cells (y, x) and (K,) scores.

    A peak is a cell whose sigmoid score is the maximum of its ``nms_kernel`` x ``nms_kernel``
    window (cells beyond the border do not count) and at least ``centre_threshold``. The window
    maximum is a grey dilation (OpenCV's, separable), the same as a stride-1 max-pool with
    ``-inf`` padding at a fraction of its cost for large windows.
    """
    heat = torch.sigmoid(heat_logits.detach().float()[0]).cpu().numpy()
    k = params.nms_kernel
    pooled = cv2.dilate(heat, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    keep = (heat == pooled) & (heat >= params.centre_threshold)
    idx = np.argwhere(keep)
    scores = heat[keep]
    if scores.size > params.max_instances:
        top = torch.topk(torch.from_numpy(scores), params.max_instances).indices.numpy()
        scores, idx = scores[top], idx[top]
    return torch.from_numpy(idx.astype(np.int64)), torch.from_numpy(scores)


def group_instances(
    class_map: torch.Tensor,
    confidence: torch.Tensor,
    heat_logits: torch.Tensor,
    offset: torch.Tensor,
    params: GroupingParams,
) -> tuple[np.ndarray, list[InstanceMask]]:
    """Assign APPLE pixels to centre peaks. Shapes: class_map (H, W); heat (1, h, w); offset (2, h, w)."""
    cls_np = class_map.numpy()
    conf_np = confidence.numpy()
    h_full, w_full = cls_np.shape
    instance_map = np.full((h_full, w_full), -1, np.int32)
    ys, xs = np.nonzero(cls_np == int(PixelClass.APPLE))
    if ys.size == 0:
        return instance_map, []
    stride_y = h_full / heat_logits.shape[-2]
    stride_x = w_full / heat_logits.shape[-1]
    centres_t, cscores_t = find_centres(heat_logits, params)
    if centres_t.shape[0] == 0:
        return _components_as_instances(cls_np == int(PixelClass.APPLE), conf_np, params)
    centres = centres_t.numpy().astype(np.float32)
    cscores = cscores_t.numpy()
    off = offset.numpy()
    cy = np.minimum((ys / stride_y).astype(np.int64), off.shape[-2] - 1)
    cx = np.minimum((xs / stride_x).astype(np.int64), off.shape[-1] - 1)
    vote_y = ys.astype(np.float32) + off[0, cy, cx] * np.float32(OFFSET_SCALE_PX)
    vote_x = xs.astype(np.float32) + off[1, cy, cx] * np.float32(OFFSET_SCALE_PX)
    centre_y = (centres[:, 0] + 0.5) * np.float32(stride_y)
    centre_x = (centres[:, 1] + 0.5) * np.float32(stride_x)
    d2 = (vote_y[:, None] - centre_y[None]) ** 2 + (vote_x[:, None] - centre_x[None]) ** 2
    owner = d2.argmin(axis=1)
    far = d2[np.arange(owner.size), owner] > params.max_vote_dist_px ** 2
    n_c = centres.shape[0]
    near = ~far
    counts = np.bincount(owner[near], minlength=n_c)
    conf_px = conf_np[ys, xs].astype(np.float64)
    conf_sum = np.bincount(owner[near], weights=conf_px[near], minlength=n_c)
    keep = counts >= params.min_instance_px
    new_id = np.full(n_c, -1, np.int64)
    new_id[keep] = np.arange(int(keep.sum()))
    ids = np.where(far, -1, new_id[owner])
    instance_map[ys, xs] = ids
    instances = []
    sel = ids >= 0
    order = np.argsort(ids[sel], kind="stable")
    ys_s, xs_s, ids_s = ys[sel][order], xs[sel][order], ids[sel][order]
    bounds = np.searchsorted(ids_s, np.arange(int(keep.sum()) + 1))
    for k in np.flatnonzero(keep):
        i = int(new_id[k])
        mask = np.zeros((h_full, w_full), bool)
        mask[ys_s[bounds[i]: bounds[i + 1]], xs_s[bounds[i]: bounds[i + 1]]] = True
        instances.append(InstanceMask(i, mask, params.instance_score(float(cscores[k]), float(conf_sum[k] / counts[k]),
                                                                      int(counts[k]))))
    if bool(far.any()):
        leftover = np.zeros((h_full, w_full), bool)
        leftover[ys[far], xs[far]] = True
        _, extra = _components_as_instances(leftover, conf_np, params)
        base = len(instances)
        for inst in extra:
            instance_map[inst.mask] = base + inst.id
            instances.append(InstanceMask(base + inst.id, inst.mask, inst.score))
    return instance_map, instances


def _components_as_instances(
    apple: np.ndarray, confidence: np.ndarray, params: GroupingParams
) -> tuple[np.ndarray, list[InstanceMask]]:
    n, labels_cv, stats, _ = cv2.connectedComponentsWithStats(apple.astype(np.uint8), connectivity=8)
    labels = np.asarray(labels_cv, np.int32)
    instance_map = np.full(apple.shape, -1, np.int32)
    instances: list[InstanceMask] = []
    area = stats[:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(area[1:] >= params.min_instance_px) + 1
    if keep.size == 0:
        return instance_map, instances
    conf_sum = np.bincount(labels.ravel(), weights=confidence.ravel().astype(np.float64), minlength=n)
    new_id = np.full(n, -1, np.int32)
    new_id[keep] = np.arange(keep.size, dtype=np.int32)
    instance_map = new_id[labels]
    for lab in keep.tolist():
        x, y, w, h = (int(v) for v in stats[lab, :4])
        mask = np.zeros(apple.shape, bool)
        mask[y:y + h, x:x + w] = labels[y:y + h, x:x + w] == lab
        iid = int(new_id[lab])
        instances.append(InstanceMask(iid, mask, params.instance_score(None, float(conf_sum[lab] / area[lab]),
                                                                       int(area[lab]))))
    return instance_map, instances


def postprocess(
    outputs: dict[str, torch.Tensor],
    thresholds: np.ndarray,
    params: GroupingParams,
    size_hw: tuple[int, int],
) -> SegmentationResult:
    """Raw network outputs of ONE image (batch dim 1) -> SegmentationResult cropped to ``size_hw``."""
    h, w = size_hw
    logits = outputs["semantic"][0, :, :h, :w]
    class_map, conf, p_apple = semantic_from_logits(logits, thresholds)
    hh = round(outputs["heatmap"].shape[-2] * h / outputs["semantic"].shape[-2])
    ww = round(outputs["heatmap"].shape[-1] * w / outputs["semantic"].shape[-1])
    heat = outputs["heatmap"][0, :, :hh, :ww]
    offset = outputs["offset"][0, :, :hh, :ww].float()
    instance_map, instances = group_instances(class_map, conf, heat, offset, params)
    return SegmentationResult(
        class_map=class_map.numpy(),
        confidence=conf.numpy().astype(np.float32, copy=False),
        instance_map=instance_map,
        instances=instances,
        apple_probability=p_apple.numpy().astype(np.float32, copy=False),
    )


ONNX_SOURCE_KEY = "pomona_source_sha256"


class Segmenter:
    """Loads a checkpoint and segments RGB images.

    ``device``: 'cpu' or 'cuda' (torch backend). ``backend='onnx'`` runs an exported model with
    onnxruntime instead (``onnx_path``, default the weights' path with ``.onnx``). The export records
    the sha256 of the weights it came from; a missing or stale export is made again (into a cache
    folder when the weights' folder is read-only). ``backend='auto'`` is onnx on CPU when onnxruntime
    is installed (about 1.6x faster here, outputs checked against torch's in the tests), else torch.
    """

    def __init__(
        self,
        weights_path: str | os.PathLike[str] | None = None,
        device: str = "cpu",
        thresholds: dict[PixelClass | int | str, float] | None = None,
        grouping: GroupingParams | None = None,
        backend: str = "torch",
        onnx_path: str | os.PathLike[str] | None = None,
        num_threads: int | None = None,
    ) -> None:
        path = Path(weights_path or os.environ.get("POMONA_SEG_WEIGHTS") or DEFAULT_WEIGHTS)
        if backend not in BACKENDS:
            raise InferenceError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
            raise InferenceError(f"device: expected 'cpu' or 'cuda', got {device!r}")
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InferenceError("device 'cuda' asked for, but torch sees no CUDA device")
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.model, self.checkpoint = load_checkpoint(path)
        self.weights_path = path
        self.model_name = path.stem
        self.sha256 = sha256_file(path)
        self.thresholds = resolve_thresholds(thresholds)
        self.grouping = grouping or GroupingParams()
        self.device = torch.device(device)
        if backend == "auto":
            backend = "onnx" if device == "cpu" and _has_onnxruntime() else "torch"
        if backend == "onnx" and device != "cpu":
            raise InferenceError(f"backend 'onnx' runs on the CPU only, got device {device!r}")
        self.backend = backend
        self._ort = None
        if backend == "torch":
            fused = fuse_for_inference(self.model)
            self.model = fused.to(self.device).to(memory_format=torch.channels_last)
        else:
            onnx_file = Path(onnx_path) if onnx_path else path.with_suffix(".onnx")
            self._ort = _onnx_session(fresh_onnx_export(self.model, onnx_file, self.sha256), num_threads)

    def forward(self, rgb: np.ndarray) -> dict[str, torch.Tensor]:
        """Raw network outputs for one padded uint8 image (CPU tensors)."""
        if self._ort is not None:
            x = (rgb.astype(np.float32) / 127.5 - 1.0).transpose(2, 0, 1)[None]
            sem, heat, off = self._ort.run(None, {"image": np.ascontiguousarray(x)})
            return {"semantic": torch.from_numpy(sem), "heatmap": torch.from_numpy(heat), "offset": torch.from_numpy(off)}
        with torch.inference_mode():
            xt = torch.from_numpy(rgb).to(self.device).permute(2, 0, 1)[None].float()
            xt = (xt / 127.5 - 1.0).contiguous(memory_format=torch.channels_last)
            out = self.model(xt)
            return {k: v.float().cpu().contiguous() for k, v in out.items()}

    def infer(self, rgb: np.ndarray) -> SegmentationResult:
        import time

        check_rgb(rgb)
        t0 = time.perf_counter()
        padded = pad_to_multiple(rgb)
        out = self.forward(padded)
        t1 = time.perf_counter()
        with torch.inference_mode():
            res = postprocess(out, self.thresholds, self.grouping, rgb.shape[:2])
        t2 = time.perf_counter()
        res.timings_ms = {"network_ms": 1e3 * (t1 - t0), "postprocess_ms": 1e3 * (t2 - t1)}
        return res


class _OnnxWrapper(torch.nn.Module):
    def __init__(self, model: PomonaSegNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.model(image)
        return out["semantic"], out["heatmap"], out["offset"]


def export_onnx(model: PomonaSegNet, path: str | os.PathLike[str], height: int = 480, width: int = 640,
                source_sha256: str | None = None) -> Path:
    """Export to ONNX (input 'image' float (1, 3, H, W) in [-1, 1]; the shape is fixed at export).

    ``source_sha256`` (the weights' checksum) is stored in the model's metadata as
    ``pomona_source_sha256``, so that a stale export can be told from a fresh one.
    The export and its tag are made in a temporary file next to ``path``, which is then renamed over
    it, so a reader never sees a half-written or untagged model at ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = _OnnxWrapper(model.eval()).cpu()
    x = torch.zeros(1, 3, height, width)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.onnx.export(
            wrapper, (x,), str(tmp), input_names=["image"], output_names=["semantic", "heatmap", "offset"],
            opset_version=17, dynamo=False,
        )
        if source_sha256 is not None:
            import onnx

            proto = onnx.load(str(tmp))
            entry = proto.metadata_props.add()
            entry.key, entry.value = ONNX_SOURCE_KEY, source_sha256
            tmp.write_bytes(proto.SerializeToString())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def onnx_source_sha256(path: str | os.PathLike[str]) -> str | None:
    """The weights' checksum recorded by :func:`export_onnx`, or None (not recorded, unreadable)."""
    try:
        import onnx
        from google.protobuf.message import DecodeError
    except ImportError:
        return None
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except (OSError, DecodeError):
        return None
    return next((p.value for p in proto.metadata_props if p.key == ONNX_SOURCE_KEY), None)


def fresh_onnx_export(model: PomonaSegNet, path: Path, source_sha256: str) -> Path:
    """``path`` if it holds an export of the weights with ``source_sha256``; otherwise export them
    there, or into ``$XDG_CACHE_HOME/pomona`` when ``path``'s folder is not writable."""
    if path.is_file() and onnx_source_sha256(path) == source_sha256:
        return path
    try:
        return export_onnx(model, path, source_sha256=source_sha256)
    except OSError:  # a read-only models folder: the user's cache instead
        pass
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "pomona" / f"{source_sha256[:16]}.onnx"
    if cache.is_file() and onnx_source_sha256(cache) == source_sha256:
        return cache
    return export_onnx(model, cache, source_sha256=source_sha256)


def _has_onnxruntime() -> bool:
    import importlib.util

    return importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None


def _onnx_session(path: Path, num_threads: int | None):
    try:
        import onnxruntime as ort
    except ImportError as e:  # optional extra
        raise InferenceError("backend 'onnx' needs onnxruntime (pip install 'pomona[onnx]')") from e
    opts = ort.SessionOptions()
    if num_threads:
        opts.intra_op_num_threads = num_threads
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def benchmark(seg: Segmenter, rgb: np.ndarray, n: int = 30, warmup: int = 3) -> dict[str, float]:
    """Median and p90 of total / network / post-processing wall time of :meth:`Segmenter.infer` (ms),
    and the median process CPU time (all threads; on a shared machine the better speed estimate)."""
    import time

    for _ in range(warmup):
        seg.infer(rgb)
    total, net, post, cpu = [], [], [], []
    for _ in range(n):
        t0 = time.perf_counter()
        c0 = time.process_time()
        r = seg.infer(rgb)
        cpu.append(1e3 * (time.process_time() - c0))
        total.append(1e3 * (time.perf_counter() - t0))
        net.append(r.timings_ms["network_ms"])
        post.append(r.timings_ms["postprocess_ms"])
    return {"infer_ms_median": float(np.median(total)), "infer_ms_p90": float(np.percentile(total, 90)),
            "network_ms_median": float(np.median(net)), "postprocess_ms_median": float(np.median(post)),
            "cpu_ms_median": float(np.median(cpu)), "n": n}


def main(argv: list[str] | None = None) -> int:
    """``python -m pomona.services.perception.infer [--bench N] [--image PNG]``: time the segmenter."""
    import argparse
    import json
    import sys

    p = argparse.ArgumentParser(prog="python -m pomona.services.perception.infer", description=main.__doc__)
    p.add_argument("--weights", default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", default="torch", choices=(*BACKENDS, "both"))
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    p.add_argument("--bench", type=int, default=30, help="timed runs")
    p.add_argument("--image", default=None, help="an RGB image (default: a twin frame if available, else noise)")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(a.threads)
    if a.image:
        bgr = cv2.imread(a.image, cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"cannot read {a.image}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    else:
        rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    results = {"image_hw": list(rgb.shape[:2]), "threads": a.threads, "device": a.device}
    for backend in (("torch", "onnx") if a.backend == "both" else (a.backend,)):
        seg = Segmenter(a.weights, device=a.device, backend=backend, num_threads=a.threads)
        results[backend] = benchmark(seg, rgb, a.bench)
        results["model"] = {"name": seg.model_name, "sha256": seg.sha256}
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
