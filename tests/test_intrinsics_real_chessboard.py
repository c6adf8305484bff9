"""`sortcal intrinsics` on OpenCV's 13 real chessboard photos (tests/data/chessboard, published
calibration): within 1 % / 3 px of it; the calibrated disc (the board points reach 280 px of the
420 px to the image corners, where the models the views cannot tell apart diverge by pixels)
is written and flagged; colour, other sizes, a wrong --squares, views the detector refuses and
repeated files. A rendered lens whose corners are truly extrapolated wrongly."""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.cli import main as sortcal_main
from kinematics.camera import Camera
from perception.boards import Board, render_view
from perception.intrinsics import Views, calibrate_views, detect_views

DATA = Path(__file__).parent / "data" / "chessboard"
FILES = sorted(DATA.glob("left*.jpg"))
ARGS = ["--board", "chessboard", "--squares", "10", "7", "--square-mm", "25"]
PUBLISHED = {"f": 535.91573396163199, "cx": 342.28315473308373, "cy": 235.57082909788173}
BOARD = Board("chessboard", (10, 7), 25.0)


def _run(tmp_path, images, *extra):
    """``sortcal intrinsics`` on ``images`` with :data:`ARGS`; ``extra`` may give other
    ``--squares`` (an option given twice is a usage error)."""
    out = tmp_path / "camera.json"
    args = list(ARGS)
    if "--squares" in extra:
        i = args.index("--squares")
        del args[i:i + 3]
    code = sortcal_main(["intrinsics", *map(str, images), *args, "-o", str(out), *extra])
    return code, (json.loads(out.read_text())["camera"] if out.exists() else None)


def _near_published(K, f_tol=0.01, c_tol=3.0, scale=1.0):
    f, cx, cy = PUBLISHED["f"] * scale, (PUBLISHED["cx"] + 0.5) * scale - 0.5, \
        (PUBLISHED["cy"] + 0.5) * scale - 0.5
    return (abs(K[0][0] / f - 1) < f_tol and abs(K[1][1] / f - 1) < f_tol
            and abs(K[0][2] - cx) < c_tol and abs(K[1][2] - cy) < c_tol)


@pytest.fixture(scope="module")
def left_default(tmp_path_factory):
    """:func:`_run` on the 13 left photos, once for the tests that compare with it: (exit code,
    the camera block as written: a function returning a fresh copy)."""
    code, cam = _run(tmp_path_factory.mktemp("left"), FILES)
    text = json.dumps(cam)
    return code, lambda: json.loads(text)


@pytest.fixture(scope="module")
def grey_views(real_chessboard_views):
    return real_chessboard_views["left"]        # FILES, detected once (tests/conftest.py)


def test_real_chessboard_within_the_published_calibration_and_its_disc(left_default):
    """fx, fy within 1 % of the published 535.92, cx, cy within 3 px (measured −0.40 %, −0.38 %,
    −0.1, −1.3 px). The board points reach 280 px from the principal point, the image corners
    378–421 px: 25 % of the image is extrapolated — the only warning (exit 3); the camera file
    limits the lens to that disc and the readers refuse the corners."""
    code, cam = left_default[0], left_default[1]()
    assert cam["views"] == 13 and cam["corners"] == 13 * 54
    assert _near_published(cam["K"]), cam["K"]
    assert code == 3 and len(cam["warnings"]) == 1, cam["warnings"]
    assert "the board points reach only 280 px" in cam["warnings"][0]
    assert "25% of the image" in cam["warnings"][0] and "valid_radius_px" in cam["warnings"][0]
    assert cam["valid_radius_px"] == pytest.approx(cam["coverage"]["radius_px"])
    assert 275 < cam["valid_radius_px"] < 285 and cam["usable_downstream"] is True
    from calib.session import _Where, check_camera, parse_camera
    read = check_camera(parse_camera({"camera": cam}, _Where("camera.json")), _Where("camera.json"))
    assert read.valid_radius_px == cam["valid_radius_px"]
    rays = read.normalized_rays([[320.0, 240.0], [550.0, 380.0], [0.0, 0.0], [639.0, 479.0]])
    assert np.isfinite(rays[:2]).all() and np.isnan(rays[2:]).all()


RIGHT = sorted(DATA.glob("right[0-9]*.jpg"))


