"""Calibration boards: ChArUco, chessboard, symmetric and asymmetric circle grids (docs/spec.md §13).

A :class:`Board` knows its points in the board frame (mm; x along the columns, y along the rows,
z = 0 on the board) and detects them in a greyscale image with OpenCV's detectors:

* ``charuco``: ``CharucoDetector.detectBoard``, then each corner refined by point symmetry
  (:func:`perception.corners.refine_symmetric`, a disc inside the margin between square and
  marker; the detector's own ``cornerSubPix`` corners are 0.05–0.07 px off on rendered truth);
  ``squares`` = (columns, rows) of squares; ``marker_mm`` and ``dictionary`` needed;
* ``chessboard``: ``findChessboardCornersSB`` (the classic ``findChessboardCorners`` when it
  misses), then the same point-symmetry refinement (a disc
  of half a square; ``findChessboardCornersSB``'s corners are 0.06–0.07 px off on rendered
  truth); ``squares`` = (columns, rows) of squares, so (columns − 1) × (rows − 1) inner corners;
* ``circles``: ``findCirclesGrid`` symmetric; ``squares`` = circles per row and rows,
  ``square_mm`` = centre spacing;
* ``acircles``: ``findCirclesGrid`` asymmetric; ``squares`` = circles per row and rows,
  ``square_mm`` = the spacing between neighbouring rows and between a circle and the next one in
  the same row divided by 2 (OpenCV's sample convention: x = (2j + i mod 2)·s, y = i·s).

:func:`render_view` draws a board as a camera with known intrinsics sees it (for tests and
benchmarks with exact truth).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from perception import BOARD_KINDS as KINDS
from perception import MAX_SQUARES

log = logging.getLogger(__name__)

SMALL_MARKER_PX = 20.0   # ChArUco markers seen smaller: detected again on an image enlarged ×2
MIN_IMAGE_SIDE_PX = 32   # no board of ≥ 3 × 3 squares reads in fewer (≈ 10 px a square); OpenCV's
                         # chessboard and blob detectors raise below 15 px a side


@dataclass(frozen=True)
class Detection:
    """Points found in one image: pixels (N,2) and their board-frame coordinates (N,3) mm."""

    pixels: np.ndarray
    board_mm: np.ndarray
    refused: str = ""        # why points a detector returned were not used (empty otherwise)

    def __len__(self) -> int:
        return len(self.pixels)


@dataclass(frozen=True)
class Board:
    kind: str
    squares: tuple[int, int]
    square_mm: float
    marker_mm: float | None = None
    dictionary: str = "DICT_6X6_250"
    legacy_pattern: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"board must be one of {', '.join(KINDS)}, got {self.kind!r}")
        c, r = (int(v) for v in self.squares)
        if not (2 <= c <= MAX_SQUARES and 2 <= r <= MAX_SQUARES):
            raise ValueError(f"a board has 2 to {MAX_SQUARES} squares or circles per side, "
                             f"got {c} × {r}")
        if not self.square_mm > 0:
            raise ValueError(f"square size must be > 0 mm, got {self.square_mm}")
        if self.kind == "charuco" and not (self.marker_mm and 0 < self.marker_mm < self.square_mm):
            raise ValueError("a ChArUco board needs --marker-mm between 0 and the square size")
        object.__setattr__(self, "squares", (c, r))

    # --- geometry ---------------------------------------------------------------------------
    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's pattern size (points per row, rows) for the grid detectors."""
        c, r = self.squares
        return (c - 1, r - 1) if self.kind == "chessboard" else (c, r)

    def points_mm(self) -> np.ndarray:
        """All board points (N,3) mm in the detector's order."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), float).reshape(-1, 3)
        n, m = self.pattern_size
        j, i = np.meshgrid(np.arange(n), np.arange(m))
        s = self.square_mm
        if self.kind == "chessboard":
            x, y = (j + 1) * s, (i + 1) * s      # inner corners, origin at the outer corner
        elif self.kind == "circles":
            x, y = (j + 1) * s, (i + 1) * s      # a margin of one spacing
        else:
            x, y = (2 * j + i % 2 + 1) * s, (i + 1) * s
        return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])

    def size_mm(self) -> tuple[float, float]:
        """Printed extent (width, height) mm, margins included."""
        if self.kind in ("charuco", "chessboard"):
            return self.squares[0] * self.square_mm, self.squares[1] * self.square_mm
        p = self.points_mm()
        return float(p[:, 0].max() + self.square_mm), float(p[:, 1].max() + self.square_mm)

    def circle_radius_mm(self) -> float:
        return 0.3 * self.square_mm if self.kind == "circles" else 0.4 * self.square_mm

    def charuco(self):
        import cv2
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(self.squares, self.square_mm, self.marker_mm, d)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    # --- detection ----------------------------------------------------------------------------
    def detect(self, image: np.ndarray, refine: bool = True) -> Detection:
        """Board points in a greyscale uint8 image; an empty Detection when the board is not found.
        ``refine=False``: ChArUco and chessboard corners as OpenCV's detectors give them (for
        comparisons). A ChArUco board or circle grid printed white on black (their detectors
        read dark markers and dots only) is found on the inverted image when the image itself
        shows none: the points are the same (a chessboard's detector takes either polarity)."""
        det = self._detect(image, refine)
        if len(det) or self.kind == "chessboard":
            return det
        inverted = self._detect(255 - np.asarray(image, np.uint8), refine)
        if len(inverted):
            log.info("%s board found printed white on black (on the inverted image)", self.kind)
        return inverted

    def _detect(self, image: np.ndarray, refine: bool) -> Detection:
        import cv2
        empty = Detection(np.zeros((0, 2)), np.zeros((0, 3)))
        if min(image.shape[:2]) < MIN_IMAGE_SIDE_PX:
            return Detection(empty.pixels, empty.board_mm, f"an image of {image.shape[1]} × "
                             f"{image.shape[0]} px is too small to show a board")
        if self.kind == "charuco":
            return self._detect_charuco(image, refine) or empty
        if self.kind == "chessboard":
            ok, pts = _find_chessboard(image, self.pattern_size)
        else:
            flags = cv2.CALIB_CB_SYMMETRIC_GRID if self.kind == "circles" else cv2.CALIB_CB_ASYMMETRIC_GRID
            ok, pts = cv2.findCirclesGrid(image, self.pattern_size, flags=flags,
                                          blobDetector=_blob_detector(image.shape))
        if not ok or pts is None:
            return empty
        pixels, board_mm = np.asarray(pts, float).reshape(-1, 2), self.points_mm()
        uneven = uneven_grid(pixels, self.pattern_size, staggered=self.kind == "acircles")
        if uneven:
            return Detection(empty.pixels, empty.board_mm, f"the points the detector returned are "
                             f"no grid ({uneven}): a misread")
        if refine and self.kind == "chessboard":
            from perception.corners import local_scale_px_per_mm, refine_symmetric
            radius = 0.5 * self.square_mm * local_scale_px_per_mm(pixels, board_mm)
            pixels, _ = refine_symmetric(image, pixels, radius)
        return Detection(pixels, board_mm)

    def _detect_charuco(self, image, refine: bool):
        corners, ids = self._charuco_corners(image)
        if corners is None:
            return None
        pixels, board_mm = corners, self.points_mm()[ids]
        if refine:
            from perception.corners import charuco_radius_px, refine_symmetric
            radius = charuco_radius_px(pixels, board_mm, self.square_mm, self.marker_mm)
            pixels, refined = refine_symmetric(image, pixels, radius)
            if not refined.all():
                log.info("charuco: %d of %d corners kept the detector's position",
                         int((~refined).sum()), len(refined))
        return Detection(pixels, board_mm)

    def marker_sides_px(self, image: np.ndarray) -> np.ndarray:
        """ChArUco: the side (px, mean of four) of each marker the ArUco detector reads."""
        import cv2
        detector = cv2.aruco.ArucoDetector(self.charuco().getDictionary())
        markers, ids, _ = detector.detectMarkers(image)
        if ids is None:
            return np.zeros(0)
        quads = np.asarray(markers, float).reshape(-1, 4, 2)
        return np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2).mean(axis=1)

    def _charuco_corners(self, image):
        """(corners (N,2) px, ids (N,)) from ``CharucoDetector``, or (None, None). When it misses
        corners and the markers it saw are small (median side under :data:`SMALL_MARKER_PX`, or
        none), the detection is repeated on a copy enlarged ×2 and the one with more corners
        kept: its 6 × 6 markers' cells are then 1.5 px, too few for the marker decoder
        (OpenCV's ChArUco photos halved: 4–10 of 24 corners → 13–22)."""
        import cv2
        detector = cv2.aruco.CharucoDetector(self.charuco())
        corners, ids, markers, _ = detector.detectBoard(image)
        n = 0 if ids is None else len(ids)
        total = (self.squares[0] - 1) * (self.squares[1] - 1)
        if n < total and _median_side_px(markers) < SMALL_MARKER_PX:
            big = cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
            c2, i2, _, _ = detector.detectBoard(big)
            if i2 is not None and len(i2) > n:
                corners, ids, n = (np.asarray(c2, float) + 0.5) / 2 - 0.5, i2, len(i2)
        if corners is None or n == 0:
            return None, None
        return np.asarray(corners, float).reshape(-1, 2), np.asarray(ids, int).ravel()

    # --- drawing ------------------------------------------------------------------------------
    def draw(self, px_per_mm: float) -> np.ndarray:
        """The printed board as a uint8 image at ``px_per_mm`` (pixel centres at (i + 0.5)/px_per_mm)."""
        import cv2
        w_mm, h_mm = self.size_mm()
        W, H = int(round(w_mm * px_per_mm)), int(round(h_mm * px_per_mm))
        if self.kind == "charuco":
            return self.charuco().generateImage((W, H), marginSize=0, borderBits=1)
        if self.kind == "chessboard":
            yy, xx = np.mgrid[0:H, 0:W]
            sq = self.square_mm * px_per_mm
            return np.where(((xx + 0.5) // sq + (yy + 0.5) // sq) % 2 == 0, 0, 255).astype(np.uint8)
        img = np.full((H, W), 255, np.uint8)
        shift = 4
        for x, y, _ in self.points_mm():
            c = (int(round(x * px_per_mm * 16 - 8)), int(round(y * px_per_mm * 16 - 8)))
            r = int(round(self.circle_radius_mm() * px_per_mm * 16))
            cv2.circle(img, c, r, 0, -1, lineType=cv2.LINE_AA, shift=shift)
        return img


MAX_SPACING_RATIO = 1.6   # neighbouring spacings of a grid's points along a row or column


def uneven_grid(pixels: np.ndarray, pattern_size, staggered: bool = False) -> str | None:
    """Why the points a grid detector returned are not the image of a grid (None when they are
    one): two neighbouring spacings along a row or column differ by more than
    :data:`MAX_SPACING_RATIO` ×. Perspective and lens change the spacing gradually (≤ 1.2 ×
    between neighbours at 0.8 rad of tilt); ``findChessboardCornersSB`` on a 4 × 4 board was
    seen returning a 3 × 3 "grid" spaced 123 px then 58 px (round 10). ``staggered``: an
    asymmetric grid, whose rows alternate in x: its columns are compared every other row."""
    n, m = pattern_size
    grid = pixels.reshape(m, n, 2)
    lines = [(grid, 1, "a row")] + ([(grid[0::2], 0, "a column"), (grid[1::2], 0, "a column")]
                                    if staggered else [(grid, 0, "a column")])
    for g, axis, what in lines:
        gaps = np.linalg.norm(np.diff(g, axis=axis), axis=2)
        a, b = (gaps[:, :-1], gaps[:, 1:]) if axis == 1 else (gaps[:-1], gaps[1:])
        if a.size == 0:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.maximum(a / b, b / a)
        if not np.all(ratio <= MAX_SPACING_RATIO):
            k = np.unravel_index(np.nanargmax(np.where(np.isfinite(ratio), ratio, np.inf)), ratio.shape)
            return (f"neighbouring points of {what} {a[k]:.1f} and {b[k]:.1f} px apart, more than "
                    f"{MAX_SPACING_RATIO:g} × different")
    return None


def _find_chessboard(image: np.ndarray, pattern_size):
    """(found, corners) of a chessboard: ``findChessboardCornersSB`` (with its image
    normalisation), then the classic ``findChessboardCorners`` (adaptive threshold) when it
    misses. On the real photos of tests/data/chessboard the first misses one saved again as JPEG
    and some brightened ×2 or ×3 that the second finds; the corners are refined by point
    symmetry afterwards whichever found them. (``findChessboardCornersSB`` without the
    normalisation was tried as well: given the wrong --squares it returns points of no grid,
    5–20 px off any homography, on 4 of those 13 photos.)"""
    import cv2
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, pts = cv2.findChessboardCornersSB(image, pattern_size, flags=flags)
    if ok and pts is not None:
        return ok, pts
    return cv2.findChessboardCorners(image, pattern_size,
                                     flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)


def _median_side_px(markers) -> float:
    """Median side (px) of the detected ArUco markers (0 when there are none)."""
    if markers is None or len(markers) == 0:
        return 0.0
    quads = np.asarray(markers, float).reshape(-1, 4, 2)
    return float(np.median(np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2)))


def _blob_detector(shape):
    """A blob detector for circle grids whose dots may be large in the image."""
    import cv2
    p = cv2.SimpleBlobDetector_Params()
    p.minArea = 10
    p.maxArea = float(shape[0] * shape[1]) / 20
    p.filterByConvexity = False
    p.minCircularity = 0.5
    return cv2.SimpleBlobDetector_create(p)


_RAYS: dict = {}


def _ray_grid(camera, k: int, lens=None) -> np.ndarray:
    """Camera-frame rays (N,3) of k×k sample points per pixel, row-major (cached per camera
    and ``lens``: (u, v) → normalised (x, y), default the camera's own inverse)."""
    from kinematics.camera import pixels_to_normalized
    key = (camera.K.tobytes(), camera.dist.tobytes(), camera.image_size, k, lens)
    if key not in _RAYS:
        w, h = camera.image_size
        offsets = (np.arange(k) + 0.5) / k - 0.5
        uu, vv = np.meshgrid(np.arange(w * k) // k + np.tile(offsets, w),
                             np.arange(h * k) // k + np.tile(offsets, h))
        x, y = (lens or (lambda u, v: pixels_to_normalized(u, v, camera.K, camera.dist)))(
            uu.ravel(), vv.ravel())
        _RAYS.clear()
        _RAYS[key] = np.column_stack([x, y, np.ones_like(x)])
    return _RAYS[key]


def render_view(board: Board, camera, rvec, tvec, px_per_mm: float = 8.0,
                background: int = 128, supersample: int = 3, lens=None) -> np.ndarray:
    """What ``camera`` (kinematics.camera.Camera, any distortion) sees of ``board`` at pose
    (rvec, tvec) (board → camera, OpenCV convention): the rays of ``supersample``² points per
    image pixel are intersected with the board plane, the printed board is sampled there
    (bilinear) and the samples averaged, so the truth is exact up to the print's resolution.
    ``lens``: a projection outside OpenCV's model (e.g. a fisheye), given as its inverse
    (u, v) px → normalised (x, y); the camera's K and dist are then only its image size's
    companions."""
    import cv2
    w, h = camera.image_size
    k = int(supersample)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    t = np.asarray(tvec, float).ravel()
    rays = _ray_grid(camera, k, lens) @ R                               # ray directions in the board frame
    origin = -R.T @ t                                             # camera centre in the board frame
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -origin[2] / rays[:, 2]
    pb = origin + s[:, None] * rays
    map_x = (pb[:, 0] * px_per_mm - 0.5).reshape(h * k, w * k).astype(np.float32)
    map_y = (pb[:, 1] * px_per_mm - 0.5).reshape(h * k, w * k).astype(np.float32)
    map_x[~(s > 0).reshape(h * k, w * k)] = -1e6
    fine = cv2.remap(board.draw(px_per_mm), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    return cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA)
