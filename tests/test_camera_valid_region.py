"""A lens is used where it inverts (docs/spec.md §13, "valid region"): the published lens of the
real ChArUco photos, a real rational fit that stops inverting before the image corners, a
radius given in the camera block, old files, and `sortcal intrinsics` → the readers."""
from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.calfile import load_calibration
from calib.cli import main as sortcal_main
from calib.errors import InputError
from calib.session import _Where, check_camera, parse_camera, session_from_dict
from kinematics.camera import Camera, distort
from tests.helpers import CHARUCO_ARGS, REAL_CHARUCO as REAL, session_doc

TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 5000, 1e-15)   # converged


def published_lens() -> Camera:
    fs = cv2.FileStorage(str(REAL / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat().ravel()
    size = (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
    return Camera(K, dist, size)


def image_grid(cam: Camera, n: int = 41) -> np.ndarray:
    w, h = cam.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    return np.column_stack([u.ravel(), v.ravel()])


def round_trip_opencv(cam: Camera, px: np.ndarray):
    """(our rays projected back by cv2.projectPoints − px, our rays − cv2.undistortPoints' in px)."""
    xy = cam.normalized_rays(px)
    back, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3), np.zeros(3),
                                cam.K, cam.dist)
    theirs = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist, None, None, None, TIGHT)
    f = min(cam.K[0, 0], cam.K[1, 1])
    return (np.abs(back.reshape(-1, 2) - px).max(axis=1),
            np.abs(theirs.reshape(-1, 2) - xy).max(axis=1) * f)


# --- the published lens of the real photos ---------------------------------------------------

def test_published_lens_is_monotone_and_read_over_the_whole_image():
    """k3 = 2.95: r·radial(r) rises everywhere up to past the image corner (checked here on the
    radial polynomial alone), so the lens inverts over the whole image and the readers take it.
    Round 4's readers refused it: OpenCV's fixed-point iteration, which they used, cycles at the
    corners (OpenCV's own default undistortPoints puts pixel (0, 0) 226 px off)."""
    cam = published_lens()
    k1, k2, _, _, k3 = cam.dist
    r = np.linspace(0, 1.2, 120001)
    assert np.all(np.diff(r * (1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6)) > 0)
    read = check_camera(cam, _Where("published.json"))
    assert read.valid_radius_px is None
    corner = np.array([[0.0, 0.0]])
    default = cv2.undistortPoints(corner.reshape(1, 1, 2), cam.K, cam.dist).reshape(1, 2)
    back, _ = cv2.projectPoints(np.append(default, 1.0).reshape(1, 3), np.zeros(3), np.zeros(3),
                                cam.K, cam.dist)
    assert np.abs(back.reshape(2)).max() > 100          # OpenCV's default: silently wrong
    assert np.abs(read.project(np.append(read.normalized_rays(corner), 1.0)[None])).max() < 1e-9


def test_published_lens_maps_pixels_as_opencv_does():
    """Every pixel of a 41 × 41 grid over the image: our ray projects back by cv2.projectPoints
    within 1e-6 px, and equals cv2.undistortPoints (run to convergence) within 1e-6 px."""
    cam = check_camera(published_lens(), _Where("x"))
    back, vs_undistort = round_trip_opencv(cam, image_grid(cam))
    assert back.max() < 1e-6 and vs_undistort.max() < 1e-6


# --- a real fit that does not invert over the whole image ------------------------------------

@pytest.fixture(scope="module")
def rational_camera(tmp_path_factory) -> dict:
    """`sortcal intrinsics --model rational` on the four real photos (k1 −104, k2 4452,
    k3 −11776, k4 −104, …: numerator and denominator nearly cancel; a pole lies at r ≈ 0.59)."""
    out = tmp_path_factory.mktemp("rational") / "camera.json"
    log = logging.getLogger("perception.intrinsics")
    said = []
    handler = logging.Handler()
    handler.emit = lambda record: said.append(record.getMessage())
    log.addHandler(handler)
    try:
        code = sortcal_main(["intrinsics", *map(str, sorted(REAL.glob("img_*.jpg"))),
                             *CHARUCO_ARGS, "--model", "rational", "-o", str(out)])
    finally:
        log.removeHandler(handler)
    assert code == 3                                  # 4 views: flagged, but written
    block = json.loads(out.read_text())["camera"]
    radius = f"only within {block['valid_radius_px']:.1f} px"
    assert any(radius in m and "refuse pixels beyond" in m for m in said)
    return block


