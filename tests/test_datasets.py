"""Dataset formats: YOLO-seg import of the real thesis samples, COCO polygons and RLE, the native folder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pomona.common.messages import PixelClass
from pomona.services.perception.datasets import (
    CocoDataset,
    DatasetError,
    NativeDataset,
    YoloSegDataset,
    import_dataset,
    open_dataset,
    resize_sample,
    rle_decode,
    rle_decode_string,
    rle_encode,
    rle_encode_string,
    write_index,
    write_sample,
)
from pomona.services.perception.toy_scenes import toy_source
from pomona.services.perception.twin_data import generate_dataset, randomise_camera

THESIS = Path(__file__).resolve().parents[2] / "shared" / "data" / "thesis-samples"


def _polygons_per_class(label: Path) -> dict[int, int]:
    counts: dict[int, int] = {}
    for line in label.read_text().splitlines():
        if line.strip():
            c = int(line.split()[0])
            counts[c] = counts.get(c, 0) + 1
    return counts


@pytest.mark.skipif(not THESIS.is_dir(), reason="thesis samples not present")
def test_yolo_import_of_the_thesis_samples():
    ds = YoloSegDataset(THESIS)
    assert len(ds) == 10
    # data.yaml: 0 apple, 1 branches, 2 metal_wire, 3 background
    assert ds.classes == {0: PixelClass.APPLE, 1: PixelClass.BRANCH, 2: PixelClass.METAL_WIRE, 3: PixelClass.BACKGROUND}
    yolo_to_name = {0: "apple", 1: "branch", 2: "metal_wire", 3: "background"}
    for sample in ds:
        counts = _polygons_per_class(THESIS / "train" / "labels" / f"{sample.name}.txt")
        assert sample.rgb.shape == (720, 1280, 3)
        assert sample.meta["polygons_per_class"] == {yolo_to_name[c]: n for c, n in counts.items()}
        # every apple polygon is one instance (none is fully covered in these samples)
        assert sample.instance_map.max() + 1 == counts.get(0, 0)
        for c, n in counts.items():
            assert n == 0 or (sample.class_map == int(ds.classes[c])).any()
        assert set(np.unique(sample.instance_map[sample.class_map != PixelClass.APPLE])) <= {-1}
    first = ds[0]  # image1: 12 apples, 9 branches, 1 wire, 1 background polygon
    assert first.name == "image1" and first.instance_map.max() + 1 == 12


def test_yolo_errors_name_the_file(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((10, 10, 3), np.uint8))
    (tmp_path / "labels" / "a.txt").write_text("7 0.1 0.1 0.2 0.2 0.3 0.1\n")
    (tmp_path / "data.yaml").write_text("path: .\ntrain: images\nnames:\n  0: apple\n")
    with pytest.raises(DatasetError, match=r"a\.txt:1: class id 7"):
        YoloSegDataset(tmp_path)[0]
    (tmp_path / "data.yaml").write_text("path: .\ntrain: images\nnames:\n  0: pear\n")
    with pytest.raises(DatasetError, match="unknown class name 'pear'"):
        YoloSegDataset(tmp_path)


def test_rle_string_codec_against_hand_computed_strings():
    # run lengths 2,3,1 -> '2','3','1'; the 4th run is delta-coded against the 2nd: 4-3=1 -> '1'
    assert rle_encode_string([2, 3, 1, 4]) == "2311"
    # a negative delta: 1-3 = -2 -> 5-bit chunk 0b11110 (+48) = 'N'
    assert rle_encode_string([5, 3, 1, 1]) == "531N"
    assert rle_decode_string("531N") == [5, 3, 1, 1]
    # a run >= 16 needs two chunks: 40 = 0b01000 | 0b00001 << 5 -> chr(8|32+48) chr(1+48) = 'X1'
    assert rle_encode_string([40]) == "X1"
    assert rle_decode_string("X1") == [40]
    rng = np.random.default_rng(0)
    for _ in range(50):
        runs = rng.integers(0, 3000, rng.integers(1, 30)).tolist()
        assert rle_decode_string(rle_encode_string(runs)) == runs


def test_rle_decode_against_a_hand_made_mask():
    # 3x4 mask, column-major runs starting with zeros
    mask = np.array([[0, 1, 0, 0],
                     [1, 1, 0, 1],
                     [0, 1, 0, 1]], bool)
    # column-major flat: col0 0,1,0 col1 1,1,1 col2 0,0,0 col3 0,1,1 -> runs 1,1,1,3,4,2
    rle = {"size": [3, 4], "counts": [1, 1, 1, 3, 4, 2]}
    assert np.array_equal(rle_decode(rle), mask)
    assert rle_encode(mask) == rle
    compressed = {"size": [3, 4], "counts": rle_encode_string(rle["counts"])}
    assert np.array_equal(rle_decode(compressed), mask)
    with pytest.raises(DatasetError, match="sum to"):
        rle_decode({"size": [3, 4], "counts": [1, 2]})


def _tiny_coco(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    h, w = 20, 30
    rgb = np.full((h, w, 3), 90, np.uint8)
    cv2.imwrite(str(tmp_path / "img0.png"), rgb)
    apple_a = np.zeros((h, w), bool)
    apple_a[2:8, 2:8] = True  # as compressed RLE
    apple_b = np.zeros((h, w), bool)
    apple_b[2:8, 8:14] = True  # touching apple_a, as uncompressed RLE
    rle_a = rle_encode(apple_a)
    rle_a["counts"] = rle_encode_string(rle_a["counts"])
    # a branch polygon (rectangle x 0..29, y 12..14) and a 1-px wire as RLE
    wire = np.zeros((h, w), bool)
    wire[17, :] = True
    data = {
        "images": [{"id": 1, "file_name": "img0.png", "width": w, "height": h}],
        "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "branches"}, {"id": 5, "name": "metal_wire"}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 1, "segmentation": rle_a, "iscrowd": 0},
            {"id": 2, "image_id": 1, "category_id": 1, "segmentation": rle_encode(apple_b), "iscrowd": 0},
            {"id": 3, "image_id": 1, "category_id": 2, "segmentation": [[0, 12, 29, 12, 29, 14, 0, 14]], "iscrowd": 0},
            {"id": 4, "image_id": 1, "category_id": 5, "segmentation": rle_encode(wire), "iscrowd": 1},
        ],
    }
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(data))
    cls = np.zeros((h, w), np.uint8)
    cls[12:15, :] = PixelClass.BRANCH
    cls[17, :] = PixelClass.METAL_WIRE
    cls[apple_a | apple_b] = PixelClass.APPLE
    inst = np.full((h, w), -1, np.int32)
    inst[apple_a] = 0
    inst[apple_b] = 1
    return path, cls, inst


def test_coco_polygons_and_rle(tmp_path):
    path, cls, inst = _tiny_coco(tmp_path)
    ds = CocoDataset(path)
    s = ds[0]
    assert np.array_equal(s.class_map, cls)
    assert np.array_equal(s.instance_map, inst)
    assert open_dataset(tmp_path, "coco")[0].name == "img0"


def test_import_writes_a_native_dataset_that_reads_back(tmp_path):
    (tmp_path / "src").mkdir()
    path, cls, inst = _tiny_coco(tmp_path / "src")
    n = import_dataset(path, tmp_path / "out", fmt="coco", progress=False)
    assert n == 1
    back = NativeDataset(tmp_path / "out")[0]
    assert np.array_equal(back.class_map, cls) and np.array_equal(back.instance_map, inst)
    assert open_dataset(tmp_path / "out").index["source"].startswith("import:coco")


def test_generate_with_a_frame_source_writes_the_native_format(tmp_path):
    n = generate_dataset([3, 4], tmp_path / "d", views_per_scene=2, progress=False, source=toy_source)
    assert n == 4
    ds = NativeDataset(tmp_path / "d")
    assert len(ds) == 4 and ds.index["seeds"] == [3, 4]
    again = toy_source(3, 1, np.random.default_rng(0))
    got = ds[1]
    assert np.array_equal(got.rgb, again.rgb) and np.array_equal(got.instance_map, again.instance_map)


def _with_depth(sample, rng):
    from pomona.sim.render import intrinsics_for

    h, w = sample.class_map.shape
    sample.depth = rng.integers(0, 3000, (h, w)).astype(np.uint16)
    sample.intrinsics = intrinsics_for(w, h, 615.0)
    sample.depth_scale_m = 0.00025
    return sample


def test_depth_and_intrinsics_round_trip_and_are_checked(tmp_path):
    rng = np.random.default_rng(4)
    sample = _with_depth(toy_source(3, 0, rng), rng)
    write_sample(tmp_path / "d", sample)
    write_index(tmp_path / "d", "test", [{"name": sample.name, **sample.depth_meta()}])
    back = NativeDataset(tmp_path / "d")[0]
    assert back.depth is not None and np.array_equal(back.depth, sample.depth)
    assert back.depth_scale_m == 0.00025 and back.intrinsics is not None
    assert (back.intrinsics.fx, back.intrinsics.cx) == (615.0, sample.intrinsics.cx)
    assert NativeDataset(tmp_path / "d", with_depth=False)[0].depth is None  # training reads colour only
    # resized: nearest depth, the intrinsics scaled with the image
    small = resize_sample(back, back.rgb.shape[1] // 2)
    assert small.depth is not None and small.depth.shape == small.class_map.shape
    assert small.intrinsics.fx == pytest.approx(615.0 * small.rgb.shape[1] / back.rgb.shape[1])
    small.validate()
    # a missing depth file, a depth of the wrong size and intrinsics without their fields are named
    (tmp_path / "d" / "depth" / f"{sample.name}.png").unlink()
    with pytest.raises(DatasetError, match=r"depth/.*png is missing"):
        NativeDataset(tmp_path / "d")[0]
    bad = _with_depth(toy_source(3, 0, rng), rng)
    bad.depth = bad.depth[1:]
    with pytest.raises(DatasetError, match="depth must be uint16"):
        bad.validate()
    write_sample(tmp_path / "e", sample)
    write_index(tmp_path / "e", "test", [{"name": sample.name, "depth_scale_m": 0.001, "intrinsics": {"fx": 1.0}}])
    with pytest.raises(DatasetError, match="needs 'intrinsics' with"):
        NativeDataset(tmp_path / "e")[0]


def test_twin_samples_carry_the_cameras_depth():
    from pomona.services.perception.twin_data import twin_source

    src = twin_source()
    try:
        s = src(1000, 0, np.random.default_rng([1000, 0, 7]))
    finally:
        src.close()
    s.validate()
    assert s.depth is not None and s.intrinsics is not None
    apple = s.class_map == PixelClass.APPLE
    z = s.depth[apple & (s.depth > 0)] * s.depth_scale_m
    assert z.size > 1000 and 0.28 <= float(np.median(z)) < 2.0  # apples in front of the camera, in range


def test_camera_randomisation_is_seeded_and_keeps_shape():
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a = randomise_camera(rgb, np.random.default_rng(5))
    b = randomise_camera(rgb, np.random.default_rng(5))
    c = randomise_camera(rgb, np.random.default_rng(6))
    assert a.shape == rgb.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
