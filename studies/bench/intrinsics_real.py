"""Field evidence on the corner refiner: real photographs, our corners against OpenCV's
(docs/benchmarks.md, issue 13 round 6).

    python -m studies.bench.intrinsics_real [--subset 4]

Sets: OpenCV's 13 chessboard photos of its stereo rig's left camera (``tests/data/chessboard``,
well conditioned), the 13 of its right camera (no single-camera calibration published: against
the stereo fit's M2, ``stereo_intrinsics.yml``) and the four ChArUco photos
(``tests/data/charuco``, ill conditioned). Corner sets per view:

* ``ours``: the default (the detector's corners refined by point symmetry);
* ``sb``: ``findChessboardCornersSB`` as it returns them (chessboard) or ``CharucoDetector``'s
  corners (ChArUco: its ``cornerSubPix``);
* ``subpix``: chessboard only, ``findChessboardCorners`` + ``cornerSubPix`` (11 × 11 window),
  the corners OpenCV's calibration sample (and so the published calibration) used;
* ``subpix7``: the same with a 7 × 7 window (15 px wide), which stays inside the squares of the
  far views (20–27 px; the 23 px wide 11 × 11 window reaches the neighbouring edges there);
* the largest distance of each set's corners from ours, and how many are > 0.5 px off.

Per set and corner set, model k3: fit RMS, leave-one-view-out RMS (each view's reprojection
with intrinsics fitted on the others: held-out, so better corners score lower), fx, fy, cx, cy
against the published calibration. Then every ``--subset``-view subset of the chessboard views:
how much f moves with the views (spread over subsets) against with the corners (the difference
between corner sets on the same subset). Last, the stereo sample's joint fit replayed on the 13
pairs with each corner set (:func:`stereo_replay`): what M2 is.
"""
from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np

from perception.boards import Board
from perception.intrinsics import Views, fit_model, leave_one_view_out

DATA = Path(__file__).resolve().parents[2] / "tests" / "data"
CHESS = Board("chessboard", (10, 7), 25.0)
CHARUCO = Board("charuco", (5, 7), 40.0, 20.0, "DICT_6X6_250")


def published(path: Path) -> np.ndarray:
    import cv2
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def stereo_m2(path: Path) -> np.ndarray:
    import cv2
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = fs.getNode("M2").mat()
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def subpix_corners(board: Board, image: np.ndarray, half_window: int = 11):
    import cv2
    ok, pts = cv2.findChessboardCorners(image, board.pattern_size,
                                        flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    pts = cv2.cornerSubPix(image, pts, (half_window, half_window), (-1, -1), crit)
    return np.asarray(pts, float).reshape(-1, 2), board.points_mm()


def corner_sets(board: Board, files: list) -> dict:
    import cv2
    sets = {"ours": [], "sb": []} if board.kind == "charuco" else \
        {"ours": [], "sb": [], "subpix": [], "subpix7": []}
    names, size = [], None
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        size = img.shape[::-1]
        found = {"ours": board.detect(img), "sb": board.detect(img, refine=False)}
        found = {k: (d.pixels, d.board_mm) for k, d in found.items() if len(d)}
        for name, half in (("subpix", 11), ("subpix7", 7)):
            sp = subpix_corners(board, img, half) if name in sets else None
            if sp is not None:
                found[name] = sp
        if set(found) != set(sets):
            print(f"  {f.name}: not found by {sorted(set(sets) - set(found))}; left out")
            continue
        names.append(f.name)
        for k in sets:
            sets[k].append(_same_order(found[k], found["ours"]))
    return {k: Views([p for p, _ in v], [b for _, b in v], names, size) for k, v in sets.items()}


def _same_order(det, ref):
    """``det``'s points in ``ref``'s order (the grid detectors may start at either end)."""
    pix, mm = det
    if len(pix) == len(ref[0]) and np.linalg.norm(pix[0] - ref[0][0]) > np.linalg.norm(pix[-1] - ref[0][0]):
        pix = pix[::-1]
    return pix, ref[1]


def row(name: str, views: Views, ref: np.ndarray, ours: Views) -> str:
    f = fit_model(views, "k3")
    off = np.concatenate([np.hypot(*(p - q).T) for p, q in zip(views.pixels, ours.pixels, strict=True)])
    leave_one_view_out(views, f)
    got = np.array([f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2]])
    rel = (got[:2] / ref[:2] - 1) * 100
    return (f"| {name} | {f.rms_px:.3f} | {f.lovo_rms_px:.3f} | {got[0]:.2f} ({rel[0]:+.2f} %) | "
            f"{got[1]:.2f} ({rel[1]:+.2f} %) | {got[2] - ref[2]:+.2f} | {got[3] - ref[3]:+.2f} | "
            f"{off.max():.2f} ({int(np.sum(off > 0.5))}) |")


