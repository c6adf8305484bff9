"""`sortcal intrinsics` options: the coverage plot goes beside a regular output file only
(`-o /dev/null` wrote `/dev/null.coverage.png`), and `--dot-mm` must leave the dots apart."""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from calib.cli import main as sortcal_main

from tests.helpers import CHARUCO_ARGS, REAL_CHARUCO

IMAGES = [str(p) for p in sorted(REAL_CHARUCO.glob("img_*.jpg"))]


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


def test_regular_output_gets_its_plot(real_charuco_default):
    out = real_charuco_default.path
    assert real_charuco_default.code == 3
    cam = json.loads(out.read_text())["camera"]
    assert cam["coverage_plot"] == "camera.coverage.png"
    assert (out.parent / "camera.coverage.png").stat().st_size > 1000


@pytest.mark.parametrize("board, dot, limit", [("circles", "25", "25"), ("circles", "30", "25"),
                                               ("acircles", "36", "35.3553")])
def test_dot_diameter_that_would_touch_is_refused(tmp_path, capsys, board, dot, limit):
    out = tmp_path / "cam.json"
    code = sortcal_main(["intrinsics", "missing.png", "--board", board, "--squares", "6", "6",
                         "--square-mm", "25", "--dot-mm", dot, "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert "--dot-mm" in err and f"diameter {dot} mm" in err and f"= {limit} mm" in err
    assert "--square-mm 25" in err


def test_dot_diameter_of_zero_is_outside_its_range(tmp_path, capsys):
    """--dot-mm 0 is no dot: refused by the option's declared range (docs/spec.md §5)."""
    out = tmp_path / "cam.json"
    code = sortcal_main(["intrinsics", "missing.png", "--board", "circles", "--squares", "6", "6",
                         "--square-mm", "25", "--dot-mm", "0", "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert "field '--dot-mm': 0 outside the plausible range" in err


def test_acircles_dot_between_spacing_and_diagonal_is_accepted(tmp_path, capsys):
    """An asymmetric grid's nearest dots are √2 × --square-mm apart: 30 mm dots on 25 mm fit."""
    code = sortcal_main(["intrinsics", "missing.png", "--board", "acircles", "--squares", "4", "11",
                         "--square-mm", "25", "--dot-mm", "30", "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 2 and "--dot-mm" not in err and "missing.png" in err   # refused for the file
