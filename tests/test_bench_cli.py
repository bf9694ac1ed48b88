"""``pomona bench`` dispatch, and the codec benchmark end to end (tiny N)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pomona.bench import cli


def test_lists_and_refuses_unknown_names(capsys: pytest.CaptureFixture[str]) -> None:
    assert "codec" in cli.available() and "cli" not in cli.available()
    assert cli.main([]) == 0
    assert "codec" in capsys.readouterr().out
    for bad in ("nosuch", "../etc", "Codec"):
        assert cli.main([bad]) == 2
        assert "unknown benchmark" in capsys.readouterr().err


@pytest.mark.slow
def test_codec_bench_runs_through_the_cli(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pomona.cli", "bench", "codec", "--n", "3", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads((tmp_path / "codec.json").read_text())
    assert data["frame_bytes"] == 640 * 480 * 5
    for key in ("encode_raw", "decode_raw", "encode_compressed", "decode_compressed", "raw_zenoh_put_sub",
                "ours_put_sub_raw", "ours_put_sub_compressed"):
        assert data["results"][key]["mb_per_s"] > 0
    assert "Overhead of our layer" in r.stdout
