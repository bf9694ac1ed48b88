"""`pomona gallery`: seed lists, and the PNGs it writes."""

from __future__ import annotations

import subprocess
import sys

import cv2
import pytest
from pomona.sim.gallery import parse_seeds


def test_parse_seeds():
    assert parse_seeds("1-6") == [1, 2, 3, 4, 5, 6]
    assert parse_seeds("4,8,15") == [4, 8, 15]
    assert parse_seeds("1-2,9") == [1, 2, 9]
    for bad in ("", "a", "5-2", "-3"):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)


@pytest.mark.slow
def test_gallery_command_writes_pngs(tmp_path):
    out = tmp_path / "g"
    r = subprocess.run([sys.executable, "-m", "pomona.cli", "gallery", "--out", str(out), "--seeds", "3"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("rgb_3", "depth_3", "labels_3"):
        img = cv2.imread(str(out / f"{name}.png"))
        assert img is not None and img.shape == (480, 640, 3), name
    assert cv2.imread(str(out / "gallery.png")).shape == (240, 960, 3)
