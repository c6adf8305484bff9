"""`sortcal intrinsics` options: the coverage plot goes beside a regular output file only
(`-o /dev/null` wrote `/dev/null.coverage.png`)."""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path

from calib.cli import main as sortcal_main

CHARUCO = Path(__file__).parent / "data" / "charuco"
CHARUCO_ARGS = ["--board", "charuco", "--squares", "5", "7", "--square-mm", "40",
                "--marker-mm", "20"]
IMAGES = [str(p) for p in sorted(CHARUCO.glob("img_*.jpg"))]


def test_device_output_gets_no_coverage_plot(capsys):
    stray = Path("/dev/null.coverage.png")
    before = stray.exists()
    try:
        code = sortcal_main(["intrinsics", *IMAGES, *CHARUCO_ARGS, "-o", "/dev/null", "--json"])
        assert code == 3                            # the four near-parallel views: flagged
        assert not stray.exists() or before
        assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
        captured = capsys.readouterr()
        assert json.loads(captured.out)["coverage_plot"] is None
        assert "no coverage plot" in captured.err
    finally:
        if stray.exists() and not before:
            stray.unlink()


def test_regular_output_gets_its_plot(tmp_path):
    out = tmp_path / "cam.json"
    assert sortcal_main(["intrinsics", *IMAGES, *CHARUCO_ARGS, "-o", str(out)]) == 3
    cam = json.loads(out.read_text())["camera"]
    assert cam["coverage_plot"] == "cam.coverage.png"
    assert (tmp_path / "cam.coverage.png").stat().st_size > 1000

