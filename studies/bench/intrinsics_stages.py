"""Why ``sortcal intrinsics`` differs from the published calibration of the real ChArUco photos:
the pipeline compared stage by stage (docs/bench-perception.md, "Camera intrinsics").

    python -m studies.bench.intrinsics_stages [--seeds N]

1. real photos (img_00..03), OpenCV of this environment: ChArUco corner interpolation (local
   homographies, ours; or through a camera calibrated on the marker corners first, as the
   published aruco sample does), the corner refinement's stopping step (OpenCV's default
   0.1 px, or run to 0.001 px), and the calibration's termination (OpenCV's default 30
   iterations, or ours, 200 / 1e-12), all with the five coefficients free;
2. rendered ChArUco views with known truth (the real webcam's strong lens at the photos'
   square size, and a mild lens): does the refinement's stop, or a fixed sub-pixel window
   instead of OpenCV's adaptive one, change the corner error or the error of fx?

The published sample itself, run with OpenCV 4.5.5's legacy aruco functions, is
:mod:`studies.bench.intrinsics_tutorial45` (it needs that OpenCV in its own venv).
"""
from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from perception.boards import Board, render_view
from studies.bench.intrinsics import MILD, PUBLISHED, REAL_DIR, STRONG, board_poses

log = logging.getLogger(__name__)

BOARD = Board("charuco", (5, 7), 40.0, 20.0, "DICT_6X6_250")
OPENCV_LM = (3, 30, float(np.finfo(float).eps))      # cv2.calibrateCamera's default criteria
OUR_LM = (3, 200, 1e-12)                              # perception.intrinsics.fit_model
STOPS = {"0.1 px (OpenCV default)": (0.1, 30), "0.001 px": (0.001, 100)}
WINDOWS = (None, 3, 5, 7, 9)                          # None: OpenCV's adaptive window


def charuco_detector(stop_px: float, iterations: int, camera=None):
    import cv2
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMinAccuracy, dp.cornerRefinementMaxIterations = stop_px, iterations
    cp = cv2.aruco.CharucoParameters()
    if camera is not None:
        cp.cameraMatrix, cp.distCoeffs = camera
    return cv2.aruco.CharucoDetector(BOARD.charuco(), cp, dp)


def calibrate(obj, img, size, criteria=OUR_LM):
    import cv2
    rms, K, dist, _, _ = cv2.calibrateCamera([o.astype(np.float32) for o in obj],
                                             [i.astype(np.float32) for i in img], size, None, None,
                                             flags=0, criteria=criteria)
    return K, np.ravel(dist), rms


def _detect(detector, images, markers=None):
    obj, img, found = [], [], []
    allp = BOARD.points_mm()
    for k, im in enumerate(images):
        if markers is None:
            c, ids, mc, mids = detector.detectBoard(im)
        else:
            c, ids, mc, mids = detector.detectBoard(im, markerCorners=markers[k][0],
                                                    markerIds=markers[k][1])
        ids = np.asarray(ids).ravel()
        obj.append(allp[ids])
        img.append(np.asarray(c, float).reshape(-1, 2))
        found.append((mc, mids))
    return obj, img, found


def marker_camera(markers, size):
    """The camera from the marker corners alone (the published sample's calibrateCameraAruco)."""
    cb = BOARD.charuco()
    op, bids = cb.getObjPoints(), list(np.ravel(cb.getIds()))
    obj = [np.concatenate([np.asarray(op[bids.index(int(m))]).reshape(4, 3) for m in np.ravel(ids)])
           for _, ids in markers]
    img = [np.concatenate([np.asarray(c).reshape(4, 2) for c in mc]) for mc, _ in markers]
    return calibrate(obj, img, size, OPENCV_LM)


def _row(label, K, dist, rms) -> str:
    return (f"| {label} | {K[0, 0]:.2f} ({100 * (K[0, 0] / PUBLISHED['fx'] - 1):+.2f}) | "
            f"{K[1, 1]:.2f} ({100 * (K[1, 1] / PUBLISHED['fy'] - 1):+.2f}) | "
            f"{K[0, 2] - PUBLISHED['cx']:+.1f} | {K[1, 2] - PUBLISHED['cy']:+.1f} | {dist[4]:.2f} | "
            f"{rms:.4f} |")


