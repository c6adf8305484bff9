"""The real photos as users shoot them: turned, scaled, cropped, recompressed, EXIF-tagged,
and ChArUco photos at half size. The intrinsics must transform as the pixels do (within a
fraction of their σ), or the photo be refused naming it and why. Detections are reused and
only the k3 model is fitted, to keep this short."""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.boards import Board
from perception.intrinsics import covariance, detect_views, fit_model

DATA = Path(__file__).parent / "data"
CHESS = sorted((DATA / "chessboard").glob("left*.jpg"))[::2]         # 7 of the 13 views
BOARD = Board("chessboard", (10, 7), 25.0)
CHARUCO = Board("charuco", (5, 7), 40.0, 20.0, "DICT_6X6_250")
W, H = 640, 480


def _grey(p: Path) -> np.ndarray:
    return cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)


def _jpeg40(g):
    return cv2.imdecode(cv2.imencode(".jpg", g, [cv2.IMWRITE_JPEG_QUALITY, 40])[1], cv2.IMREAD_GRAYSCALE)


def _fit(images):
    views = detect_views(BOARD, images)
    assert len(views) == len(images), views.names
    f = fit_model(views, "k3")
    f.cov = covariance(f, views)
    return np.array([f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2]]), np.sqrt(np.diag(f.cov)[:4])


@pytest.fixture(scope="module")
def plain():
    return _fit([(p.name, _grey(p)) for p in CHESS])


# name: (image transform, what it does to (fx, fy, cx, cy), tolerance in σ of the plain fit)
TRANSFORMS = {
    "turned 90°": (lambda g: cv2.rotate(g, cv2.ROTATE_90_CLOCKWISE),
                   lambda k: [k[1], k[0], H - 1 - k[3], k[2]], 0.05),
    "turned 180°": (lambda g: cv2.rotate(g, cv2.ROTATE_180),
                    lambda k: [k[0], k[1], W - 1 - k[2], H - 1 - k[3]], 0.05),
    "cropped off-centre": (lambda g: g[40:H - 20, 60:W - 10],
                           lambda k: [k[0], k[1], k[2] - 60, k[3] - 40], 0.2),
    "JPEG quality 40": (_jpeg40, lambda k: k, 0.5),
    "doubled": (lambda g: cv2.resize(g, (2 * W, 2 * H), interpolation=cv2.INTER_CUBIC),
                lambda k: [2 * k[0], 2 * k[1], 2 * k[2] + 0.5, 2 * k[3] + 0.5], 0.3),
}


@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_intrinsics_transform_with_the_photos(plain, name):
    """Measured (7 views, k3; σ of the plain fit, Jacobian: 0.5–0.6 px, doubled for the doubled
    photos): turned within 0.005 σ, cropped 0.09 σ, JPEG 40 0.13 σ, doubled 0.17 σ (a slip of
    the pixel-centre convention, 0.5 px there, would be 0.5 σ)."""
    image, mapping, tol = TRANSFORMS[name]
    k, sigma = plain
    got, _ = _fit([(p.name, image(_grey(p))) for p in CHESS])
    want = np.asarray(mapping(k))
    scale = 2.0 if name == "doubled" else 1.0
    assert np.all(np.abs(got - want) < tol * sigma * scale), (got, want, sigma)


def _exif_oriented(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 EXIF block holding only the Orientation tag (0x0112)."""
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + b"II*\x00" + struct.pack("<I", 8) + ifd
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_exif_orientation_is_ignored_the_sensor_frame_is_calibrated(tmp_path):
    """A photo tagged 'turned 90°' (EXIF orientation 6) is read in the sensor's pixel frame,
    as the camera delivers frames to the runtime: OpenCV's grey reader would turn it to 480 ×
    640 (checked here), which would mix sizes with untagged photos of the same camera."""
    from perception.cli.intrinsics import read_board_image
    tagged = tmp_path / "tagged.jpg"
    tagged.write_bytes(_exif_oriented(CHESS[0].read_bytes(), 6))
    assert cv2.imread(str(tagged), cv2.IMREAD_GRAYSCALE).shape == (W, H)
    assert np.array_equal(read_board_image(str(tagged)), _grey(CHESS[0]))


def test_charuco_photos_at_half_size_are_found():
    """OpenCV's ChArUco photos halved (320 × 240; markers 12 px, 1.5 px per marker cell):
    the base detector found 4–10 of the 24 corners (2 of 4 views usable); detected again ×2 it
    finds 13–22, within 0.1 px of the full-size corners halved (measured median 0.02–0.05)."""
    for p in sorted((DATA / "charuco").glob("img_0*.jpg")):
        g = _grey(p)
        full = CHARUCO.detect(g)
        half = CHARUCO.detect(cv2.resize(g, (W // 2, H // 2), interpolation=cv2.INTER_AREA))
        assert len(half) >= 13, (p.name, len(half))
        ref = dict(zip(map(tuple, full.board_mm.tolist()), (full.pixels + 0.5) / 2 - 0.5, strict=True))
        err = [np.hypot(*(q - ref[m])) for m, q in zip(map(tuple, half.board_mm.tolist()), half.pixels,
                                                        strict=True)]
        assert np.median(err) < 0.1 and max(err) < 0.2, (p.name, err)


def test_charuco_photos_too_small_say_so(caplog):
    """At a third of the size (213 × 160) the markers are 7–8 px: the views the detector cannot
    use are named with their marker size and what to do."""
    from perception.intrinsics import detect_views
    g = cv2.resize(_grey(DATA / "charuco" / "img_02.jpg"), (213, 160), interpolation=cv2.INTER_AREA)
    views = detect_views(CHARUCO, [("third.png", g)])
    said = " ".join(r.getMessage() for r in caplog.records)
    assert len(views) == 0 and "third.png: board not found" in said
    assert "its markers are small: 8 px per side" in said and "photograph the board larger" in said
