"""`sortcal intrinsics` on degraded rendered boards and odd inputs (issue 13): the point-symmetry
corner refinement against rendered truth, repeated and parallel views, wrong board descriptions,
colour / 16-bit / broken image files, the occluded real photo, and whether the camera is usable
downstream."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calib.cli import main as sortcal_main
from perception.boards import render_view
from perception.corners import charuco_radius_px, refine_symmetric
from perception.intrinsics import Views, calibrate_views, select_model, tie_quantile
from studies.bench.intrinsics import BOARDS, MILD, STRONG, board_poses, synthetic_views
from studies.bench.intrinsics_corners import BOARD, CONDITIONS, degrade, views_for
from tests.helpers import CHARUCO_ARGS, REAL_CHARUCO as REAL, rendered_calibration, rendered_views

CHESS_ARGS = ["--board", "chessboard", "--squares", "10", "7", "--square-mm", "15"]


def _run(tmp_path, images, args, *extra):
    out = tmp_path / "camera.json"
    code = sortcal_main(["intrinsics", *map(str, images), *args, "-o", str(out), *extra])
    return code, (json.loads(out.read_text())["camera"] if out.exists() else None), out


def _write(tmp_path, images, stem="v", ext="png"):
    paths = []
    for i, img in enumerate(images):
        paths.append(tmp_path / f"{stem}{i}.{ext}")
        assert cv2.imwrite(str(paths[-1]), img)
    return paths


# --- corner refinement against rendered truth ---------------------------------------------------

def test_symmetric_refinement_beats_the_detector_on_degraded_charuco():
    """Strong webcam lens, vignetting + defocus + JPEG 75 + noise σ 3: the refined corners are
    far closer to the truth than OpenCV's (measured 0.058 → 0.030 px mean over 4 seeds)."""
    res = views_for("strong", CONDITIONS["all + noise 3"], seed=0, n_views=4)
    before, after = res["before"][1], res["after"][1]
    assert len(before) > 40 and len(after) == len(before)
    assert after.mean() < 0.7 * before.mean(), (after.mean(), before.mean())
    assert after.mean() < 0.045 and np.percentile(after, 95) < 0.13


def test_refinement_is_not_moved_by_a_light_gradient():
    """A light gradient (45 % → 100 % across the image) breaks the pattern's symmetry only
    through the fitted illumination terms: the corners stay within 0.01 px on average."""
    rng = np.random.default_rng(5)
    (rvec, tvec), = board_poses(BOARD, MILD, 1, rng)
    img = render_view(BOARD, MILD, rvec, tvec, supersample=2).astype(np.float32)
    lit = degrade(img, np.random.default_rng(1), light="gradient", noise=0.0)
    flat = degrade(img, np.random.default_rng(1), noise=0.0)
    det = BOARD.detect(flat, refine=False)
    radius = charuco_radius_px(det.pixels, det.board_mm, 40.0, 20.0)
    a, ok_a = refine_symmetric(flat, det.pixels, radius)
    b, ok_b = refine_symmetric(lit, det.pixels, radius)
    assert ok_a.all() and ok_b.all()
    d = np.linalg.norm(a - b, axis=1)
    assert d.mean() < 0.01 and d.max() < 0.04, (d.mean(), d.max())


def test_chessboard_corners_refined_on_truth():
    """findChessboardCornersSB's corners are 0.06–0.07 px off on rendered truth; refined ≤ 0.035."""
    _, errors = synthetic_views(BOARDS["chessboard"], MILD, n_views=4, seed=2)
    assert np.concatenate(errors).mean() < 0.035


def test_a_corner_that_cannot_be_refined_keeps_its_position():
    img = np.full((60, 60), 128, np.uint8)                    # no corner at all: flat grey
    pts = np.array([[30.0, 30.0], [3.0, 3.0]])
    out, ok = refine_symmetric(img, pts, [8.0, 1.0])          # second window below 2 px
    assert not ok[1] and np.allclose(out[1], pts[1])
    assert np.all(np.isfinite(out))