def _stereo_m2() -> dict:
    fs = cv2.FileStorage(str(DATA / "stereo_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("M2").mat()
    return {"f": K[0, 0], "cx": K[0, 2], "cy": K[1, 2]}


def opencv_mono(files, half_window: int) -> np.ndarray:
    """fx, fy, cx, cy of OpenCV's own single-camera pipeline (its calibration sample:
    ``findChessboardCorners``, ``cornerSubPix`` with the given half window, ``calibrateCamera``
    flags 0): a reference independent of our corners."""
    obj = BOARD.points_mm().astype(np.float32)
    found = []
    for p in files:
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(g, BOARD.pattern_size,
                                          flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        assert ok, p
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        found.append(cv2.cornerSubPix(g, c, (half_window, half_window), (-1, -1), crit))
    _, K, *_ = cv2.calibrateCamera([obj] * len(found), found, (640, 480), None, None)
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def test_real_right_camera_against_every_reference(tmp_path):
    """The right camera of the same rig (13 photos) has no single-camera calibration published.
    Ours (fx 537.85, fy 537.30, cx 327.2, cy 249.2, σ(fx) 1.2 px, measured) against:
    the stereo fit's shared f (M2, 534.80: +0.57 %); OpenCV's sample pipeline (cornerSubPix
    11 × 11, 542.34: −0.83 %, whose 23 px window is wider than the far views' 20–27 px squares,
    16 corners 0.5–5 px off); the same with a 7 × 7 window, which stays inside the squares
    (537.52, 537.02, 327.3, 249.0: within 0.1 % and 0.2 px). M2's principal point (334.6,
    242.1) is 7 px from all of them, as its left camera is from the left's published one: no
    reference in c. Exit 3 for one reason: 8 % of the image beyond the calibrated disc."""
    code, cam = _run(tmp_path, RIGHT)
    K = cam["K"]
    f, m2 = np.array([K[0][0], K[1][1]]), _stereo_m2()
    assert cam["views"] == 13 and cam["corners"] == 13 * 54
    assert np.all(np.abs(f / m2["f"] - 1) < 0.01), f
    sample, inside = opencv_mono(RIGHT, 11), opencv_mono(RIGHT, 7)
    assert np.all(np.abs(f / sample[:2] - 1) < 0.01), (f, sample)
    assert np.all(np.abs(f / inside[:2] - 1) < 0.003), (f, inside)
    assert np.all(np.abs(f - inside[:2]) < 2 * np.array([cam["std"]["fx"], cam["std"]["fy"]]))
    c = np.array([K[0][2], K[1][2]])
    assert np.all(np.abs(c - sample[2:]) < 3.0) and np.all(np.abs(c - inside[2:]) < 1.0), (c, inside)
    assert code == 3 and len(cam["warnings"]) == 1, cam["warnings"]
    assert "8% of the image" in cam["warnings"][0]


def test_left_camera_against_opencv_corners_that_stay_inside_the_squares(grey_views):
    """The published left calibration (535.92) came from the 11 × 11 window too: with a 7 × 7
    window OpenCV's pipeline gives 533.00, 533.13 (measured); ours (533.77, fx 0.14 % above)
    lies between, within 0.3 % of it — the −0.40 % against the published is mostly its corners."""
    inside = opencv_mono(FILES, 7)
    assert abs(inside[0] / PUBLISHED["f"] - 1) > 0.003          # the published f is off it
    rep = calibrate_views(grey_views, candidates=("k3",))
    ours = np.array([rep.fit.K[0, 0], rep.fit.K[1, 1], rep.fit.K[0, 2], rep.fit.K[1, 2]])
    assert np.all(np.abs(ours[:2] / inside[:2] - 1) < 0.003) and np.all(np.abs(ours[2:] - inside[2:]) < 1.0)


def _disagreement_px(a: Camera, b: Camera, radius: float) -> float:
    """Largest distance between a pixel at ``radius`` from a's principal point (in the image) and
    where b puts a's ray through it."""
    t = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    px = a.K[:2, 2] + radius * np.column_stack([np.cos(t), np.sin(t)])
    px = px[a.in_image(px)]
    xy = a.normalized_rays(px)
    return float(np.max(np.linalg.norm(b.project(np.column_stack([xy, np.ones(len(xy))])) - px, axis=1)))


def test_real_chessboard_corners_are_not_determined_by_its_views(grey_views):
    """Why the exit 3 is honest: k1k2, k3 and rational tie by leave-one-view-out error (0.165 px
    each) and agree within 0.2 px out to the calibrated radius, but differ by 1.3–1.7 px at
    320 px and 5–7 px at 360 px (measured): beyond it the views do not say what the lens does."""
    rep = calibrate_views(grey_views, candidates=("k1k2", "k3", "rational"))
    assert rep.selected == "k3" and "k1k2, k3, rational within" in rep.reason
    radius = rep.camera_block()["coverage"]["radius_px"]
    cams = {m: Camera(f.K, f.dist, grey_views.image_size) for m, f in rep.fits.items()}
    for other in ("k1k2", "rational"):
        assert _disagreement_px(cams["k3"], cams[other], radius) < 0.3
        assert _disagreement_px(cams["k3"], cams[other], 1.3 * radius) > 3.0


def test_colour_and_half_size_photos(tmp_path):
    """Colour (a tinted BGR copy) gives the grey result; half-size copies (320 × 240) the
    published calibration scaled by ½ within 1 % / 3 px."""
    colour, small = [], []
    for p in FILES:
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        bgr = cv2.merge([g, np.clip(g * 0.9, 0, 255).astype(np.uint8), g])
        colour.append(tmp_path / f"c_{p.stem}.png")
        small.append(tmp_path / f"s_{p.stem}.png")
        cv2.imwrite(str(colour[-1]), bgr)
        cv2.imwrite(str(small[-1]), cv2.resize(g, (320, 240), interpolation=cv2.INTER_AREA))
    code, cam = _run(tmp_path, colour)
    assert code == 3 and _near_published(cam["K"]) and cam["views"] == 13
    code, cam = _run(tmp_path, small)
    assert cam["image_size"] == [320, 240] and cam["views"] == 13
    assert _near_published(cam["K"], scale=0.5), cam["K"]


def test_wrong_squares_on_real_photos(left_default, tmp_path, capsys, caplog):
    """--squares 9 6 (the inner corners given as squares): OpenCV finds an 8 × 5 part of the
    board in one photo only — exit 2 naming --board, each photo named as not used; the counts
    swapped (7 10) give the same camera (a turned board is still the board)."""
    code, cam = _run(tmp_path, FILES[:4], "--squares", "9", "6")
    err = capsys.readouterr().err
    assert code == 2 and cam is None and "--board" in err and "found in 0 of 4 images" in err
    said = " ".join(r.getMessage() for r in caplog.records)
    assert all(f"{p.name}: board not found" in said for p in FILES[:4])
    assert "--squares as printed (9 6)" in said
    _, turned = _run(tmp_path, FILES, "--squares", "7", "10")
    right = left_default[1]()                           # --squares 10 7
    assert np.allclose(turned["K"], right["K"], atol=1e-6)


def _spoil(img: np.ndarray, how: str) -> np.ndarray:
    if how == "over-exposed":
        return np.clip(img.astype(float) * 8, 0, 255).astype(np.uint8)
    if how == "blurred":
        return cv2.GaussianBlur(img, (0, 0), 8)
    out = img.copy()
    out[:, :300] = 128                        # the board's left part out of view
    return out


def test_spoiled_views_are_refused_by_name_and_reason_the_rest_used(tmp_path, caplog):
    """Photos brightened ×8 (80–90 % of the pixels saturated), blurred (σ 8 px) and half
    hidden, all saved again as JPEG: those the detectors miss are named with why; the
    over-exposed one they do find (its corners 0.6 px off the others' lens, measured; the clean
    views 0.13–0.21) is refused by the held-out test; the other nine calibrate within 1 % / 3 px."""
    spoiled = {"left01.jpg": "over-exposed", "left05.jpg": "over-exposed", "left03.jpg": "blurred",
               "left04.jpg": "out of view"}
    paths = []
    for p in FILES:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        paths.append(tmp_path / p.name)
        cv2.imwrite(str(paths[-1]), _spoil(img, spoiled[p.name]) if p.name in spoiled else img)
    with caplog.at_level(logging.WARNING, logger="perception.intrinsics"):
        code, cam = _run(tmp_path, paths)
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "left05.jpg: board not found; over-exposed: " in text and "% of its pixels are saturated" in text
    assert "left03.jpg: board not found; blurred: its sharpest edges are" in text
    assert "left04.jpg: board not found; a chessboard is found only with all its points in view" in text
    assert [Path(r["image"]).name for r in cam["refused_views"]] == ["left01.jpg"]
    assert "held-out RMS" in cam["refused_views"][0]["reason"] and "left01.jpg" in text
    assert cam["views"] == 9 and _near_published(cam["K"]), cam["K"]
    assert text.count("view not used") == 4


def test_the_same_photos_twice_count_once(left_default, tmp_path):
    copies = []
    for p in FILES[:5]:
        copies.append(tmp_path / f"copy_{p.name}")
        shutil.copy(p, copies[-1])
    _, twice = _run(tmp_path, [*FILES, *copies])
    once = left_default[1]()
    assert twice["views"] == 13 and np.allclose(twice["K"], once["K"], atol=1e-9)
    assert twice["std"] == once["std"]


# --- a rendered lens whose image corners are truly extrapolated wrongly -------------------------

RATIONAL = Camera([[600.0, 0, 401.0], [0, 600.0, 298.0], [0, 0, 1]],
                  [-0.05, 0.0, 2e-4, -1e-4, 0.0, 0.5, 0.0, 0.0], (800, 600))


def _central_views(lens: Camera) -> Views:
    """Nine rendered views of a 9 × 6 board (15 mm) kept near the image centre (one sample per
    pixel: the rational lens's per-pixel inversion makes 2 × 2 supersampling take ≈ 50 s)."""
    board = Board("chessboard", (10, 7), 15.0)
    rng = np.random.default_rng(1)
    centre = board.points_mm().mean(axis=0)
    pix, mm, names = [], [], []
    for i, (u, v) in enumerate([(u, v) for v in (250, 300, 350) for u in (330, 400, 470)]):
        rvec = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)])
        R, z = cv2.Rodrigues(rvec)[0], rng.uniform(300, 340)
        tvec = -R @ centre + np.array([(u - 401) / 600 * z, (v - 298) / 600 * z, z])
        img = render_view(board, lens, rvec, tvec, supersample=1)
        det = board.detect(np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8))
        pix.append(det.pixels)
        mm.append(det.board_mm)
        names.append(f"v{i}")
    return Views(pix, mm, names, lens.image_size)


