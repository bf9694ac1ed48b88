"""`pomona bench perception` on one held-out twin seed: the JSON has every field the issue names."""

from __future__ import annotations

import json

import pytest
from pomona.bench import perception as bench

pytestmark = pytest.mark.slow


def test_seed_parsing():
    assert bench.parse_seeds("1000-1003,1010") == [1000, 1001, 1002, 1003, 1010]
    with pytest.raises(SystemExit, match="--seeds"):
        bench.parse_seeds("10-x")


def test_bench_writes_perception_json(tmp_path):
    assert bench.main(["--seeds", "1000", "--out", str(tmp_path), "--repeats", "1", "--mode", "oracle"]) == 0
    report = json.loads((tmp_path / "perception.json").read_text())
    assert report["segmentation"] == "oracle"
    u = report["update_scene_ms"]
    assert u["median"] > 0 and u["p90"] >= u["median"] and u["capture_excluded"]
    assert set(u["per_stage"]) == {"inference", "depth_grouping", "masks", "deprojection", "apples", "publish"}
    assert "median" in report["inference_ms"]
    for key in ("centre_error_mm", "radius_error_mm"):
        for method in ("robust", "thesis_baseline"):
            s = report[key][method]
            assert s["n"] >= 1 and s["median"] is not None and s["p90"] >= s["median"]
    # oracle masks: the robust fit is within the targets on this scene
    assert report["centre_error_mm"]["robust"]["median"] < 5.0
    assert report["radius_error_mm"]["robust"]["median"] < 3.0
    assert (tmp_path / "perception_errors.png").stat().st_size > 1000
