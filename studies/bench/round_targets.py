"""Round targets under uneven light (issue 13; docs/bench-perception.md, "Round targets").

    python -m studies.bench.round_targets [--views 10]

A 4 × 11 asymmetric circle grid (44 dots, OpenCV's pattern) rendered through a camera with known
intrinsics (:func:`perception.boards.render_view`), then lit unevenly: a left-to-right gradient
(gain 0.35 → 1.15), vignetting (gain × (1 − 0.55 r²) towards the corners) and noise. Found /
missed / false dots and the centre error against the projected dot centres, for
:func:`perception.sightings.find_round_targets` and for the previous rule (one global threshold
at the image median − 40 grey levels, circularity ≥ 0.8), reproduced here as the baseline.
"""
from __future__ import annotations

import argparse

import numpy as np

from perception.boards import Board, render_view
from perception.sightings import find_round_targets
from studies.bench.intrinsics import MILD, board_poses

GRID = Board("acircles", (4, 11), 12.0)
MARGIN_PX = 20.0          # dots whose centre is nearer the image edge are not counted


def _expand(truth: np.ndarray, inside: np.ndarray) -> np.ndarray:
    full = np.full((len(inside), 2), np.nan)
    full[inside] = truth
    return full


def uneven_light(img: np.ndarray, rng, gradient=(0.35, 1.15), vignetting=0.55, noise=2.0):
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    gain = (gradient[0] + (gradient[1] - gradient[0]) * xx / (w - 1)) * (1 - vignetting * r2)
    return np.clip(img * gain + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)


def global_threshold_baseline(image: np.ndarray, contrast=40.0, min_area=200.0, min_circ=0.8):
    """The previous rule: image median − contrast, one global threshold, area centroid."""
    import cv2
    _, mask = cv2.threshold(image, float(np.median(image)) - contrast, 255, cv2.THRESH_BINARY_INV)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        a, p = cv2.contourArea(c), cv2.arcLength(c, True)
        if a >= min_area and p > 0 and 4 * np.pi * a / p ** 2 >= min_circ:
            m = cv2.moments(c)
            out.append((m["m10"] / m["m00"], m["m01"] / m["m00"]))
    return np.array(out).reshape(-1, 2)


def match(found: np.ndarray, truth: np.ndarray, max_px: float):
    """(errors of matched truth dots, number missed, number of false finds, found index per
    truth dot or −1). Found points within MARGIN_PX of the image edge are not counted as false."""
    if len(found) == 0:
        return np.zeros(0), len(truth), 0, np.full(len(truth), -1)
    d = np.linalg.norm(found[:, None, :] - truth[None, :, :], axis=2)
    nearest = d.argmin(axis=0)
    err = d[nearest, np.arange(len(truth))]
    hit = err <= max_px
    inner = np.all((found > MARGIN_PX) & (found < np.array(MILD.image_size) - MARGIN_PX), axis=1)
    false = int(inner.sum() - len(set(nearest[hit].tolist()) & set(np.flatnonzero(inner).tolist())))
    return err[hit], int((~hit).sum()), false, np.where(hit, nearest, -1)


def corrected_errors(targets, index, truth, rvec, tvec) -> np.ndarray:
    """Centre errors after :func:`perspective_centre` with the board pose estimated (solvePnP)
    from the found centroids themselves."""
    import cv2
    from perception.sightings import perspective_centre
    ok = index >= 0
    uv = np.array([(targets[i].u, targets[i].v) for i in index[ok]])
    board = GRID.points_mm()[ok]
    _, r, t = cv2.solvePnP(board, uv, MILD.K, MILD.dist, flags=cv2.SOLVEPNP_IPPE)
    r, t = cv2.solvePnPRefineLM(board, uv, MILD.K, MILD.dist, r, t)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(r)[0], t.ravel()
    fixed = np.array([perspective_centre(targets[i], 2 * GRID.circle_radius_mm(), MILD, T)
                      for i in index[ok]])
    return np.linalg.norm(fixed - truth[ok], axis=1)


def run(n_views: int = 10, seed: int = 0, **light):
    import cv2
    rng = np.random.default_rng(seed)
    rows = {"local": [], "global": [], "corrected": []}
    for rvec, tvec in board_poses(GRID, MILD, n_views, rng, depth_mm=(330.0, 420.0), tilt_rad=0.5):
        img = uneven_light(render_view(GRID, MILD, rvec, tvec, supersample=2, background=235), rng,
                           **light)
        truth, _ = cv2.projectPoints(GRID.points_mm(), rvec, tvec, MILD.K, MILD.dist)
        truth = truth.reshape(-1, 2)
        inside = np.all((truth > MARGIN_PX) & (truth < np.array(MILD.image_size) - MARGIN_PX), axis=1)
        truth = truth[inside]
        found = find_round_targets(img, min_area_px=30, max_area_px=5000)
        ours = np.array([(t.u, t.v) for t in found]).reshape(-1, 2)
        rows["local"].append(match(ours, truth, 4.0))
        rows["global"].append(match(global_threshold_baseline(img, min_area=30), truth, 4.0)[:3] + (None,))
        idx = np.where(inside)[0]
        full = np.full(len(GRID.points_mm()), -1)
        full[idx] = rows["local"][-1][3]
        rows["corrected"].append(corrected_errors(found, full, _expand(truth, inside), rvec, tvec))
    return rows


def summary(rows) -> list[str]:
    out = ["| method | views | dots | found | missed (worst view) | false "
           "| centre error mean / p95 / max px |",
           "|---|---:|---:|---:|---:|---:|---|"]
    for label, name in (("local", "find_round_targets (local background)"),
                        ("global", "previous rule (global threshold)")):
        r = rows[label]
        err = np.concatenate([e for e, *_ in r]) if r else np.zeros(0)
        missed = [m for _, m, *_ in r]
        n = sum(len(e) + m for e, m, *_ in r)
        stats = (f"{err.mean():.3f} / {np.percentile(err, 95):.3f} / {err.max():.3f}" if err.size
                 else "–")
        out.append(f"| {name} | {len(r)} | {n} | {n - sum(missed)} | {sum(missed)} ({max(missed)}) | "
                   f"{sum(f for _, _, f, _ in r)} | {stats} |")
    err = np.concatenate(rows["corrected"])
    out.append(f"| find_round_targets + perspective_centre (pose from the dots) | | | | | | "
               f"{err.mean():.3f} / {np.percentile(err, 95):.3f} / {err.max():.3f} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=10)
    args = ap.parse_args(argv)
    print("\n".join(summary(run(args.views))))
    print("\neven light (gain 1, no vignetting):")
    print("\n".join(summary(run(args.views, gradient=(1.0, 1.0), vignetting=0.0))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