def test_real_rational_fit_gets_the_disc_where_it_inverts(rational_camera):
    """Written with `valid_radius_px` below the corner distance and at most the calibrated
    radius (the farthest board point from the principal point): usable downstream. Pixels
    inside map as OpenCV maps them (within 1e-6 px); beyond
    the radius, where the lens's local scale passes 10× on its way to the pole, no ray."""
    block = rational_camera
    cam = check_camera(parse_camera({"camera": block}, _Where("c.json")), _Where("c.json"))
    radius, (cx, cy) = cam.valid_radius_px, cam.K[:2, 2]
    pts = np.array([[cx + d * np.cos(a), cy + d * np.sin(a)] for a in np.linspace(0, 6.28, 90)
                    for d in np.linspace(0, radius * 0.999, 12)])
    assert block["usable_downstream"] is True and radius <= block["coverage"]["radius_px"] + 1e-9
    assert radius < np.hypot(cx, cy) - 50
    back, vs_undistort = round_trip_opencv(cam, pts[cam.in_image(pts)])
    assert back.max() < 1e-6 and vs_undistort.max() < 1e-6
    assert np.isnan(cam.normalized_rays([[0.0, 0.0], [639.0, 479.0]])).all()
    assert not [w for w in block["warnings"] if "usable downstream" in w]


def _session_with(block: dict, pixel) -> dict:
    doc = session_doc()
    doc["camera"] = copy.deepcopy(block)
    sights = [o for o in doc["observations"] if o["type"] == "sight"]
    sights[0]["pixel"] = list(pixel)
    doc["observations"] = [o for o in doc["observations"] if o["type"] == "touch"] + sights[:1]
    return doc


def test_session_reader_refuses_a_sighting_in_the_folded_corner(rational_camera, tmp_path, capsys):
    inside = _session_with(rational_camera, [320.0, 240.0])
    assert session_from_dict(inside).camera.valid_radius_px == pytest.approx(
        rational_camera["valid_radius_px"])
    path = tmp_path / "session.json"
    path.write_text(json.dumps(_session_with(rational_camera, [3.0, 4.0])))
    assert sortcal_main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    n = len(inside["observations"]) - 1
    assert "session.json" in err and f"observation {n}" in err and "'pixel'" in err
    assert "valid region" in err and "[3.0, 4.0]" in err


def _calibration_with(block: dict, tmp_path) -> Path:
    from studies.stream import truth_calibration
    cal = truth_calibration(1)
    cal.save(tmp_path / "truth.json")
    doc = json.loads((tmp_path / "truth.json").read_text())
    doc["camera"] = {k: block[k] for k in ("K", "dist", "image_size", "valid_radius_px") if k in block}
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))
    return path


