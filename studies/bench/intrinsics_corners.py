"""ChArUco corner refinement on rendered views with known truth, under real-world degradations:
OpenCV's detector corners (``cornerSubPix``) against the point-symmetry refinement of
:mod:`perception.corners`, and the whole default ``sortcal intrinsics`` pipeline before / after
(docs/benchmarks.md, issue 13).

    python -m studies.bench.intrinsics_corners [--seeds N] [--views N]

First a replica of the real photos: their four board poses (from the fit on them) rendered
through the published lens, with 3 × N noise seeds; then the conditions below.

Conditions: pixel noise σ 2 grey (all), vignetting (50 % darker at the image corners), a light
gradient (45 % → 100 % across the image), defocus (Gaussian σ 1.2 px), JPEG quality 75, all of
these together with noise σ 3, a partial board (a random quarter to half of it hidden behind a
grey occluder), and steep tilts (up to 0.8 rad). Lenses: the strong webcam lens of the real
photos at their square size in pixels (board at 300–360 mm), and a mild C-mount-like lens.

"before": detector corners and the previous tie rule (2 standard errors); "after": refined
corners and the t-quantile tie rule (the default now).
"""
from __future__ import annotations

import argparse
import time
from unittest import mock

import numpy as np

from perception.boards import Board, render_view
from perception.intrinsics import Views, calibrate_views
from studies.bench.intrinsics import MILD, STRONG, board_poses

BOARD = Board("charuco", (5, 7), 40.0, 20.0, "DICT_6X6_250")
LENSES = {"strong": (STRONG, (300.0, 360.0)), "mild": (MILD, (380.0, 460.0))}
CONDITIONS = {
    "noise 2": {},
    "vignetting": {"light": "vignette"},
    "light gradient": {"light": "gradient"},
    "defocus 1.2 px": {"blur": 1.2},
    "JPEG 75": {"jpeg": 75},
    "all + noise 3": {"light": "vignette", "blur": 1.0, "jpeg": 75, "noise": 3.0},
    "partial board": {"occlude": True},
    "steep tilt": {"tilt": 0.8},
}


def degrade(img, rng, light=None, blur=0.0, jpeg=None, noise=2.0, occlude=False, **_):
    import cv2
    f = img.astype(np.float32)
    h, w = f.shape
    if light:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        if light == "vignette":
            f *= 1 - 0.5 * ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        else:
            f *= 0.45 + 0.55 * xx / w
    if blur:
        f = cv2.GaussianBlur(f, (0, 0), blur)
    f = np.clip(f + rng.normal(0, noise, f.shape), 0, 255).astype(np.uint8)
    if jpeg:
        f = cv2.imdecode(cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg)])[1], 0)
    return f


def occluder(img, rng, board_px):
    """Hide a random quarter to half of the board's bounding box behind a flat grey rectangle."""
    x0, y0 = board_px.min(0)
    x1, y1 = board_px.max(0)
    frac = rng.uniform(0.25, 0.5)
    out = img.copy()
    side = rng.integers(4)
    if side == 0:
        out[:, :int(x0 + frac * (x1 - x0))] = 128
    elif side == 1:
        out[:, int(x1 - frac * (x1 - x0)):] = 128
    elif side == 2:
        out[:int(y0 + frac * (y1 - y0))] = 128
    else:
        out[int(y1 - frac * (y1 - y0)):] = 128
    return out


def views_for(lens_name: str, cond: dict, seed: int, n_views: int):
    """(before, after) Views and the corner errors (px) of each, for one seed."""
    import cv2
    lens, depth = LENSES[lens_name]
    rng = np.random.default_rng(seed)
    allp = BOARD.points_mm()
    out = {"before": ([], [], []), "after": ([], [], [])}
    for rvec, tvec in board_poses(BOARD, lens, n_views, rng, depth_mm=depth,
                                  tilt_rad=cond.get("tilt", 0.45)):
        img = render_view(BOARD, lens, rvec, tvec, supersample=2)
        if cond.get("occlude"):
            px = cv2.projectPoints(allp, rvec, tvec, lens.K, lens.dist)[0].reshape(-1, 2)
            img = occluder(img, rng, px)
        img = degrade(img, rng, **cond)
        for key, refine in (("before", False), ("after", True)):
            det = BOARD.detect(img, refine=refine)
            if len(det) < 6:
                continue
            truth = cv2.projectPoints(det.board_mm, rvec, tvec, lens.K, lens.dist)[0].reshape(-1, 2)
            e = np.linalg.norm(det.pixels - truth, axis=1)
            ok = e < 2.0       # a corner the detector mismatched
            out[key][0].append(det.pixels[ok])
            out[key][1].append(det.board_mm[ok])
            out[key][2].append(e[ok])
    return {k: (Views(p, b, [f"view{i}" for i in range(len(p))], lens.image_size),
                np.concatenate(e) if e else np.zeros(0)) for k, (p, b, e) in out.items()}