# --- model selection ---------------------------------------------------------------------------

def test_tie_rule_widens_with_few_views():
    """The standard error of a mean of n paired differences is itself estimated from n: the tie
    interval is Student's t (3.18 SE for 4 views, 2.09 for 20)."""
    assert tie_quantile(4) == pytest.approx(3.182, abs=1e-3)
    assert tie_quantile(20) == pytest.approx(2.093, abs=1e-3)

    class F:
        def __init__(self, lovo):
            self.lovo_px = np.asarray(lovo, float)

        @property
        def lovo_rms_px(self):
            return float(np.sqrt(np.mean(self.lovo_px ** 2)))
    rng = np.random.default_rng(0)
    for n, expect in ((4, "k3"), (40, "rational")):
        base = 0.2 + 0.01 * rng.standard_normal(n)
        # k3 worse by a mean of 2.5 standard errors of the paired differences
        d = rng.standard_normal(n)
        d = (d - d.mean()) / d.std(ddof=1) * 0.004
        d += 2.5 * 0.004 / np.sqrt(n)
        fits = {"k3": F(np.sqrt(base ** 2 + d)), "rational": F(base)}
        assert select_model(fits)[0] == expect


# --- views that cannot determine the camera ----------------------------------------------------

def test_the_same_photo_given_four_times_is_refused(tmp_path, capsys):
    img = REAL / "img_00.jpg"
    code, cam, out = _run(tmp_path, [img] * 4, CHARUCO_ARGS)
    assert code == 2 and cam is None and not out.exists()
    err = capsys.readouterr().err
    assert "found in 4 of 4 images (3 of them repeat another view" in err


def test_a_board_that_did_not_move_is_refused(tmp_path, capsys):
    """Four photos of one pose (only the sensor noise differs) are one view."""
    rng = np.random.default_rng(3)
    (rvec, tvec), = board_poses(BOARDS["chessboard"], MILD, 1, rng)
    clean = render_view(BOARDS["chessboard"], MILD, rvec, tvec, supersample=2)
    images = [degrade(clean, np.random.default_rng(s), noise=2.0) for s in range(4)]
    code, cam, _ = _run(tmp_path, _write(tmp_path, images), CHESS_ARGS)
    assert code == 2 and cam is None
    assert "repeat another view" in capsys.readouterr().err


def test_parallel_board_planes_are_flagged(tmp_path):
    """Views whose board planes are all parallel leave f undetermined (Zhang): flagged, exit 3."""
    import cv2 as cv
    board = BOARDS["chessboard"]
    rng = np.random.default_rng(4)
    poses = board_poses(board, MILD, 9, rng)
    rvec0 = np.array([0.25, -0.2, 0.05])
    R0 = cv.Rodrigues(rvec0)[0]
    c = board.points_mm().mean(axis=0)
    images = []
    for _, tvec in poses:
        t = tvec + cv.Rodrigues(np.zeros(3))[0] @ c - R0 @ c        # same plane orientation
        img = render_view(board, MILD, rvec0, t, supersample=2)
        images.append(degrade(img, rng, noise=2.0))
    code, cam, _ = _run(tmp_path, _write(tmp_path, images), CHESS_ARGS)
    assert code == 3
    assert any("orientation hardly varies" in w for w in cam["warnings"]), cam["warnings"]


def test_one_view_is_refused(tmp_path, capsys):
    code, cam, _ = _run(tmp_path, [REAL / "chocclusion_original.jpg"], CHARUCO_ARGS)
    assert code == 2 and cam is None
    assert "found in 1 of 1 images" in capsys.readouterr().err


# --- wrong board descriptions ------------------------------------------------------------------