def real_stages() -> list[str]:
    import cv2
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(REAL_DIR.glob("img_*.jpg"))]
    size = images[0].shape[::-1]
    rows = ["| corners (interpolation, refinement stop) | calibration | fx (Δ %) | fy (Δ %) | "
            "Δcx px | Δcy px | k3 | RMS px |", "|---" * 8 + "|"]
    out = {}
    for stop, (acc, it) in STOPS.items():
        obj, img, markers = _detect(charuco_detector(acc, it), images)
        out[("local", stop)] = img
        for lm_label, lm in (("OpenCV default 30 it.", OPENCV_LM), ("200 it. / 1e-12 (ours)", OUR_LM)):
            rows.append(_row(f"local homographies (ours), {stop} | {lm_label}",
                             *calibrate(obj, img, size, lm)))
        cam = marker_camera(markers, size)[:2]
        obj2, img2, _ = _detect(charuco_detector(acc, it, cam), images, markers)
        out[("marker camera", stop)] = img2
        rows.append(_row(f"through the marker-corner camera (published sample), {stop} | "
                         "200 it. / 1e-12", *calibrate(obj2, img2, size)))
    K, dist, rms = marker_camera(markers, size)
    rows.append(_row("marker corners only (the sample's first step) | OpenCV default", K, dist, rms))
    rows.append(f"| published (opencv_contrib 4.6 samples/tutorial_camera_charuco.yml) | | "
                f"{PUBLISHED['fx']:.2f} | {PUBLISHED['fy']:.2f} | 0 | 0 | 2.95 | 0.1823 |")
    notes = []
    for stop in STOPS:
        d = np.concatenate([np.linalg.norm(a - b, axis=1) for a, b in
                            zip(out[("local", stop)], out[("marker camera", stop)], strict=True)])
        notes.append(f"refinement stop {stop}: the two interpolations give corners {d.mean():.4f} px "
                     f"apart on average (max {d.max():.4f})")
    return rows + [""] + notes


def rendered_refinement(lens_name: str, seeds: int, depth_mm) -> list[str]:
    """Corner and fx errors on rendered views for each refinement stop and window."""
    import cv2
    lens = {"strong": STRONG, "mild": MILD}[lens_name]
    allp = BOARD.points_mm()
    variants = [(stop, None) for stop in STOPS] + [("0.001 px", w) for w in WINDOWS if w]
    errs = {v: [] for v in variants}
    fx = {v: [] for v in variants}
    detectors = {stop: charuco_detector(*STOPS[stop]) for stop in STOPS}
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        views = {v: ([], []) for v in variants}
        for rvec, tvec in board_poses(BOARD, lens, 8, rng, depth_mm=depth_mm):
            img = render_view(BOARD, lens, rvec, tvec, supersample=2)
            img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
            for (stop, win) in variants:
                c, ids, _, _ = detectors[stop].detectBoard(img)
                if ids is None or len(ids) < 6:
                    continue
                ids = np.ravel(ids)
                c = np.asarray(c, np.float32).reshape(-1, 1, 2)
                if win:
                    c = cv2.cornerSubPix(img, c, (win, win), (-1, -1), (3, 100, 1e-3))
                c = c.reshape(-1, 2).astype(float)
                truth = cv2.projectPoints(allp[ids], rvec, tvec, lens.K, lens.dist)[0].reshape(-1, 2)
                e = np.linalg.norm(c - truth, axis=1)
                ok = e < 2.0      # a corner the detector mismatched
                errs[(stop, win)].append(e[ok])
                views[(stop, win)][0].append(allp[ids][ok])
                views[(stop, win)][1].append(c[ok])
        for v, (o, i) in views.items():
            fx[v].append(calibrate(o, i, lens.image_size)[0][0, 0] - lens.K[0, 0])
    rows = [f"{lens_name} lens, {seeds} seeds × 8 views, board at {depth_mm[0]:.0f}–{depth_mm[1]:.0f} mm:",
            "| refinement stop | window | corner error mean / p95 px | fx error mean / RMS px |",
            "|---" * 4 + "|"]
    for (stop, win) in variants:
        e, f = np.concatenate(errs[(stop, win)]), np.array(fx[(stop, win)])
        rows.append(f"| {stop} | {'adaptive (OpenCV)' if win is None else f'{win} px fixed'} | "
                    f"{e.mean():.4f} / {np.percentile(e, 95):.4f} | "
                    f"{f.mean():+.2f} / {np.sqrt(np.mean(f ** 2)):.2f} |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args(argv)
    t0 = time.time()
    print("\n".join(real_stages()))
    print()
    # the photos' squares are 46-64 px wide: the strong lens at 300-360 mm gives the same
    print("\n".join(rendered_refinement("strong", args.seeds, (300.0, 360.0))))
    print()
    print("\n".join(rendered_refinement("mild", args.seeds, (380.0, 460.0))))
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