def extrapolation_error_px(truth: Camera, fit: Camera, inside_px: float, radius_px: float) -> float:
    """Largest pixel error at ``radius_px`` from the principal point of the fitted lens against
    the truth, once the homography the poses absorb (scale, a small rotation, the principal
    point) is fitted on pixels within ``inside_px``."""
    t = np.linspace(0, 2 * np.pi, 180, endpoint=False)

    def ring(r):
        px = fit.K[:2, 2] + r * np.column_stack([np.cos(t), np.sin(t)])
        return px[truth.in_image(px)]
    inside = np.concatenate([ring(inside_px * s) for s in np.linspace(0.1, 1.0, 10)])
    H, _ = cv2.findHomography(truth.normalized_rays(inside), fit.normalized_rays(inside))
    px = ring(radius_px)
    q = cv2.perspectiveTransform(truth.normalized_rays(px)[None], H)[0]
    return float(np.max(np.linalg.norm(fit.project(np.column_stack([q, np.ones(len(q))])) - px, axis=1)))


def test_rendered_corners_extrapolated_wrongly_are_refused():
    """A rational lens (k4 0.5) seen only near the image centre (board points within 195 px,
    corners at 500 px): the chosen model is right within the disc (≤ 0.05 px against the truth,
    measured 0.011) and wrong beyond it (> 0.3 px at 1.5 × the radius, measured 3.1). Rendered
    without supersampling (a third of the time; measured 0.010 and 0.53 px with 2 × 2). The
    file limits the lens to the disc, the readers refuse the corners, exit 3."""
    views = _central_views(RATIONAL)
    rep = calibrate_views(views)
    block = rep.camera_block()
    radius = block["coverage"]["radius_px"]
    assert 150 < radius < 250 and block["valid_radius_px"] == pytest.approx(radius)
    assert any("the board points reach only" in w for w in rep.warnings)
    fit = Camera(block["K"], block["dist"], RATIONAL.image_size)
    assert extrapolation_error_px(RATIONAL, fit, radius, radius) < 0.05
    assert extrapolation_error_px(RATIONAL, fit, radius, 1.5 * radius) > 0.3
    written = Camera.from_dict(block)
    assert np.isnan(written.normalized_rays([[0.0, 0.0], [799.0, 599.0], [401 + 1.5 * radius, 298]])).all()
    assert np.isfinite(written.normalized_rays([[401 + 0.9 * radius, 298]])).all()


def test_a_photo_without_the_board_of_another_size_is_skipped_not_fatal():
    """OpenCV's right.jpg (612 × 459, no board) among right*.jpg: it is skipped as a view without
    a board (the base code refused the whole set, blaming right01.jpg); a board photo of another
    size is refused naming both files."""
    from calib.errors import InputError
    named = [(p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in RIGHT[:3]]
    odd = ("right.jpg", cv2.imread(str(DATA / "right.jpg"), cv2.IMREAD_GRAYSCALE))
    views = detect_views(BOARD, [odd, *named])
    assert views.names == [n for n, _ in named] and views.image_size == (640, 480)
    small = ("small.png", cv2.resize(named[1][1], (612, 459), interpolation=cv2.INTER_AREA))
    with pytest.raises(InputError) as exc:
        detect_views(BOARD, [*named[:1], small])
    assert exc.value.source == "small.png" and "right01.jpg" in str(exc.value)