def test_wrong_dictionary_names_the_right_one(tmp_path, capsys):
    args = [a if a != "DICT_6X6_250" else "DICT_4X4_50" for a in CHARUCO_ARGS]
    code, cam, _ = _run(tmp_path, sorted(REAL.glob("img_*.jpg")), args)
    assert code == 2 and cam is None
    err = capsys.readouterr().err
    assert "no DICT_4X4_50 markers" in err and "DICT_6X6_250" in err


def test_swapped_squares_are_pointed_out(tmp_path, capsys):
    args = list(CHARUCO_ARGS)
    i = args.index("--squares")
    args[i + 1:i + 3] = ["7", "5"]
    code, cam, _ = _run(tmp_path, sorted(REAL.glob("img_*.jpg")), args)
    assert code == 2 and cam is None
    assert "try 5 7" in capsys.readouterr().err


def test_wrong_chessboard_size_is_refused_with_a_hint(tmp_path, capsys):
    images = []
    synthetic_views(BOARDS["chessboard"], MILD, n_views=3, seed=1, images=images)
    args = [a if a != "10" else "9" for a in CHESS_ARGS]
    code, cam, _ = _run(tmp_path, _write(tmp_path, images), args)
    assert code == 2 and cam is None
    assert "inner corners are squares − 1" in capsys.readouterr().err


# --- image files -------------------------------------------------------------------------------

def test_colour_and_16_bit_images_give_the_grey_result(tmp_path):
    """Colour and 16-bit files read as the same 8-bit grey; the command on 16-bit files is usable
    (the rendered set of the test below, with views near the image corners)."""
    from perception.cli.intrinsics import read_board_image
    _, _, images = rendered_views("chessboard", n_views=9, seed=3, corner_views=4)
    grey = _write(tmp_path, images, "g")
    colour = _write(tmp_path, [cv2.cvtColor(i, cv2.COLOR_GRAY2BGR) for i in images], "c")
    deep = _write(tmp_path, [i.astype(np.uint16) * 257 for i in images], "d")
    for g, c, d in zip(grey, colour, deep, strict=True):
        ref = read_board_image(str(g))
        assert np.array_equal(read_board_image(str(c)), ref)
        assert np.array_equal(read_board_image(str(d)), ref)
    code, cam, _ = _run(tmp_path, deep, CHESS_ARGS)
    assert code == 0, cam["warnings"]
    assert abs(cam["K"][0][0] / MILD.K[0, 0] - 1) < 0.005


def test_broken_image_files_exit_2_naming_the_file(tmp_path, capsys):
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    code, cam, out = _run(tmp_path, [empty, REAL / "img_00.jpg", REAL / "img_01.jpg"], CHARUCO_ARGS)
    assert code == 2 and not out.exists()
    assert "empty.png" in capsys.readouterr().err
    nan = tmp_path / "nan.tiff"
    cv2.imwrite(str(nan), np.full((48, 64), np.nan, np.float32))
    code, _, out = _run(tmp_path, [nan, REAL / "img_00.jpg", REAL / "img_01.jpg"], CHARUCO_ARGS)
    assert code == 2 and not out.exists()
    assert "nan.tiff" in capsys.readouterr().err


@pytest.mark.parametrize("board", ["chessboard", "circles", "acircles", "charuco"])
def test_an_image_too_small_for_a_board_is_refused_not_a_traceback(tmp_path, capsys, board):
    """A 1 × 1 PNG among the photos (OpenCV's chessboard and blob detectors raise on images
    under 15 px a side): exit 2 naming the file and its size, nothing written; the library's
    detector returns no points with the reason."""
    from perception.boards import Board
    tiny = tmp_path / "tiny.png"
    assert cv2.imwrite(str(tiny), np.zeros((1, 1), np.uint8))
    args = CHARUCO_ARGS if board == "charuco" else ["--board", board, *CHESS_ARGS[2:]]
    code, cam, out = _run(tmp_path, [REAL / "img_00.jpg", tiny, REAL / "img_01.jpg"], args)
    assert code == 2 and not out.exists()
    assert "tiny.png: 1 × 1 px: too small" in capsys.readouterr().err
    squares, dictionary = ((5, 7), "DICT_6X6_250") if board == "charuco" else ((10, 7), None)
    found = Board(board, squares, 15.0, 7.5 if dictionary else None, dictionary).detect(
        np.zeros((14, 300), np.uint8))
    assert len(found) == 0 and "too small" in found.refused


