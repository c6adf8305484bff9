"""`sortcal intrinsics`: real ChArUco photos (published calibration) and rendered boards with
known intrinsics (chessboard, symmetric and asymmetric circle grids)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from calib.cli import main as sortcal_main
from perception.boards import Board
from perception.intrinsics import calibrate_views
from studies.bench.intrinsics import BOARDS, MILD, PUBLISHED, STRONG, k_errors, synthetic_views
from tests.helpers import CHARUCO_ARGS, REAL_CHARUCO as REAL, rendered_calibration, rendered_views


def run_intrinsics(tmp_path, *extra):
    out = tmp_path / "camera.json"
    images = [str(p) for p in sorted(REAL.glob("img_*.jpg"))]
    code = sortcal_main(["intrinsics", *images, *CHARUCO_ARGS, "-o", str(out), *extra])
    return code, json.loads(out.read_text())["camera"] if out.exists() else None, out


@pytest.mark.xfail(strict=True, reason="issue-13 goal missed: with the point-symmetry corners "
                   "(better on rendered truth) the four photos give fx +4.1 %, cy −12 px; the "
                   "views' board planes lie within 4° of each other and σ(fx)/fx is 22 %")
def test_real_charuco_default_within_the_goal_of_the_published_calibration(real_charuco_default):
    """Issue 13's goal: 1 % of the published fx, fy and 3 px of cx, cy."""
    cam = real_charuco_default.camera()
    K = np.array(cam["K"])
    assert abs(K[0, 0] / PUBLISHED["fx"] - 1) < 0.01 and abs(K[1, 1] / PUBLISHED["fy"] - 1) < 0.01
    assert abs(K[0, 2] - PUBLISHED["cx"]) < 3 and abs(K[1, 2] - PUBLISHED["cy"]) < 3


def test_real_charuco_default_consistent_and_honest_about_it(real_charuco_default):
    code, cam = real_charuco_default.code, real_charuco_default.camera()
    K = np.array(cam["K"])
    assert cam["model"] == "k3"
    # the published calibration lies inside our honest (jackknife-scaled) 2 σ
    std = cam["std"]
    for name, value in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])):
        assert abs(value - PUBLISHED[name]) < 2 * std[name], name
    assert abs(K[0, 0] / PUBLISHED["fx"] - 1) < 0.06       # and no confident wrong answer either
    # four near-parallel views of a small central board: not trustworthy, and said so (exit 3)
    assert code == 3
    text = " ".join(cam["warnings"])
    assert "too few views" in text and "poor coverage" in text and "focal length uncertain" in text
    assert "orientation hardly varies" in text
    assert real_charuco_default.path.with_suffix(".coverage.png").stat().st_size > 1000
    assert cam["covariance"]["names"][:4] == ["fx", "fy", "cx", "cy"]
    C = np.array(cam["covariance"]["matrix"])
    assert C.shape == (9, 9) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert cam["covariance"]["sigma_scale"] > 1        # the jackknife says OpenCV's σ is optimistic
    assert "k3" in real_charuco_default.out


def test_real_charuco_k3_fixed_is_flagged(tmp_path):
    code, cam, _ = run_intrinsics(tmp_path, "--model", "k1k2", "--json")
    assert code == 3
    assert cam["K"][0][0] < 0.8 * PUBLISHED["fx"]         # the silently-wrong answer of issue 13
    assert any("forced model k1k2" in w for w in cam["warnings"])


def test_no_board_is_refused(tmp_path, capsys):
    out = tmp_path / "camera.json"
    img = str(REAL / "img_00.jpg")
    code = sortcal_main(["intrinsics", img, "--board", "chessboard", "--squares", "9", "7",
                         "--square-mm", "20", "-o", str(out)])
    assert code == 2 and not out.exists()
    assert "found in 0 of 1 images" in capsys.readouterr().err
    code = sortcal_main(["intrinsics", str(tmp_path / "none.png"), *CHARUCO_ARGS, "-o", str(out)])
    assert code == 2


@pytest.mark.parametrize("kind, corner_views", [("chessboard", 4), ("circles", 8)])
def test_rendered_boards_recover_known_intrinsics(kind, corner_views):
    """A 3 × 3 grid of views and views near the image corners (so the board points reach within
    5 % of the image of its corners, docs/spec.md §13): usable, truth within σ. (acircles: the
    command test below)"""
    views, errors, _ = rendered_views(kind, n_views=9, seed=3, corner_views=corner_views)
    assert len(views) == 9 + corner_views
    assert np.concatenate(errors).mean() < 0.15          # detector accuracy vs truth, px
    rep = rendered_calibration(kind, n_views=9, seed=3, corner_views=corner_views,
                               candidates=("k1k2", "k3"))
    e = k_errors(rep, MILD)
    assert not rep.warnings, rep.warnings
    assert np.all(np.abs(e["err"]) < 4 * e["sigma"]), e      # within the reported uncertainty
    assert abs(e["err"][0]) / MILD.K[0, 0] < 0.005


def test_strong_lens_k3_fixed_is_biased_and_flagged():
    """The real webcam's lens (k3 ≈ 2.95) on rendered views: the default (k3 free) finds fx
    within its σ; forcing k3 = 0 is biased by several per cent and flagged."""
    views, _ = synthetic_views(BOARDS["chessboard"], STRONG, n_views=9, seed=4,
                               depth_mm=(300.0, 360.0))
    good = calibrate_views(views, candidates=("k1k2", "k3"))
    e = k_errors(good, STRONG)
    assert good.fit.model == "k3"
    assert abs(e["err"][0]) < 2 * e["sigma"][0] and abs(e["err"][0]) / STRONG.K[0, 0] < 0.015
    forced = calibrate_views(views, model="k1k2", candidates=("k1k2", "k3"))
    assert forced.fit.K[0, 0] < 0.95 * STRONG.K[0, 0]
    assert any("forced model k1k2" in w for w in forced.warnings)


def test_command_on_rendered_circle_grid(tmp_path):
    """`sortcal intrinsics --board acircles` on image files: usable result (exit 0), truth within σ."""
    import cv2
    images = []
    synthetic_views(BOARDS["acircles"], MILD, n_views=9, seed=6, images=images, corner_views=4)
    paths = []
    for i, img in enumerate(images):
        paths.append(str(tmp_path / f"v{i}.png"))
        cv2.imwrite(paths[-1], img)
    out = tmp_path / "cam.json"
    code = sortcal_main(["intrinsics", *paths, "--board", "acircles", "--squares", "5", "9",
                         "--square-mm", "10", "--dot-mm", "8", "-o", str(out), "--json"])
    cam = json.loads(out.read_text())["camera"]
    assert code == 0, cam["warnings"]
    K, std = np.array(cam["K"]), cam["std"]
    assert abs(K[0, 0] - MILD.K[0, 0]) < 4 * std["fx"] and abs(K[0, 2] - MILD.K[0, 2]) < 4 * std["cx"]
    assert cam["views"] == 13 and cam["corners"] == 13 * 45


def test_board_points_layout():
    a = Board("acircles", (4, 5), 10.0).points_mm()
    assert a.shape == (20, 3) and np.allclose(a[4, :2] - a[0, :2], [10.0, 10.0])   # row 1 shifted
    c = Board("chessboard", (9, 7), 20.0)
    assert c.pattern_size == (8, 6) and len(c.points_mm()) == 48
    with pytest.raises(ValueError):
        Board("charuco", (5, 7), 40.0)                     # no marker size
