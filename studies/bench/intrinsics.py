"""Benchmarks of ``sortcal intrinsics`` on rendered boards with known intrinsics and on the real
ChArUco photos (docs/bench-perception.md, "Camera intrinsics").

    python -m studies.bench.intrinsics [--trials N] [--views N]

Rendered views: :func:`perception.boards.render_view` through a camera with known K and
distortion, poses spread over a 3 × 3 grid of the image with random tilts, Gaussian pixel noise.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from kinematics.camera import Camera
from perception.boards import Board, render_view
from perception.intrinsics import Views, calibrate_views

log = logging.getLogger(__name__)

REAL_DIR = Path(__file__).resolve().parents[2] / "tests" / "data" / "charuco"
PUBLISHED = {"fx": 452.51072219637672, "fy": 456.76707935146891,
             "cx": 317.70297317353277, "cy": 277.75155919135995}
# a C-mount-like lens on a small sensor, and the strongly distorting webcam of the real photos
MILD = Camera([[900.0, 0, 405.0], [0, 905.0, 296.0], [0, 0, 1]], [-0.15, 0.05, 3e-4, -2e-4, 0.0],
              (800, 600))
STRONG = Camera([[452.5, 0, 317.7], [0, 456.8, 277.8], [0, 0, 1]],
                [0.121, -1.085, 1.2e-4, -4.6e-4, 2.954], (640, 480))
BOARDS = {"chessboard": Board("chessboard", (10, 7), 15.0),
          "circles": Board("circles", (9, 7), 15.0),
          "acircles": Board("acircles", (5, 9), 10.0)}


CORNER_TARGET = 0.14            # corner views: board centre this share of the image from its corner
CORNER_DEPTH = 1.6              # … at this multiple of the depth (a smaller board that stays in view)


def board_poses(board: Board, camera: Camera, n: int, rng, depth_mm=(380.0, 460.0),
                tilt_rad: float = 0.45, corner_views: int = 0, corner_at: float = CORNER_TARGET):
    """n board poses (rvec, tvec) whose centres fall on a 3 × 3 grid of the image, then
    ``corner_views`` poses near the image corners (in turn; farther, so the board stays in view)
    that bring board points close to the corners (the calibrated radius, docs/spec.md §13)."""
    import cv2
    w, h = camera.image_size
    c = board.points_mm().mean(axis=0)
    targets = [(u, v) for v in (0.25 * h, 0.5 * h, 0.75 * h) for u in (0.24 * w, 0.5 * w, 0.76 * w)]
    a, b = corner_at, 1 - corner_at
    corners = [(a * w, a * h), (b * w, b * h), (b * w, a * h), (a * w, b * h)]
    K = camera.K
    out = []
    for i in range(n + corner_views):
        u, v = targets[i % len(targets)] if i < n else corners[(i - n) % 4]
        scale = 1.0 if i < n else CORNER_DEPTH
        rvec = np.array([rng.uniform(-tilt_rad, tilt_rad), rng.uniform(-tilt_rad, tilt_rad),
                         rng.uniform(-0.3, 0.3)])
        R = cv2.Rodrigues(rvec)[0]
        z = rng.uniform(*depth_mm) * scale
        xn, yn = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        out.append((rvec, -R @ c + np.array([xn * z, yn * z, z])))
    return out


def synthetic_views(board: Board, camera: Camera, n_views: int = 10, seed: int = 0,
                    noise_grey: float = 2.0, images: list | None = None, **pose_kw) -> tuple[Views, list]:
    """Detected views of rendered images and the per-view detection errors (px) vs truth;
    the rendered images are appended to ``images`` when a list is given."""
    import cv2
    rng = np.random.default_rng(seed)
    pix, bm, names, errors = [], [], [], []
    for i, (rvec, tvec) in enumerate(board_poses(board, camera, n_views, rng, **pose_kw)):
        img = render_view(board, camera, rvec, tvec, supersample=2)
        img = np.clip(img + rng.normal(0, noise_grey, img.shape), 0, 255).astype(np.uint8)
        if images is not None:
            images.append(img)
        det = board.detect(img)
        if not len(det):
            log.info("view %d: board not found", i)
            continue
        truth, _ = cv2.projectPoints(det.board_mm, rvec, tvec, camera.K, camera.dist)
        truth = truth.reshape(-1, 2)
        # a grid symmetric under a half turn may be reported in either order: both are valid
        err = min((np.linalg.norm(t - det.pixels, axis=1) for t in (truth, truth[::-1])),
                  key=np.mean)
        errors.append(err)
        pix.append(det.pixels)
        bm.append(det.board_mm)
        names.append(f"view{i}")
    dot = 2 * board.circle_radius_mm() if board.kind in ("circles", "acircles") else None
    return Views(pix, bm, names, camera.image_size, dot), errors


def projected_views(board: Board, camera: Camera, n_views: int = 10, seed: int = 0,
                    noise_px: float = 0.05, **pose_kw) -> Views:
    """Views of the poses of :func:`board_poses` without rendering: the board points projected
    (``cv2.projectPoints``) plus Gaussian noise of ``noise_px`` per axis; views with a point
    outside the image are left out. For tests of what is done with the points (ms, not s)."""
    import cv2
    rng = np.random.default_rng(seed)
    w, h = camera.image_size
    pts = board.points_mm()
    pix, bm, names = [], [], []
    for i, (rvec, tvec) in enumerate(board_poses(board, camera, n_views, rng, **pose_kw)):
        uv = cv2.projectPoints(pts, rvec, tvec, camera.K, camera.dist)[0].reshape(-1, 2)
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        if np.all((uv >= 0) & (uv <= (w - 1, h - 1))):
            pix.append(uv)
            bm.append(pts)
            names.append(f"view{i}")
    return Views(pix, bm, names, camera.image_size)


def k_errors(report, camera: Camera) -> dict:
    K, Kt = report.fit.K, camera.K
    sig = np.sqrt(np.diag(report.fit.cov)[:4])
    err = np.array([K[0, 0] - Kt[0, 0], K[1, 1] - Kt[1, 1], K[0, 2] - Kt[0, 2], K[1, 2] - Kt[1, 2]])
    return {"err": err, "sigma": sig}


def rendered_table(n_views: int, seeds) -> list[str]:
    rows = ["| board | lens | seed | views | model | fx err px | σ(fx) px | cx err | cy err | "
            "detection error mean/max px | warnings |", "|---" * 11 + "|"]
    for name, board in BOARDS.items():
        for lens, cam in (("mild", MILD), ("strong", STRONG)):
            for seed in seeds:
                views, errs = synthetic_views(board, cam, n_views, seed)
                rep = calibrate_views(views)
                e = k_errors(rep, cam)
                allerr = np.concatenate(errs)
                rows.append(f"| {name} | {lens} | {seed} | {len(views)} | {rep.fit.model} | "
                            f"{e['err'][0]:+.2f} | {e['sigma'][0]:.2f} | {e['err'][2]:+.2f} | "
                            f"{e['err'][3]:+.2f} | {allerr.mean():.3f}/{allerr.max():.3f} | "
                            f"{len(rep.warnings)} |")
    return rows


def sigma_validation(trials: int, n_views: int) -> str:
    """z = error/σ of fx, fy, cx, cy over trials (chessboard, mild lens): std(z) ≈ 1 if σ is right."""
    z = []
    for seed in range(100, 100 + trials):
        views, _ = synthetic_views(BOARDS["chessboard"], MILD, n_views, seed)
        e = k_errors(calibrate_views(views, candidates=("k3",)), MILD)
        z.append(e["err"] / e["sigma"])
    z = np.array(z)
    return (f"chessboard, mild lens, {trials} trials × {n_views} views: RMS of error/σ for fx, fy, cx, "
            f"cy = {', '.join(f'{v:.2f}' for v in np.sqrt(np.mean(z ** 2, axis=0)))}; "
            f"|z| > 2 in {np.mean(np.abs(z) > 2):.0%} of cases (5 % expected)")


def real_table() -> list[str]:
    from perception.cli.detect import read_grey
    from perception.intrinsics import detect_views
    board = Board("charuco", (5, 7), 40.0, 20.0, "DICT_6X6_250")
    rows = ["| images | model | fx (Δ %) | fy (Δ %) | cx (Δ px) | cy (Δ px) | σ(fx)/fx | warnings |",
            "|---" * 8 + "|"]
    sets = {"img_00..03": sorted(REAL_DIR.glob("img_*.jpg")),
            "all five": sorted(REAL_DIR.glob("*.jpg"))}
    for label, files in sets.items():
        views = detect_views(board, [(str(f), read_grey(str(f))) for f in files])
        for forced in (None, "k1k2"):
            rep = calibrate_views(views, model=forced)
            K = rep.fit.K
            d = {k: v for k, v in zip(("fx", "fy", "cx", "cy"),
                                      (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), strict=True)}
            rows.append(f"| {label} | {rep.fit.model}{' (forced)' if forced else ''} | "
                        f"{d['fx']:.1f} ({100 * (d['fx'] / PUBLISHED['fx'] - 1):+.2f}) | "
                        f"{d['fy']:.1f} ({100 * (d['fy'] / PUBLISHED['fy'] - 1):+.2f}) | "
                        f"{d['cx']:.1f} ({d['cx'] - PUBLISHED['cx']:+.1f}) | "
                        f"{d['cy']:.1f} ({d['cy'] - PUBLISHED['cy']:+.1f}) | "
                        f"{rep.fit.f_sigma[0] / K[0, 0]:.1%} | {'; '.join(rep.warnings)} |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--views", type=int, default=12)
    args = ap.parse_args(argv)
    t0 = time.time()
    print("\n".join(real_table()))
    print()
    print("\n".join(rendered_table(args.views, seeds=(0, 1))))
    print()
    print(sigma_validation(args.trials, args.views))
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
