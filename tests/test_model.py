"""The segmentation network and its inference API (shapes, full-resolution wires, thresholds, grouping, ONNX)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pomona.common.messages import PixelClass
from pomona.services.perception.infer import (
    GroupingParams,
    InferenceError,
    Segmenter,
    group_instances,
    postprocess,
    resolve_thresholds,
)
from pomona.services.perception.model import OFFSET_SCALE_PX, ModelConfig, build_model
from pomona.services.perception.train import TrainConfig, save_checkpoint


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> str:
    torch.manual_seed(0)
    model = build_model(ModelConfig())
    path = tmp_path_factory.mktemp("w") / "untrained.pt"
    save_checkpoint(path, model, TrainConfig(), {"note": "untrained, for shape tests"})
    return str(path)


def test_outputs_at_640x480(weights):
    seg = Segmenter(weights, device="cpu", num_threads=2)
    rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    raw = seg.forward(rgb)
    assert raw["semantic"].shape == (1, 5, 480, 640)  # full resolution: 1-3 px wires survive
    assert raw["heatmap"].shape == (1, 1, 120, 160)
    assert raw["offset"].shape == (1, 2, 120, 160)
    res = seg.infer(rgb)
    assert res.class_map.shape == (480, 640) and res.class_map.dtype == np.uint8
    assert res.confidence.shape == (480, 640) and res.confidence.dtype == np.float32
    assert res.instance_map.shape == (480, 640) and res.instance_map.dtype == np.int32
    assert res.class_map.max() < 5
    assert np.all((res.confidence >= 0.2) & (res.confidence <= 1.0))  # max of 5 softmax values >= 1/5
    # p(apple) against a plain softmax of the same logits (float32 tolerances)
    probs = torch.softmax(raw["semantic"][0].double(), dim=0).numpy()
    assert res.apple_probability is not None and res.apple_probability.dtype == np.float32
    np.testing.assert_allclose(res.apple_probability, probs[int(PixelClass.APPLE)], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(res.confidence, probs.max(axis=0), rtol=1e-4, atol=1e-6)
    for inst in res.instances:
        assert inst.mask.shape == (480, 640) and inst.mask.dtype == bool
        assert np.array_equal(inst.mask, res.instance_map == inst.id)


def test_odd_sizes_are_padded_and_cropped_back(weights):
    seg = Segmenter(weights)
    res = seg.infer(np.zeros((100, 130, 3), np.uint8))
    assert res.class_map.shape == (100, 130)


def test_bad_input_is_rejected(weights):
    seg = Segmenter(weights)
    with pytest.raises(InferenceError, match="uint8"):
        seg.infer(np.zeros((480, 640, 3), np.float32))
    with pytest.raises(InferenceError, match=r"\(H, W, 3\)"):
        seg.infer(np.zeros((480, 640), np.uint8))
    with pytest.raises(InferenceError, match="device"):
        Segmenter(weights, device="tpu")
    with pytest.raises(FileNotFoundError, match="weights"):
        Segmenter("/nonexistent/w.pt")


def _logits_with(h: int, w: int, probs_at: list[tuple[tuple[slice, slice], list[float]]]) -> torch.Tensor:
    """Logits whose softmax is uniform-ish leaves everywhere, and the given probabilities at regions."""
    p = np.full((5, h, w), 0.01, np.float32)
    p[0] = 0.96
    for (ys, xs), probs in probs_at:
        p[:, ys, xs] = np.asarray(probs, np.float32)[:, None, None]
    return torch.from_numpy(np.log(p))[None]


def _no_instances(h: int, w: int) -> dict[str, torch.Tensor]:
    return {"heatmap": torch.full((1, 1, h // 4, w // 4), -10.0), "offset": torch.zeros(1, 2, h // 4, w // 4)}


def test_one_pixel_wire_survives_at_full_resolution():
    h, w = 64, 96
    logits = _logits_with(h, w, [((slice(31, 32), slice(None)), [0.05, 0.05, 0.05, 0.8, 0.05])])
    res = postprocess({"semantic": logits, **_no_instances(h, w)}, resolve_thresholds(None), GroupingParams(), (h, w))
    wire = res.class_map == int(PixelClass.METAL_WIRE)
    assert wire[31].all() and wire.sum() == w


def test_thresholds_default_to_the_thesis_and_are_configurable():
    thr = resolve_thresholds(None)
    assert thr[int(PixelClass.APPLE)] == 0.5 and thr[int(PixelClass.BRANCH)] == 0.33
    assert thr[int(PixelClass.METAL_WIRE)] == 0.1 and thr[int(PixelClass.BACKGROUND)] == 0.1
    h, w = 32, 32
    # wire is the arg-max but only at 0.3; apple arg-max at 0.45 (below the apple threshold 0.5)
    probs = [
        ((slice(0, 8), slice(None)), [0.25, 0.2, 0.2, 0.3, 0.05]),
        ((slice(8, 16), slice(None)), [0.2, 0.45, 0.15, 0.1, 0.1]),
    ]
    logits = _logits_with(h, w, probs)
    out = {"semantic": logits, **_no_instances(h, w)}
    res = postprocess(out, resolve_thresholds(None), GroupingParams(), (h, w))
    assert (res.class_map[0:8] == PixelClass.METAL_WIRE).all()
    assert (res.class_map[8:16] == PixelClass.LEAVES).all()  # apple below 0.5 -> leaves/other
    np.testing.assert_allclose(res.confidence[8:16], 0.45, rtol=1e-5)
    res = postprocess(out, resolve_thresholds({"metal_wire": 0.35, PixelClass.APPLE: 0.4}), GroupingParams(), (h, w))
    assert (res.class_map[0:8] == PixelClass.LEAVES).all()
    assert (res.class_map[8:16] == PixelClass.APPLE).all()
    with pytest.raises(InferenceError, match="unknown class"):
        resolve_thresholds({"pear": 0.3})
    with pytest.raises(InferenceError, match=r"\[0, 1\]"):
        resolve_thresholds({"apple": 1.5})


def test_grouping_separates_two_touching_discs():
    h, w = 96, 128
    yy, xx = np.mgrid[0:h, 0:w]
    r = 16
    centres = [(48, 40), (48, 40 + 2 * r)]  # the discs touch at x = 56
    gt = np.full((h, w), -1, np.int32)
    for k, (cy, cx) in enumerate(centres):
        gt[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = k
    class_map = torch.from_numpy(np.where(gt >= 0, int(PixelClass.APPLE), 0).astype(np.uint8))
    assert (class_map.numpy() == PixelClass.APPLE).sum() > 0
    # one connected apple blob, two centre peaks and offsets that point at the owning centre
    heat = np.full((1, h // 4, w // 4), -8.0, np.float32)
    off = np.zeros((2, h // 4, w // 4), np.float32)
    gy, gx = np.mgrid[0: h // 4, 0: w // 4] * 4 + 1.5
    owner = np.where(gx < 56, 0, 1)
    for k, (cy, cx) in enumerate(centres):
        heat[0, cy // 4, cx // 4] = 4.0
        sel = owner == k
        off[0][sel] = ((cy - gy) / OFFSET_SCALE_PX)[sel]
        off[1][sel] = ((cx - gx) / OFFSET_SCALE_PX)[sel]
    conf = torch.full((h, w), 0.9)
    _, instances = group_instances(class_map, conf, torch.from_numpy(heat), torch.from_numpy(off), GroupingParams())
    assert len(instances) == 2
    for k in range(2):
        best = max(np.logical_and(i.mask, gt == k).sum() / np.logical_or(i.mask, gt == k).sum() for i in instances)
        assert best > 0.95
    assert all(0.0 < i.score <= 1.0 for i in instances)


def test_no_centre_falls_back_to_connected_components():
    h, w = 64, 64
    cls = np.zeros((h, w), np.uint8)
    cls[5:20, 5:20] = PixelClass.APPLE
    cls[40:60, 40:60] = PixelClass.APPLE
    _, instances = group_instances(torch.from_numpy(cls), torch.full((h, w), 0.8),
                                   torch.full((1, 16, 16), -9.0), torch.zeros(2, 16, 16), GroupingParams())
    assert len(instances) == 2


def test_onnx_matches_torch(weights, tmp_path):
    pytest.importorskip("onnxruntime")
    rgb = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    ref = Segmenter(weights).forward(rgb)
    ort = Segmenter(weights, backend="onnx", onnx_path=tmp_path / "m.onnx", num_threads=2)
    got = ort.forward(rgb)
    for k in ("semantic", "heatmap", "offset"):
        np.testing.assert_allclose(got[k].numpy(), ref[k].numpy(), atol=2e-3, rtol=1e-3)
    a, b = Segmenter(weights).infer(rgb), ort.infer(rgb)
    assert (a.class_map == b.class_map).mean() > 0.999


def test_onnx_export_is_tagged_with_its_weights_and_remade_when_stale(weights, tmp_path):
    pytest.importorskip("onnxruntime")
    from pomona.services.perception.infer import onnx_source_sha256

    onnx_file = tmp_path / "m.onnx"
    seg = Segmenter(weights, backend="onnx", onnx_path=onnx_file, num_threads=1)
    assert onnx_source_sha256(onnx_file) == seg.sha256
    assert [p.name for p in tmp_path.iterdir()] == ["m.onnx"]  # written once, no temporary file left
    onnx_file.write_bytes(b"not an onnx model")  # stale or broken: made again, not loaded
    again = Segmenter(weights, backend="onnx", onnx_path=onnx_file, num_threads=1)
    assert onnx_source_sha256(onnx_file) == again.sha256
    assert Segmenter(weights, backend="auto", onnx_path=onnx_file).backend == "onnx"
    with pytest.raises(InferenceError, match="expected one of"):
        Segmenter(weights, backend="tensorrt")


def test_apples_without_a_centre_peak_become_their_own_instances():
    h, w = 96, 160
    yy, xx = np.mgrid[0:h, 0:w]
    a = (yy - 48) ** 2 + (xx - 30) ** 2 <= 15 ** 2
    b = (yy - 48) ** 2 + (xx - 130) ** 2 <= 15 ** 2  # 100 px away: beyond max_vote_dist_px
    cls = torch.from_numpy(np.where(a | b, int(PixelClass.APPLE), 0).astype(np.uint8))
    heat = torch.full((1, h // 4, w // 4), -9.0)
    heat[0, 48 // 4, 30 // 4] = 5.0  # only apple a has a centre
    _, instances = group_instances(cls, torch.full((h, w), 0.9), heat, torch.zeros(2, h // 4, w // 4), GroupingParams())
    assert len(instances) == 2
    masks = sorted((i.mask for i in instances), key=lambda m: np.nonzero(m)[1].mean())
    assert np.array_equal(masks[0], a) and np.array_equal(masks[1], b)
