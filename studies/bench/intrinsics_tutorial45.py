"""The published calibration's own recipe on the same four photos, with OpenCV 4.5.5's legacy
aruco functions (the opencv_contrib sample ``calibrate_camera_charuco.cpp``: detectMarkers →
calibrateCameraAruco → interpolateCornersCharuco through that camera → calibrateCameraCharuco,
flags 0). Our environment's OpenCV (5.x) no longer has these functions, so run it in a venv of
its own (numpy and OpenCV only; docs/bench-perception.md, "Camera intrinsics"):

    python3 -m venv /tmp/cv45 && /tmp/cv45/bin/pip install "numpy<2" \\
        "opencv-contrib-python-headless==4.5.5.64"
    /tmp/cv45/bin/python studies/bench/intrinsics_tutorial45.py

It imports nothing from sortcal (that venv has none of its dependencies).
"""
from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np

REAL_DIR = Path(__file__).resolve().parents[2] / "tests" / "data" / "charuco"
PUBLISHED_FX, PUBLISHED_FY = 452.51072219637672, 456.76707935146891
SIZE = (640, 480)


def sample_pipeline(cv2, images, refind=False, camera=True):
    """fx, fy, cx, cy, RMS of the sample's steps (``camera=False``: corners without a camera)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard_create(5, 7, 0.04, 0.02, d)
    params = cv2.aruco.DetectorParameters_create()
    corners, ids = [], []
    for im in images:
        c, i, rejected = cv2.aruco.detectMarkers(im, d, parameters=params)
        if refind:
            c, i, rejected, _ = cv2.aruco.refineDetectedMarkers(im, board, c, i, rejected)
        corners.append(c)
        ids.append(i)
    flat = [x for c in corners for x in c]
    _, K, dist, _, _ = cv2.aruco.calibrateCameraAruco(flat, np.concatenate(ids),
                                                      np.array([len(c) for c in corners]),
                                                      board, SIZE, None, None)
    ch_corners, ch_ids = [], []
    for im, c, i in zip(images, corners, ids, strict=True):
        kw = {"cameraMatrix": K, "distCoeffs": dist} if camera else {}
        _, cc, ci = cv2.aruco.interpolateCornersCharuco(c, i, im, board, **kw)
        ch_corners.append(cc)
        ch_ids.append(ci)
    rms, K2, _, _, _ = cv2.aruco.calibrateCameraCharuco(ch_corners, ch_ids, board, SIZE, None, None)
    return K2[0, 0], K2[1, 1], K2[0, 2], K2[1, 2], rms


def _line(label, r) -> str:
    return (f"| {label} | {r[0]:.2f} ({100 * (r[0] / PUBLISHED_FX - 1):+.2f}) | "
            f"{r[1]:.2f} ({100 * (r[1] / PUBLISHED_FY - 1):+.2f}) | {r[2]:.1f} | {r[3]:.1f} | {r[4]:.4f} |")


def main() -> int:
    import cv2
    if not hasattr(cv2.aruco, "interpolateCornersCharuco"):
        print(f"OpenCV {cv2.__version__} has no legacy aruco functions: run this with OpenCV 4.5.5 "
              "(see the module docstring)", file=sys.stderr)
        return 2
    images = [cv2.imread(str(p)) for p in sorted(REAL_DIR.glob("img_*.jpg"))]
    print(f"OpenCV {cv2.__version__}, images {', '.join(p.name for p in sorted(REAL_DIR.glob('img_*.jpg')))}")
    print("| variant | fx (Δ %) | fy (Δ %) | cx | cy | RMS px |\n|---|---|---|---|---|---|")
    print(_line("the sample (corners through the marker-corner camera)", sample_pipeline(cv2, images)))
    print(_line("corners without a camera (local homographies)", sample_pipeline(cv2, images, camera=False)))
    print(_line("the sample with its refind strategy (-rs)", sample_pipeline(cv2, images, refind=True)))
    for keep in itertools.combinations(range(len(images)), 3):
        print(_line(f"the sample on views {keep}", sample_pipeline(cv2, [images[i] for i in keep])))
    print(f"| published | {PUBLISHED_FX:.2f} | {PUBLISHED_FY:.2f} | 317.7 | 277.8 | 0.1823 |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