def test_predict_and_runtime_refuse_a_pixel_in_the_folded_corner(rational_camera, tmp_path, capsys):
    from runtime.pipeline import Sorter
    from runtime.transform import FrameTransform
    cal_path = _calibration_with(rational_camera, tmp_path)
    rows = tmp_path / "s.csv"
    rows.write_text("id,encoder_seen,encoder_now,height,u,v\na,0,10,0,320,240\nb,0,10,0,2,3\n")
    assert sortcal_main(["predict", str(cal_path), str(rows), "-o", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "s.csv" in err and "row 2" in err and "'u'" in err and "valid region" in err
    rows.write_text("id,encoder_seen,encoder_now,height,u,v\na,0,10,0,320,240\n")
    assert sortcal_main(["predict", str(cal_path), str(rows), "-o", str(tmp_path / "p.csv")]) == 0
    cal = load_calibration(cal_path)
    tf = FrameTransform(cal)
    p, depth = tf.pixels_to_belt(np.array([320.0, 2.0]), np.array([240.0, 3.0]), 0.0)
    assert np.isfinite(p[0]).all() and np.isnan(p[1]).all()
    assert np.allclose(p[0], cal.sightings_to_belt(np.array([0.0]), pixels=np.array([[320.0, 240.0]])))
    sorter = Sorter(cal, with_queue=False)
    sorter.frame(0, np.array([320.0, 30.0]), np.array([240.0, 40.0]), np.array([5.0, 5.0]),
                 np.array([0.0, 0.0]), np.array([0, 0]))
    assert sorter.dropped["lens"] == 1 and sorter.dropped["projection"] == 0
    x_lo, x_hi, y_lo, y_hi = tf.image_belt_extent(0.0)
    assert np.isfinite([x_lo, x_hi, y_lo, y_hi]).all() and x_hi - x_lo > 100


# --- a radius given in the camera block ------------------------------------------------------

def test_a_given_radius_is_checked_and_enforced(tmp_path, capsys):
    """A user may narrow the region (say to the part the views covered): pixels beyond are
    refused. A radius over a fold is refused naming `camera.valid_radius_px`."""
    K = [[556.3, 0, 431.5], [0, 556.3, 341.0], [0, 0, 1]]
    folding = {"K": K, "dist": [-0.203, 0.04, 0, 0, -0.01], "image_size": [864, 683]}
    found = check_camera(parse_camera({"camera": folding}, _Where("x")), _Where("x")).valid_radius_px
    narrow = check_camera(parse_camera({"camera": {**folding, "valid_radius_px": 300}}, _Where("x")),
                          _Where("x"))
    assert narrow.valid_radius_px == 300 and 500 < found < 550
    tiny = check_camera(parse_camera({"camera": {**folding, "valid_radius_px": 50}}, _Where("x")),
                        _Where("x"))                           # the user's choice: not refused
    assert tiny.valid_radius_px == 50
    assert np.isnan(narrow.normalized_rays([[431.5 + 301, 341.0]])).all()
    assert np.isfinite(narrow.normalized_rays([[431.5 + 299, 341.0]])).all()
    for radius, words in ((found + 20, "inside the valid radius"), (-1, "expected a distance > 0"),
                          ("300", "expected a number")):
        with pytest.raises(InputError) as exc:
            check_camera(parse_camera({"camera": {**folding, "valid_radius_px": radius}},
                                      _Where("c.json")), _Where("c.json"))
        assert exc.value.field == "camera.valid_radius_px" and words in str(exc.value)


def test_a_lens_valid_over_less_than_half_the_way_to_the_corner_is_refused():
    cam = Camera([[3333.3, 0, 1296], [0, 3333.3, 1024], [0, 0, 1]], [-8.0, 0, 0, 0, 0], (2592, 2048))
    with pytest.raises(InputError) as exc:
        check_camera(cam, _Where("s.json"))
    assert exc.value.field == "camera.dist" and "cannot be inverted monotonically" in str(exc.value)


# --- old files, ordinary lenses --------------------------------------------------------------

def test_old_intrinsics_file_of_the_real_photos_reads(caplog):
    """The camera block round 4 wrote for the four photos (`usable_downstream: false`, an
    `invertible_box_px`, no valid radius): now read, over the whole image."""
    old = {"K": [[471.2758, 0, 318.1304], [0, 473.5376, 265.6005], [0, 0, 1]],
           "dist": [0.16506, -1.8123, 0.00067924, -0.00088285, 6.1822], "image_size": [640, 480],
           "usable_downstream": False, "invertible_box_px": [79.9, 59.9, 559.1, 419.1]}
    with caplog.at_level(logging.INFO):
        cam = check_camera(parse_camera({"camera": old}, _Where("old.json")), _Where("old.json"))
    assert cam.valid_radius_px is None
    back, vs_undistort = round_trip_opencv(cam, image_grid(cam))
    assert back.max() < 1e-6 and vs_undistort.max() < 1e-6


@pytest.mark.parametrize("dist", [[-0.03, 0.01, 0, 0, 0], [0.1, -0.05, 1e-3, -5e-4, 0.02],
                                  [5.0, 2.0, 3e-4, -2e-4, 0.1, 5.4, 3.0, 0.5],
                                  [-0.1, 0.02, 1e-4, 2e-4, 0, 0, 0, 0, 1e-3, -1e-4, 2e-3, 1e-4,
                                   0.01, -0.02]])
def test_ordinary_lenses_unchanged(dist):
    """Lenses that inverted before: still the whole image, our rays equal cv2.undistortPoints'
    within 1e-9 (normalised) and project back within 1e-9 px."""
    cam = check_camera(Camera([[3333.3, 0, 1296], [0, 3333.3, 1024], [0, 0, 1]], dist, (2592, 2048)),
                       _Where("x"))
    assert cam.valid_radius_px is None
    px = image_grid(cam, 21)
    xy = cam.normalized_rays(px)
    assert np.abs(cam.project(np.column_stack([xy, np.ones(len(xy))])) - px).max() < 1e-9
    theirs = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist, None, None, None, TIGHT)
    assert np.abs(theirs.reshape(-1, 2) - xy).max() < 1e-9


def test_newton_never_returns_the_folded_branch():
    """r_d = r − 0.5 r³ (a fold at r = 0.816, r_d = 0.544): below the fold the monotone
    preimage; above it NaN (a pixel there has no preimage on the monotone branch)."""
    from kinematics.camera import undistort
    rd = np.array([0.1, 0.5, 0.54, 0.55, 0.7])
    x, y = undistort(rd, np.zeros(5), [-0.5, 0, 0, 0, 0])
    xd, _ = distort(x[:3], y[:3], [-0.5, 0, 0, 0, 0])
    assert np.abs(xd - rd[:3]).max() < 1e-12 and np.all(x[:3] < 0.8165)
    assert np.isnan(x[3:]).all()


# --- sortcal intrinsics on the real photos → calibrate and predict ---------------------------

def test_real_default_intrinsics_are_accepted_by_calibrate_and_predict(real_charuco_default, tmp_path):
    """Default `sortcal intrinsics` on the four photos: flagged (exit 3, 4 views …) but usable
    downstream; the session reader (calibrate's) and predict take its camera file as written."""
    assert real_charuco_default.code == 3
    block = real_charuco_default.camera()
    assert block["usable_downstream"] is True
    assert block["valid_radius_px"] == pytest.approx(block["coverage"]["radius_px"])   # 195 px
    path = tmp_path / "session.json"
    path.write_text(json.dumps(_session_with(block, [330.0, 250.0])))
    assert sortcal_main(["check", str(path)]) == 0
    path.write_text(json.dumps(_session_with(block, [5.0, 5.0])))      # the corner: extrapolated
    assert sortcal_main(["check", str(path)]) == 2
    rows = tmp_path / "s.csv"
    rows.write_text("id,encoder_seen,encoder_now,height,u,v\na,0,10,0,320,240\nb,0,10,0,400,300\n")
    assert sortcal_main(["predict", str(_calibration_with(block, tmp_path)), str(rows),
                         "-o", str(tmp_path / "p.csv")]) == 0


def test_inverse_shapes_and_a_nan_row():
    """Scalars give scalars, arrays keep their shape; a NaN row stays NaN and does not stop the
    others (the fixed point stopped every row at the first step when one row was NaN)."""
    from kinematics.camera import undistort
    lens = [-0.03, 0.01, 0, 0, 0]
    x, y = undistort(0.3, 0.2, lens)
    assert np.ndim(x) == 0 and np.ndim(y) == 0
    assert undistort(np.full((2, 3), 0.1), np.zeros((2, 3)), lens)[0].shape == (2, 3)
    with_nan = undistort(np.array([0.3, np.nan, 0.4]), np.array([0.2, 0.0, 0.1]), lens)[0]
    alone = undistort(np.array([0.3, 0.4]), np.array([0.2, 0.1]), lens)[0]
    assert np.isnan(with_nan[1]) and np.array_equal(with_nan[[0, 2]], alone)
    xd, _ = distort(alone, np.array([0.2, 0.1]) * 0 + undistort(np.array([0.3, 0.4]),
                                                                  np.array([0.2, 0.1]), lens)[1], lens)
    assert np.abs(xd - [0.3, 0.4]).max() < 1e-12