def table(seeds: int, n_views: int, lenses=("strong", "mild"), conditions=None) -> list[str]:
    rows = ["| lens | condition | corners | corner error mean / p95 px | fx error mean / RMS px | "
            "fy RMS px | cx RMS | cy RMS | models chosen |", "|---" * 9 + "|"]
    for lens_name in lenses:
        lens = LENSES[lens_name][0]
        for cname in conditions or CONDITIONS:
            cond = CONDITIONS[cname]
            acc = {k: {"e": [], "K": [], "m": []} for k in ("before", "after")}
            for seed in range(seeds):
                for key, (views, e) in views_for(lens_name, cond, seed, n_views).items():
                    if key == "before":
                        with mock.patch("perception.intrinsics.tie_quantile", lambda n: 2.0):
                            rep = calibrate_views(views)
                    else:
                        rep = calibrate_views(views)
                    K = rep.fit.K
                    acc[key]["e"].append(e)
                    acc[key]["K"].append([K[0, 0] - lens.K[0, 0], K[1, 1] - lens.K[1, 1],
                                          K[0, 2] - lens.K[0, 2], K[1, 2] - lens.K[1, 2]])
                    acc[key]["m"].append(rep.fit.model)
            for key in ("before", "after"):
                e, d = np.concatenate(acc[key]["e"]), np.array(acc[key]["K"])
                rms = np.sqrt(np.mean(d ** 2, axis=0))
                models = ", ".join(f"{m} {acc[key]['m'].count(m)}" for m in dict.fromkeys(acc[key]["m"]))
                rows.append(f"| {lens_name} | {cname} | {key} | "
                            f"{e.mean():.4f} / {np.percentile(e, 95):.4f} | "
                            f"{d[:, 0].mean():+.2f} / {rms[0]:.2f} | {rms[1]:.2f} | {rms[2]:.2f} | "
                            f"{rms[3]:.2f} | {models} |")
    return rows


def real_poses():
    """The board poses of the four real photos (img_00..03), from the default fit on them."""
    from perception.cli.intrinsics import read_board_image
    from perception.intrinsics import detect_views, fit_model
    from studies.bench.intrinsics import REAL_DIR
    files = sorted(REAL_DIR.glob("img_*.jpg"))
    views = detect_views(BOARD, [(str(f), read_board_image(str(f))) for f in files])
    fit = fit_model(views, "k3")
    return list(zip(fit.rvecs, fit.tvecs, strict=True))


def replica_table(seeds: int, conditions=("noise 2", "all + noise 3")) -> list[str]:
    """The real photos' four poses rendered through the published lens (STRONG): how well can
    any pipeline recover fx from views like these, before / after?"""
    import cv2
    poses = real_poses()
    normals = np.array([cv2.Rodrigues(r)[0][:, 2] for r, _ in poses])
    spread = np.degrees(np.arccos(np.clip(normals @ normals.T, -1, 1).min()))
    rows = [f"the four photos' poses (board normals within {spread:.1f}°) through the published lens, "
            f"{seeds} noise seeds:",
            "| condition | corners | corner error mean px | fx error mean / RMS % | cy error RMS px | "
            "σ(fx)/fx reported, median |", "|---" * 6 + "|"]
    for cname in conditions:
        acc = {k: ([], [], [], []) for k in ("before", "after")}
        for seed in range(seeds):
            rng = np.random.default_rng(1000 + seed)
            imgs = [degrade(render_view(BOARD, STRONG, r, t, supersample=2), rng, **CONDITIONS[cname])
                    for r, t in poses]
            for key, refine in (("before", False), ("after", True)):
                pix, bm, err = [], [], []
                for (r, t), img in zip(poses, imgs, strict=True):
                    det = BOARD.detect(img, refine=refine)
                    truth = cv2.projectPoints(det.board_mm, r, t, STRONG.K, STRONG.dist)[0].reshape(-1, 2)
                    pix.append(det.pixels)
                    bm.append(det.board_mm)
                    err.append(np.linalg.norm(det.pixels - truth, axis=1))
                views = Views(pix, bm, [f"view{i}" for i in range(len(pix))], STRONG.image_size)
                with mock.patch("perception.intrinsics.tie_quantile",
                                (lambda n: 2.0) if key == "before" else
                                __import__("perception.intrinsics", fromlist=["x"]).tie_quantile):
                    rep = calibrate_views(views)
                a = acc[key]
                a[0].append(np.concatenate(err))
                a[1].append(100 * (rep.fit.K[0, 0] / STRONG.K[0, 0] - 1))
                a[2].append(rep.fit.K[1, 2] - STRONG.K[1, 2])
                a[3].append(100 * rep.fit.f_sigma[0] / rep.fit.K[0, 0])
        for key, (e, fx, cy, sig) in acc.items():
            fx, cy = np.array(fx), np.array(cy)
            rows.append(f"| {cname} | {key} | {np.concatenate(e).mean():.4f} | {fx.mean():+.2f} / "
                        f"{np.sqrt(np.mean(fx ** 2)):.2f} | {np.sqrt(np.mean(cy ** 2)):.1f} | "
                        f"{np.median(sig):.1f} % |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--views", type=int, default=8)
    args = ap.parse_args(argv)
    t0, c0 = time.time(), time.process_time()
    print("\n".join(replica_table(3 * args.seeds)))
    print()
    print("\n".join(table(args.seeds, args.views)))
    print(f"\n({time.time() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