def subsets(sets: dict, ref: np.ndarray, k: int) -> None:
    import cv2
    n = len(next(iter(sets.values())))
    combos = list(itertools.combinations(range(n), k))
    f = {m: np.full(len(combos), np.nan) for m in sets}
    for i, c in enumerate(combos):
        for m, v in sets.items():
            try:
                fit = fit_model(v.subset(c), "k3")
                f[m][i] = 0.5 * (fit.K[0, 0] + fit.K[1, 1])
            except cv2.error:
                pass
    f_ref = 0.5 * (ref[0] + ref[1])
    print(f"\n{len(combos)} subsets of {k} of the {n} chessboard views, f = (fx + fy)/2, k3:")
    print("| corners | median |f/f_pub − 1| | p90 | spread over subsets (sd) |")
    print("|---|---|---|---|")
    for m, v in f.items():
        e = np.abs(v / f_ref - 1) * 100
        print(f"| {m} | {np.nanmedian(e):.2f} % | {np.nanpercentile(e, 90):.2f} % | "
              f"{np.nanstd(v / f_ref) * 100:.2f} % |")
    for m in f:
        if m != "ours":
            d = (f["ours"] - f[m]) / f_ref * 100
            print(f"ours − {m} on the same subset: sd {np.nanstd(d):.2f} %, median |·| "
                  f"{np.nanmedian(np.abs(d)):.2f} %")
    ours = np.abs(f["ours"] / f_ref - 1)
    best = {m: np.nanmean(np.abs(f[m] / f_ref - 1) <= ours) for m in f if m != "ours"}
    print("share of subsets where the OpenCV corners are at least as close as ours: "
          + ", ".join(f"{m} {s:.0%}" for m, s in best.items()))


def stereo_replay(left: dict, right: dict) -> None:
    """``cv2.stereoCalibrate`` with ``samples/cpp/stereo_calib.cpp``'s flags (one focal length,
    fixed aspect, no tangential terms, rational model with k3..k5 fixed; started from
    ``initCameraMatrix2D``) on the pairs, per corner set, against M1 and M2."""
    import cv2
    flags = (cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_USE_INTRINSIC_GUESS
             | cv2.CALIB_SAME_FOCAL_LENGTH | cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_FIX_K3
             | cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5)
    print("\nthe stereo sample's fit replayed on the 13 pairs (published: f 534.80, M1 c 335.69 "
          "240.66, M2 c 334.56 242.05)\n| corners | RMS px | f | M1 cx, cy | M2 cx, cy |\n"
          "|---|---|---|---|---|")
    for m in left:
        if left[m].names != [n.replace("right", "left") for n in right[m].names]:
            print(f"| {m} | views differ | | | |")
            continue
        obj = [b.astype(np.float32) for b in left[m].board_mm]
        L = [p.astype(np.float32) for p in left[m].pixels]
        R = [(r if np.dot(r[-1] - r[0], q[-1] - q[0]) > 0 else r[::-1]).astype(np.float32)
             for q, r in zip(left[m].pixels, right[m].pixels, strict=True)]   # same board corner first
        size = left[m].image_size
        K1 = cv2.initCameraMatrix2D(obj, L, size, 1.0)
        K2 = cv2.initCameraMatrix2D(obj, R, size, 1.0)
        rms, A, _, B, *_ = cv2.stereoCalibrate(obj, L, R, K1, None, K2, None, size, flags=flags,
                                               criteria=crit)
        print(f"| {m} | {rms:.3f} | {A[0, 0]:.2f} | {A[0, 2]:.2f}, {A[1, 2]:.2f} | "
              f"{B[0, 2]:.2f}, {B[1, 2]:.2f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subset", type=int, default=4)
    args = ap.parse_args(argv)
    t0 = time.process_time()
    header = ("| corners | fit RMS px | LOVO RMS px | fx (vs published) | fy | cx − pub px | cy − pub px "
              "| max px from ours (> 0.5 px) |\n|---|---|---|---|---|---|---|---|")
    chess = corner_sets(CHESS, sorted((DATA / "chessboard").glob("left*.jpg")))
    ref = published(DATA / "chessboard" / "left_intrinsics.yml")
    print(f"chessboard, {len(chess['ours'])} views, published fx = fy {ref[0]:.2f}, k3 model\n{header}")
    for m, v in chess.items():
        print(row(m, v, ref, chess["ours"]))
    right = corner_sets(CHESS, sorted((DATA / "chessboard").glob("right[0-9]*.jpg")))
    ref_r = stereo_m2(DATA / "chessboard" / "stereo_intrinsics.yml")
    print(f"\nright camera, {len(right['ours'])} views, against the stereo fit's M2 (f {ref_r[0]:.2f}, "
          f"cx {ref_r[2]:.2f}, cy {ref_r[3]:.2f}), k3 model\n{header}")
    for m, v in right.items():
        print(row(m, v, ref_r, right["ours"]))
    charuco = corner_sets(CHARUCO, sorted((DATA / "charuco").glob("img_0*.jpg")))
    ref_c = published(DATA / "charuco" / "tutorial_camera_charuco.yml")
    print(f"\nChArUco, {len(charuco['ours'])} views, published fx {ref_c[0]:.2f}, k3 model\n{header}")
    for m, v in charuco.items():
        print(row(m, v, ref_c, charuco["ours"]))
    subsets(chess, ref, args.subset)
    stereo_replay(chess, right)
    print(f"\nCPU {time.process_time() - t0:.1f} s")


if __name__ == "__main__":
    main()
