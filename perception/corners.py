"""Sub-pixel refinement of chessboard (X-) corners by point symmetry (docs/spec.md §13).

Around a chessboard corner c the printed pattern is point-symmetric: R(c + d) = R(c − d) for every
offset d inside the clean X (closer than the nearest marker or other corner). The image keeps that
symmetry under any point-symmetric blur (defocus, motion-free lens blur, pixel integration) and
any perspective that is locally affine, so the corner is the point that makes the image most
point-symmetric. Illumination breaks it in two known ways, both fitted as nuisance terms:

* multiplicative (vignetting, a light gradient): I = (1 + a·d) R, so I(c + d) − I(c − d) ≈
  (a·d)·(I(c + d) + I(c − d));
* additive (stray light): a term b·d.

:func:`refine_symmetric` minimises Σ w(d) [I(c + d) − I(c − d) − (a·d)(I(c + d) + I(c − d)) − b·d]²
over c, a, b by Gauss–Newton on the lightly smoothed image (σ 1 px against aliasing), with a
Gaussian weight of σ = radius / 2 over a disc of the given radius (one half of it: d and −d give
the same equation). A corner that moves more than radius / 2, or whose window is under 2 px, keeps
its input position.

Why not OpenCV's ``cornerSubPix`` (gradient orthogonality, used by the ChArUco detector): on
rendered ChArUco views with known truth its corners are 0.05–0.07 px off on average even without
noise, from the pixel phase of sharp edges; this refinement is 0.015–0.03 px under noise, blur,
JPEG, vignetting and light gradients (``python -m studies.bench.intrinsics_corners``). The same
holds for ``findChessboardCornersSB`` on plain chessboards (0.06–0.07 → 0.02 px).
"""
from __future__ import annotations

import numpy as np

SMOOTH_PX = 1.0
ITERATIONS = 20
STEP_TOL_PX = 1e-4
MIN_RADIUS_PX = 2.0


def refine_symmetric(image: np.ndarray, pixels: np.ndarray, radius_px) -> tuple[np.ndarray, np.ndarray]:
    """(refined pixels (N,2), refined mask (N,)) for corners near ``pixels`` in a greyscale image.
    ``radius_px``: the window radius, one number or one per corner; it must stay inside the clean
    X of each corner (see :func:`charuco_radius_px`)."""
    import cv2
    f = image.astype(np.float32)
    if SMOOTH_PX:
        f = cv2.GaussianBlur(f, (0, 0), SMOOTH_PX)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    pts = np.asarray(pixels, float).reshape(-1, 2)
    radius = np.broadcast_to(np.asarray(radius_px, float), (len(pts),))
    out, refined = pts.copy(), np.zeros(len(pts), bool)

    def sample(im, q):
        q = q.astype(np.float32)
        return cv2.remap(im, q[:, :1].copy(), q[:, 1:].copy(), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).ravel()

    for i, (p, R) in enumerate(zip(pts, radius, strict=True)):
        if not (np.isfinite(R) and R >= MIN_RADIUS_PX):
            continue
        h = int(np.floor(R))
        yy, xx = np.mgrid[-h:h + 1, -h:h + 1]
        half = (xx ** 2 + yy ** 2 <= R * R) & ((yy > 0) | ((yy == 0) & (xx > 0)))
        d = np.column_stack([xx[half], yy[half]]).astype(float)
        w = np.exp(-np.sum(d ** 2, axis=1) / (4 * (R / 2) ** 2))     # sqrt of the Gaussian weight
        c = p.copy()
        for _ in range(ITERATIONS):
            plus, minus = c + d, c - d
            Ip, Im = sample(f, plus), sample(f, minus)
            Jc = np.column_stack([sample(gx, plus) - sample(gx, minus),
                                  sample(gy, plus) - sample(gy, minus)])
            S = Ip + Im
            A = np.column_stack([Jc, -d[:, 0] * S, -d[:, 1] * S, -d[:, 0], -d[:, 1]]) * w[:, None]
            x, *_ = np.linalg.lstsq(A, -(Ip - Im) * w, rcond=None)
            step = x[:2]
            n = float(np.hypot(*step))
            if not np.isfinite(n):
                break
            if n > R / 2:
                step = step * (R / 2 / n)
            c = c + step
            if n < STEP_TOL_PX:
                break
        if np.all(np.isfinite(c)) and np.hypot(*(c - p)) <= R / 2:
            out[i], refined[i] = c, True
    return out, refined


def local_scale_px_per_mm(pixels: np.ndarray, board_mm: np.ndarray) -> np.ndarray:
    """Per point, the smallest image scale (px per board mm, over directions) of the homography
    board → image fitted to all points of the view (NaN with fewer than 4 points)."""
    import cv2
    pix = np.asarray(pixels, float).reshape(-1, 2)
    if len(pix) < 4:
        return np.full(len(pix), np.nan)
    H, _ = cv2.findHomography(np.asarray(board_mm, float)[:, :2], pix)
    if H is None:
        return np.full(len(pix), np.nan)
    out = np.empty(len(pix))
    for k, (X, Y) in enumerate(np.asarray(board_mm, float)[:, :2]):
        q = H @ (X, Y, 1.0)
        J = (H[:2, :2] * q[2] - np.outer(q[:2], H[2, :2])) / q[2] ** 2
        out[k] = np.linalg.svd(J, compute_uv=False).min()
    return out


def charuco_radius_px(pixels: np.ndarray, board_mm: np.ndarray, square_mm: float,
                      marker_mm: float) -> np.ndarray:
    """Window radius per ChArUco corner: the margin between a square's edge and its marker,
    (square − marker) / 2 mm, at the view's smallest local scale. The nearest marker corner is
    then √2 × the radius away, so the disc holds the clean X only."""
    return 0.5 * (square_mm - marker_mm) * local_scale_px_per_mm(pixels, board_mm)
