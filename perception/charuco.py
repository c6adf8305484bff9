"""Camera intrinsics from ChArUco images (OpenCV's ChArUco detector and ``calibrateCamera``).

Pipeline: :func:`detect_charuco` per image (``CharucoDetector.detectBoard`` → corners (N, 2)
px and ids (N,)) → :func:`calibrate_intrinsics` (``matchImagePoints`` →
``calibrateCameraExtended``) → :class:`IntrinsicsResult` with the reprojection error and
per-parameter standard deviations; :meth:`IntrinsicsResult.camera_block` is the docs/spec.md §3
``camera`` block.

This is the fixed-model path used by the rendered-view benchmark. For real cameras use
``sortcal intrinsics`` (:mod:`perception.intrinsics`): it chooses the distortion model from the
views, scales the uncertainty and refuses or warns — with ``fix_k3=True`` a strongly distorting
lens gives a focal length 22 % low at the same RMS (issue 13).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.camera import Camera

DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares`` (columns, rows), square and marker side in mm.

    The default (11×8 squares of 35 mm, 385×280 mm) fills about half of the docs/spec.md §7 camera's
    field at 900 mm. Board frame: origin at the board's top-left outer corner, x along the
    columns, y along the rows, z into the board (OpenCV's ``CharucoBoard`` convention).
    """

    squares: tuple[int, int] = (11, 8)
    square_mm: float = 35.0
    marker_mm: float = 26.0
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.squares[0] * self.square_mm, self.squares[1] * self.square_mm

    def make(self):
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(self.squares, self.square_mm, self.marker_mm, d)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def corners_board_mm(self) -> np.ndarray:
        """Chessboard (inner) corners in the board frame, (N, 3) mm; index = ChArUco id."""
        return np.asarray(self.make().getChessboardCorners(), float).reshape(-1, 3)


@dataclass
class CharucoDetection:
    corners_px: np.ndarray   # (N, 2) sub-pixel corner positions
    ids: np.ndarray          # (N,) ChArUco corner ids


def detect_charuco(image: np.ndarray, board: BoardSpec, detector=None) -> CharucoDetection:
    """Detect ChArUco corners in a greyscale image (H, W) uint8. ``detector`` may be a reused
    ``cv2.aruco.CharucoDetector`` for ``board``. Returns empty arrays if nothing is found."""
    if detector is None:
        detector = make_detector(board)
    corners, ids, _, _ = detector.detectBoard(image)
    if corners is None or ids is None or len(ids) == 0:
        return CharucoDetection(np.zeros((0, 2)), np.zeros(0, int))
    return CharucoDetection(np.asarray(corners, float).reshape(-1, 2),
                            np.asarray(ids, int).ravel())


def make_detector(board: BoardSpec):
    import cv2
    params = cv2.aruco.CharucoParameters()
    return cv2.aruco.CharucoDetector(board.make(), params)


@dataclass
class IntrinsicsResult:
    camera: Camera
    rms_px: float                     # overall RMS reprojection error
    per_view_rms_px: np.ndarray       # (n_views,)
    std: dict[str, float]             # 1-σ of fx, fy, cx, cy (px), k1, k2, p1, p2, k3
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    n_views: int
    n_corners: int

    def camera_block(self) -> dict:
        """docs/spec.md §3 ``camera`` block, plus ``reprojection_rms_px``, ``std`` and ``views`` keys
        (extra keys are kept and ignored by readers, docs/spec.md §3)."""
        return self.camera.to_block(reprojection_rms_px=float(self.rms_px),
                                    std={k: float(v) for k, v in self.std.items()},
                                    views=int(self.n_views), corners=int(self.n_corners))

    def write_camera_block(self, path) -> None:
        """Write ``{"camera": camera_block()}`` as JSON, atomically (a session fragment)."""
        from calib.atomic import write_json_atomic
        write_json_atomic(path, {"camera": self.camera_block()})


def calibrate_intrinsics(detections: list[CharucoDetection], board: BoardSpec,
                         image_size: tuple[int, int], *, min_corners: int = 8,
                         fix_k3: bool = True) -> IntrinsicsResult:
    """Calibrate K and dist = [k1, k2, p1, p2, k3] from several views.

    Views with fewer than ``min_corners`` corners are skipped; at least 3 usable views are
    needed. With ``fix_k3`` (default) k3 is held at 0: a 16 mm lens does not need it, and
    freeing it trades focal-length accuracy for a parameter the data barely constrain.
    Standard deviations come from OpenCV's ``calibrateCameraExtended`` (Jacobian-based,
    scaled by the residual variance).
    """
    import cv2
    cv_board = board.make()
    obj_pts, img_pts = [], []
    for det in detections:
        if len(det.ids) < min_corners:
            continue
        obj, img = cv_board.matchImagePoints(det.corners_px.reshape(-1, 1, 2).astype(np.float32),
                                             det.ids.reshape(-1, 1).astype(np.int32))
        if obj is None or len(obj) < min_corners:
            continue
        obj_pts.append(obj.astype(np.float32))
        img_pts.append(img.astype(np.float32))
    if len(obj_pts) < 3:
        raise ValueError(f"need ≥ 3 views with ≥ {min_corners} corners, got {len(obj_pts)}")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    w, h = image_size
    K0 = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], float)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj_pts, img_pts, (w, h), K0, np.zeros(5), flags=flags, criteria=crit)
    std_in = np.asarray(std_in, float).ravel()
    names = ("fx", "fy", "cx", "cy") + DIST_NAMES
    std = {n: float(s) for n, s in zip(names, std_in, strict=False)}
    return IntrinsicsResult(Camera(K, np.asarray(dist, float).ravel()[:5], (w, h)), float(rms),
                            np.asarray(per_view, float).ravel(), std,
                            [r.ravel() for r in rvecs], [t.ravel() for t in tvecs],
                            len(obj_pts), int(sum(len(o) for o in obj_pts)))