# --- the real photos: occlusion, usable downstream --------------------------------------------

def test_occluded_real_photo_joins_the_others(tmp_path):
    """chocclusion_original.jpg (a hand over the board): its visible corners are used; the
    result is written, flagged (exit 3) and says whether it is usable downstream."""
    code, cam, _ = _run(tmp_path, sorted(REAL.glob("*.jpg")), CHARUCO_ARGS)
    assert code == 3 and cam["views"] == 5
    assert 96 < cam["corners"] < 5 * 24
    assert isinstance(cam["usable_downstream"], bool)


def test_real_default_is_usable_downstream(real_charuco_default):
    """The k3 lens of the four photos inverts monotonically over the whole image (as the
    published lens does), but their board points reach only 195 px from the principal point:
    written, exit 3, `usable_downstream` true, the valid radius the calibrated disc, and the
    session reader takes it (tests/test_camera_valid_region.py goes on)."""
    code, cam = real_charuco_default.code, real_charuco_default.camera()
    assert code == 3 and cam["usable_downstream"] is True
    assert cam["valid_radius_px"] == pytest.approx(cam["coverage"]["radius_px"])
    assert 190 < cam["valid_radius_px"] < 200 and cam["coverage"]["beyond_radius"] > 0.5
    text = " ".join(cam["warnings"])
    assert "usable downstream" not in text
    assert "orientation hardly varies" in text                      # 4° between the board normals
    assert "usable downstream: yes" in real_charuco_default.out
    from calib.session import _Where, check_camera, parse_camera
    assert "the board points reach only 195 px" in text
    assert check_camera(parse_camera({"camera": cam}, _Where("camera.json")),
                        _Where("camera.json")).valid_radius_px == cam["valid_radius_px"]


def test_usable_downstream_on_a_good_rendered_set(tmp_path):
    """Views near the image corners too: no warning; the disc the points reach (within 3 % of
    the image of its corners) is written, and the readers keep it."""
    rep = rendered_calibration("chessboard", n_views=9, seed=3, corner_views=4, candidates=("k1k2", "k3"))
    block = rep.camera_block()
    assert block["usable_downstream"] is True and not block["warnings"]
    assert block["valid_radius_px"] == pytest.approx(block["coverage"]["radius_px"])
    assert 0 < block["coverage"]["beyond_radius"] < 0.03


def test_views_object_with_fewer_than_three_distinct_views_fails_cleanly():
    from perception.intrinsics import CalibrationFailed
    views, _ = synthetic_views(BOARDS["chessboard"], MILD, n_views=2, seed=3)
    v = Views(views.pixels * 2, views.board_mm * 2, ["a", "b", "c", "d"], views.image_size)
    with pytest.raises(CalibrationFailed, match="2 distinct views"):
        calibrate_views(v)


def test_strong_lens_rendered_truth_within_its_sigma():
    """The real photos' lens on 8 well-spread rendered ChArUco views with all degradations: the
    default finds fx within 1 % and within 3 σ."""
    res = views_for("strong", CONDITIONS["all + noise 3"], seed=1, n_views=8)
    rep = calibrate_views(res["after"][0])
    err = rep.fit.K[0, 0] - STRONG.K[0, 0]
    assert abs(err) / STRONG.K[0, 0] < 0.01 and abs(err) < 3 * rep.fit.f_sigma[0], (err, rep.fit.f_sigma)
