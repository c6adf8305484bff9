"""Camera intrinsics from board images with model selection and trust checks (docs/spec.md §13).

Steps (``sortcal intrinsics``):

1. detect the board in every image (:mod:`perception.boards`; the detectors refine to sub-pixel
   themselves: ChArUco corners, ``findChessboardCornersSB``, circle-grid blob centres);
2. fit each candidate distortion model with ``cv2.calibrateCamera`` — ``k1k2`` (k3 fixed at 0),
   ``k3`` (OpenCV's default five), ``rational`` (+k4..k6), ``prism`` (+ thin prism s1..s4);
3. leave one view out: fit on the others, find the held-out view's pose with those intrinsics,
   measure its reprojection RMS. The paired per-view differences give each model's
   leave-one-view-out (LOVO) error and its standard error;
4. choose: the models whose mean paired LOVO difference to the best is within the two-sided 95 %
   Student-t quantile (n − 1 degrees of freedom for n views) times its standard error are
   indistinguishable; among them the reference ``k3`` when it is one of them, else the simplest
   (preferring among ties the models the session readers can invert was tried and rejected: on
   the five real photos it picks ``k1k2``, fx −25 %);
5. uncertainty: OpenCV-style covariance from the Jacobian (residual variance scaled), then
   inflated by the leave-one-view-out jackknife when the views disagree more than it says
   (OpenCV's σ assumes independent pixel errors and is optimistic across views);
6. trust checks (exit 3 when any fails): ≥ :data:`MIN_VIEWS` views, image coverage (cells, and
   at most :data:`MAX_BEYOND_FRACTION` of the image beyond the calibrated radius), the spread
   of board orientations, σ(f)/f, the chosen model's LOVO error vs its fit RMS, a lens the
   session reader refuses or whose valid region (where it inverts monotonically) leaves out
   board points the fit used, views that look like two cameras'
   (:mod:`perception.intrinsics_mixed`), a forced model against the selection.

Repeated views (the same board points at the same pixels, within 0.05 px RMS) are dropped
before the fit: they add no information but shrink every σ and the LOVO error; so are views
whose points disagree with the others' lens (:func:`refuse_outlier_views`).

The camera file limits the lens to the calibrated disc (:func:`region_camera`): beyond the
farthest board point from the principal point the lens model is extrapolated, and on the real
chessboard photos the models the views cannot tell apart differ there by pixels.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

MODEL_NAMES = ("k1k2", "k3", "rational", "prism")
REFERENCE_MODEL = "k3"
N_DIST = {"k1k2": 5, "k3": 5, "rational": 8, "prism": 12}
MIN_VIEWS_USABLE = 3          # fewer: refused (exit 2)
MIN_VIEWS = 8                 # fewer: warned (exit 3)
MIN_POINTS_PER_VIEW = 6
MAX_REL_SIGMA_F = 0.005       # σ(f)/f above this: warned
MIN_COVERED_FRACTION = 0.5    # of the 8×6 cells of the image holding a board point
COVERAGE_GRID = (8, 6)
CORNER_GRID = 4               # an image corner is covered if its 1/4 × 1/4 cell holds a point
MAX_BEYOND_FRACTION = 0.05    # of the image's pixels beyond the calibrated radius: warned
TIE_CONFIDENCE = 0.95         # LOVO differences inside this two-sided t interval are ties
MAX_LOVO_OVER_FIT = 1.5       # LOVO RMS above this × fit RMS: the model does not generalise
MODEL_DISAGREEMENT_SIGMA = 3.0
MIN_TILT_SPREAD_DEG = 10.0    # board normals all within this angle: f weakly determined (Zhang)
SAME_VIEW_RMS_PX = 0.05       # a view this close to an earlier one (same points) repeats it
OUTLIER_FACTOR = 2.0          # a view's held-out RMS above this × the views' median and …
OUTLIER_MADS = 5.0            # … this many (normal-scaled) MADs above it: refused (≥ MIN_VIEWS views)


class CalibrationFailed(RuntimeError):
    """No candidate model could be fitted (exit status 3 on the command line)."""


def _flags(model: str) -> int:
    import cv2
    return {"k1k2": cv2.CALIB_FIX_K3, "k3": 0, "rational": cv2.CALIB_RATIONAL_MODEL,
            "prism": cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL}[model]


def free_dist(model: str) -> list[int]:
    """Indices of the fitted distortion coefficients (k1k2 holds k3 = dist[4] at 0)."""
    return [0, 1, 2, 3] if model == "k1k2" else list(range(N_DIST[model]))


def param_names(model: str) -> list[str]:
    """Names of the fitted parameters, the order of the covariance."""
    from kinematics.camera import DIST_NAMES
    return ["fx", "fy", "cx", "cy"] + [DIST_NAMES[i] for i in free_dist(model)]


@dataclass
class Views:
    """Detected points per view: pixels (N_i,2) and board points (N_i,3); names; image size."""

    pixels: list
    board_mm: list
    names: list
    image_size: tuple[int, int]
    dot_mm: float | None = None     # circle grids: dot diameter, for the perspective correction

    def __len__(self) -> int:
        return len(self.pixels)

    def subset(self, keep) -> "Views":
        return Views([self.pixels[i] for i in keep], [self.board_mm[i] for i in keep],
                     [self.names[i] for i in keep], self.image_size, self.dot_mm)

    @property
    def n_points(self) -> int:
        return int(sum(len(p) for p in self.pixels))


@dataclass
class Fit:
    model: str
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    rvecs: list
    tvecs: list
    cov: np.ndarray | None = None           # over param_names(model)
    lovo_px: np.ndarray | None = None       # per held-out view RMS
    jackknife: np.ndarray | None = None     # (n_views, 4) fx, fy, cx, cy of the LOVO fits
    sigma_scale: float = 1.0

    @property
    def f_sigma(self) -> np.ndarray:
        """σ(fx), σ(fy); NaN where the covariance's variance is negative (undetermined)."""
        d = np.diag(self.cov)[:2]
        return np.sqrt(np.where(d >= 0, d, np.nan))

    @property
    def lovo_rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.lovo_px ** 2)))


def fit_model(views: Views, model: str) -> Fit:
    import cv2
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    obj = [b.astype(np.float32) for b in views.board_mm]
    img = [p.astype(np.float32) for p in views.pixels]
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, views.image_size, None, None,
                                                     flags=_flags(model), criteria=crit)
    dist = np.asarray(dist, float).ravel()[:N_DIST[model]]
    return Fit(model, np.asarray(K, float), dist, float(rms),
               [np.asarray(r, float).ravel() for r in rvecs], [np.asarray(t, float).ravel() for t in tvecs])


def view_rms(K, dist, board_mm, pixels) -> float:
    """Reprojection RMS (px) of one view whose pose is fitted with fixed intrinsics."""
    import cv2
    obj, img = board_mm.astype(np.float64), pixels.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def covariance(fit: Fit, views: Views) -> np.ndarray:
    """Covariance of param_names(fit.model) from the Jacobian of all views (poses included):
    σ² times the intrinsics' block of (AᵀA)⁻¹, A the Jacobian over intrinsics and every view's
    pose. Computed without forming AᵀA: each view's intrinsics rows with its own pose's
    directions projected out (QR of its 6 pose columns) give the reduced Jacobian M, whose
    MᵀM is that block's inverse (the Schur complement); M, columns scaled to unit norm, is
    inverted by its SVD with every singular value kept. The pseudo-inverse of the unscaled
    normal matrix, used before round 10, squared a condition number up to 1e9 for weakly
    determined models, dropped directions and gave variances 10–400 000 × too small (rational
    σ(fx) on 50 good views 0.038 px for 0.44), or negative ones (σ NaN: a traceback writing
    the file); the result no longer depends on the units of the board or of the parameters."""
    import cv2
    cols = [6, 7, 8, 9] + [10 + i for i in free_dist(fit.model)]   # f (2), c (2), dist
    reduced, res = [], []
    for i in range(len(views)):
        proj, J = cv2.projectPoints(views.board_mm[i].astype(np.float64), fit.rvecs[i], fit.tvecs[i],
                                    fit.K, _dist14(fit.dist))
        res.append((proj.reshape(-1, 2) - views.pixels[i]).ravel())
        Q = np.linalg.qr(J[:, :6])[0]                  # the view's pose (rvec, tvec) directions
        Ji = J[:, cols]
        reduced.append(Ji - Q @ (Q.T @ Ji))
    M, r = np.vstack(reduced), np.concatenate(res)
    dof = max(len(r) - len(cols) - 6 * len(views), 1)
    sigma2 = float(r @ r) / dof
    scale = np.linalg.norm(M, axis=0)
    scale[scale == 0] = 1.0
    _, s, Vt = np.linalg.svd(M / scale, full_matrices=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        W = Vt / scale / s[:, None]
    C = (W.T @ W) * sigma2
    return 0.5 * (C + C.T)


def _dist14(dist):
    d = np.zeros(14)
    d[:len(dist)] = dist
    return d


def leave_one_view_out(views: Views, fit: Fit) -> None:
    """Fill ``fit.lovo_px`` and ``fit.jackknife`` (one fit per held-out view)."""
    import cv2
    n = len(views)
    lovo, jk = np.full(n, np.inf), np.full((n, 4), np.nan)
    for i in range(n):
        try:
            sub = fit_model(views.subset([j for j in range(n) if j != i]), fit.model)
            lovo[i] = view_rms(sub.K, sub.dist, views.board_mm[i], views.pixels[i])
            jk[i] = sub.K[0, 0], sub.K[1, 1], sub.K[0, 2], sub.K[1, 2]
        except cv2.error as exc:       # too few views for this model: it cannot generalise
            log.info("%s without view %d: %s", fit.model, i, exc.err)
    fit.lovo_px, fit.jackknife = lovo, jk


def jackknife_scale(fit: Fit) -> float:
    """How much the LOVO jackknife σ of fx, fy, cx, cy exceeds the Jacobian σ (≥ 1)."""
    J = fit.jackknife[np.all(np.isfinite(fit.jackknife), axis=1)]
    n = len(J)
    if n < 2:
        return 1.0          # nothing to scale by; the failed refits make the LOVO error infinite
    jk = np.sqrt((n - 1) / n * np.sum((J - J.mean(0)) ** 2, axis=0))
    sig = np.sqrt(np.clip(np.diag(fit.cov)[:4], 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(sig > 0, jk / sig, np.inf)
    return float(max(1.0, np.nanmax(ratio)))


def tie_quantile(n_views: int) -> float:
    """Student-t quantile for the two-sided :data:`TIE_CONFIDENCE` interval of a mean of
    ``n_views`` paired differences (their standard error is estimated from the same n)."""
    from scipy.stats import t
    return float(t.ppf(0.5 + TIE_CONFIDENCE / 2, max(n_views - 1, 1)))


def select_model(fits: dict) -> tuple[str, str]:
    """(model, reason) by the LOVO rule of the module docstring."""
    names = [m for m in MODEL_NAMES if m in fits]
    best = min(names, key=lambda m: fits[m].lovo_rms_px)
    q = tie_quantile(len(fits[best].lovo_px))
    tied = []
    for m in names:
        with np.errstate(invalid="ignore"):       # an unmeasurable (inf) LOVO error ties with nothing
            d = fits[m].lovo_px ** 2 - fits[best].lovo_px ** 2
            se = np.std(d, ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0
        if m == best or np.mean(d) <= q * se:
            tied.append(m)
    lovo = ", ".join(f"{m} {fits[m].lovo_rms_px:.3f}" for m in names)
    if len(tied) == 1:
        return best, f"lowest leave-one-view-out RMS, significantly ({lovo} px)"
    chosen = REFERENCE_MODEL if REFERENCE_MODEL in tied else tied[0]
    why = "the reference five-coefficient model" if chosen == REFERENCE_MODEL else "the simplest"
    return chosen, (f"leave-one-view-out RMS ({lovo} px): {', '.join(tied)} within the "
                    f"{TIE_CONFIDENCE:.0%} t interval ({q:.2f} standard errors) of the best; "
                    f"{chosen} is {why} among them")


def coverage(views: Views) -> dict:
    """Fraction of the image's 8×6 cells holding a board point and which corners are covered."""
    w, h = views.image_size
    gx, gy = COVERAGE_GRID
    pts = np.concatenate(views.pixels)
    cx = np.clip((pts[:, 0] / w * gx).astype(int), 0, gx - 1)
    cy = np.clip((pts[:, 1] / h * gy).astype(int), 0, gy - 1)
    cells = np.zeros((gy, gx), bool)
    cells[cy, cx] = True
    qx = np.clip((pts[:, 0] / w * CORNER_GRID).astype(int), 0, CORNER_GRID - 1)
    qy = np.clip((pts[:, 1] / h * CORNER_GRID).astype(int), 0, CORNER_GRID - 1)
    last = CORNER_GRID - 1
    corners = {name: bool(np.any((qx == ix) & (qy == iy))) for name, ix, iy in
               (("top_left", 0, 0), ("top_right", last, 0), ("bottom_left", 0, last),
                ("bottom_right", last, last))}
    box = [float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())]
    return {"fraction": float(cells.mean()), "corners": corners, "cells": cells.tolist(), "box_px": box}


def trust_warnings(fit: Fit, views: Views, cover: dict, fits: dict, selected: str) -> list[str]:
    """Reasons not to trust the result (empty when it is usable)."""
    out = []
    if len(views) < MIN_VIEWS:
        out.append(f"too few views: {len(views)} < {MIN_VIEWS}")
    if cover["fraction"] < MIN_COVERED_FRACTION:
        out.append(f"poor coverage: board points in {cover['fraction']:.0%} of the image cells "
                   f"(want ≥ {MIN_COVERED_FRACTION:.0%})")
    beyond = beyond_calibrated_problem(fit, views)
    if beyond:
        out.append(beyond)
    spread = tilt_spread_deg(fit)
    if spread < MIN_TILT_SPREAD_DEG:
        out.append(f"the board's orientation hardly varies: its normals lie within {spread:.1f}° "
                   f"of each other (want ≥ {MIN_TILT_SPREAD_DEG:g}°); parallel board planes leave "
                   "the focal length nearly undetermined, so any unmodelled error (a board that "
                   "is not flat, a lens the model does not fit) moves it — tilt the board "
                   "differently between views")
    rel = fit.f_sigma / np.array([fit.K[0, 0], fit.K[1, 1]])
    if not np.all(np.isfinite(rel)):
        out.append("focal length undetermined: its variance from the views is not a number "
                   "(the views do not constrain the model's parameters)")
    elif np.max(rel) > MAX_REL_SIGMA_F:
        out.append(f"focal length uncertain: σ(fx)/fx = {rel[0]:.2%}, σ(fy)/fy = {rel[1]:.2%} "
                   f"(> {MAX_REL_SIGMA_F:.1%}; σ includes the jackknife scale {fit.sigma_scale:.2f})")
    if fit.lovo_rms_px > MAX_LOVO_OVER_FIT * fit.rms_px:
        out.append(f"unstable across views: leave-one-view-out RMS {fit.lovo_rms_px:.3f} px > "
                   f"{MAX_LOVO_OVER_FIT:g} × fit RMS {fit.rms_px:.3f} px")
    not_invertible = invertibility_problem(fit.K, fit.dist, views.image_size, cover,
                                           np.concatenate(views.pixels))
    if not_invertible:
        out.append(not_invertible)
    if selected != fit.model:
        ref = fits[selected]
        dz = abs(fit.K[0, 0] - ref.K[0, 0]) / np.hypot(fit.f_sigma[0], ref.f_sigma[0])
        out.append(f"forced model {fit.model} is not the one the views select ({selected}); "
                   f"fx {fit.K[0, 0]:.1f} vs {ref.K[0, 0]:.1f} px ({dz:.1f} σ apart)")
    return out


def calibrated_radius_px(fit: Fit, views: Views) -> float:
    """How far (px) from the fitted principal point the board points reach: radial distortion
    is a function of the distance from it, so the fit measured the lens out to this radius (in
    every direction) and extrapolates beyond."""
    pts = np.concatenate(views.pixels)
    return float(np.max(np.hypot(pts[:, 0] - fit.K[0, 2], pts[:, 1] - fit.K[1, 2])))


def share_beyond(radius: float, centre, image_size) -> float:
    """Share of the image's pixels farther than ``radius`` from ``centre`` (on a grid of at most
    about 512 × 512 pixel centres)."""
    w, h = image_size
    u = np.linspace(0, w - 1, min(w, 512))
    v = np.linspace(0, h - 1, min(h, 512))
    uu, vv = np.meshgrid(u - centre[0], v - centre[1])
    return float(np.mean(np.hypot(uu, vv) > radius))


def corners_beyond(radius: float, centre, image_size) -> list[str]:
    """Names of the image corners farther than ``radius`` from ``centre``."""
    w, h = image_size
    named = (("top_left", 0, 0), ("top_right", w - 1, 0), ("bottom_left", 0, h - 1),
             ("bottom_right", w - 1, h - 1))
    return [n for n, u, v in named if np.hypot(u - centre[0], v - centre[1]) > radius]


def beyond_calibrated_problem(fit: Fit, views: Views) -> str | None:
    """Why the calibrated disc is too small (None: it leaves at most
    :data:`MAX_BEYOND_FRACTION` of the image out)."""
    radius, centre = calibrated_radius_px(fit, views), fit.K[:2, 2]
    share = share_beyond(radius, centre, views.image_size)
    if share <= MAX_BEYOND_FRACTION:
        return None
    names = corners_beyond(radius, centre, views.image_size)
    return (f"the board points reach only {radius:.0f} px from the principal point: {share:.0%} of "
            f"the image lies beyond (corners {', '.join(names)}; want ≤ {MAX_BEYOND_FRACTION:.0%}), "
            "where the lens model would be extrapolated; the camera file limits the lens to that "
            "disc (valid_radius_px) and calibrate, predict and the runtime refuse pixels beyond "
            "— add views with the board near the image corners")


def region_camera(fit: Fit, views: Views):
    """The camera as written (None if the readers refuse the lens): its ``valid_radius_px`` the
    calibrated disc (:func:`calibrated_radius_px`) or, when smaller, the disc where the lens
    inverts monotonically; none when the disc holds the whole image."""
    import dataclasses

    from calib.errors import InputError
    try:
        cam = checked_camera(fit.K, fit.dist, views.image_size)
    except InputError:
        return None
    radius = calibrated_radius_px(fit, views)
    if not corners_beyond(radius, fit.K[:2, 2], views.image_size):
        return cam
    if cam.valid_radius_px is not None:
        radius = min(radius, cam.valid_radius_px)
    return dataclasses.replace(cam, valid_radius_px=radius)


def checked_camera(K, dist, image_size):
    """The camera as the session and calibration readers take it (its ``valid_radius_px`` set
    where the lens does not invert over the whole image), or the reader's refusal."""
    from calib.session import _Where, check_camera
    from kinematics.camera import Camera
    return check_camera(Camera(K, dist, image_size), _Where("<intrinsics>"))


def invertibility_problem(K, dist, image_size, cover: dict | None = None,
                          points=None) -> str | None:
    """Why this lens is not usable downstream (None if it is): the readers refuse it, or board
    ``points`` (N,2) px used by the fit lie outside its valid region (the fit folds inside its
    own data). With ``cover`` the message gives the box the views cover."""
    from calib.errors import InputError
    seen = "" if cover is None else \
        "; the views cover x {0:.0f}–{2:.0f}, y {1:.0f}–{3:.0f} px".format(*cover["box_px"])
    try:
        camera = checked_camera(K, dist, image_size)
    except InputError as exc:
        return f"not usable downstream: {exc.reason}{seen} — the readers of calibrate and predict refuse it"
    if points is None or camera.valid_radius_px is None:
        return None
    pts = np.asarray(points, float).reshape(-1, 2)
    outside = ~camera.in_lens_region(pts)
    if not np.any(outside):
        return None
    far = float(np.max(np.hypot(pts[:, 0] - camera.K[0, 2], pts[:, 1] - camera.K[1, 2])))
    return (f"not usable downstream: the distortion inverts monotonically only within "
            f"{camera.valid_radius_px:.0f} px of the principal point, and {int(outside.sum())} board "
            f"point(s) lie beyond it (up to {far:.0f} px){seen}: the fit folds inside its own data")


def tilt_spread_deg(fit: Fit) -> float:
    """Largest angle (deg) between the board normals of any two views (Zhang: parallel board
    planes leave the focal length undetermined)."""
    import cv2
    normals = np.array([cv2.Rodrigues(np.asarray(r, float))[0][:, 2] for r in fit.rvecs])
    if len(normals) < 2:
        return 0.0
    cos = np.clip(normals @ normals.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def drop_repeated_views(views: Views) -> Views:
    """Views without the ones that repeat an earlier view (same board points, pixels within
    :data:`SAME_VIEW_RMS_PX` RMS): the same photo given twice, or a camera that did not move."""
    keep = []
    for i in range(len(views)):
        key_i = {tuple(p): k for k, p in enumerate(np.round(views.board_mm[i], 6))}
        repeat = None
        for j in keep:
            if len(views.board_mm[j]) != len(key_i):
                continue
            idx = [key_i.get(tuple(p)) for p in np.round(views.board_mm[j], 6)]
            if None in idx:
                continue
            d = views.pixels[i][idx] - views.pixels[j]
            if np.sqrt(np.mean(np.sum(d ** 2, axis=1))) <= SAME_VIEW_RMS_PX:
                repeat = j
                break
        if repeat is None:
            keep.append(i)
        else:
            log.warning("intrinsics: %s repeats %s (same board points within %g px): dropped",
                        views.names[i], views.names[repeat], SAME_VIEW_RMS_PX)
    return views if len(keep) == len(views) else views.subset(keep)


def refuse_outlier_views(views: Views) -> tuple[Views, list[dict], Fit | None]:
    """Views without those whose points disagree with the others' lens (with at least
    :data:`MIN_VIEWS` views): each view's held-out RMS (its pose fitted with the reference model
    fitted on the other views) above both :data:`OUTLIER_FACTOR` × the median and the median +
    :data:`OUTLIER_MADS` MADs. Returns the kept views, ``{"image", "reason"}`` per refusal and
    the reference fit of all the views with its leave-one-view-out fits (None when not made)."""
    import cv2
    if len(views) < MIN_VIEWS:
        return views, [], None
    try:
        ref = fit_model(views, REFERENCE_MODEL)
    except cv2.error:
        return views, [], None
    leave_one_view_out(views, ref)
    e = ref.lovo_px
    med = float(np.median(e[np.isfinite(e)]))
    mad = 1.4826 * float(np.median(np.abs(e[np.isfinite(e)] - med)))
    limit = max(OUTLIER_FACTOR * med, med + OUTLIER_MADS * mad)
    refused = [{"image": views.names[i], "reason": (
        f"its points disagree with the lens of the other views: held-out RMS {e[i]:.2f} px > "
        f"{limit:.2f} px (the views' median {med:.2f} px); an over-exposed, blurred or misread "
        "view")} for i in range(len(views)) if not e[i] <= limit]
    for r in refused:
        log.warning("intrinsics: %s: %s: view not used", r["image"], r["reason"])
    if not refused:
        return views, [], ref
    gone = {r["image"] for r in refused}
    return views.subset([i for i, n in enumerate(views.names) if n not in gone]), refused, ref


@dataclass
class IntrinsicsReport:
    fit: Fit
    fits: dict
    selected: str
    reason: str
    coverage: dict
    warnings: list = field(default_factory=list)
    views: Views | None = None
    refused_views: list = field(default_factory=list)

    @property
    def usable_downstream(self) -> bool:
        """Whether the session and calibration readers accept this camera and every board point
        used lies in its valid region; the other trust checks are in :attr:`warnings`."""
        return invertibility_problem(self.fit.K, self.fit.dist, self.views.image_size,
                                     points=np.concatenate(self.views.pixels)) is None

    def camera_block(self) -> dict:
        from kinematics.camera import Camera
        f = self.fit
        names = param_names(f.model)
        cam = region_camera(f, self.views) or Camera(f.K, f.dist, self.views.image_size)
        radius = calibrated_radius_px(f, self.views)
        return cam.to_dict(
            covariance={"names": names, "matrix": f.cov.tolist(),
                        "sigma_scale": f.sigma_scale,
                        "method": "Jacobian (residual variance) × leave-one-view-out jackknife scale"},
            std={n: float(s) for n, s in zip(names, np.sqrt(np.diag(f.cov)), strict=True)},
            model=f.model, reprojection_rms_px=f.rms_px, lovo_rms_px=_finite(f.lovo_rms_px),
            views=len(self.views), corners=self.views.n_points,
            coverage={"fraction": self.coverage["fraction"], "corners": self.coverage["corners"],
                      "box_px": self.coverage["box_px"], "radius_px": radius,
                      "beyond_radius": share_beyond(radius, f.K[:2, 2], self.views.image_size)},
            usable_downstream=self.usable_downstream,
            selection={"chosen": self.selected, "reason": self.reason,
                       "candidates": [_candidate(m) for m in self.fits.values()]},
            warnings=list(self.warnings), images=list(self.views.names),
            refused_views=list(self.refused_views))


def _finite(x: float) -> float | None:
    """JSON has no infinity: a leave-one-view-out error that could not be measured is null."""
    return float(x) if np.isfinite(x) else None


def _candidate(f: Fit) -> dict:
    return {"model": f.model, "rms_px": f.rms_px, "lovo_rms_px": _finite(f.lovo_rms_px),
            "fx": float(f.K[0, 0]), "fy": float(f.K[1, 1]), "cx": float(f.K[0, 2]),
            "cy": float(f.K[1, 2]), "sigma_fx": _finite(f.f_sigma[0])}


def perspective_corrected(views: Views) -> Views:
    """Circle grids: dot centroids moved to the images of the dot centres.

    A dot's image centroid is not the image of its centre under perspective (here ~0.07 px for
    tilted views, enough to bias f by several σ). One reference fit (k3) gives each view's
    pose; :func:`perception.sightings.perspective_centre` computes each dot's offset from it.
    """
    import cv2
    from kinematics.camera import Camera
    from perception.sightings import RoundTarget, perspective_centre
    ref = fit_model(views, REFERENCE_MODEL)
    camera = Camera(ref.K, ref.dist, views.image_size)
    moved = []
    for pix, rvec, tvec in zip(views.pixels, ref.rvecs, ref.tvecs, strict=True):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec
        moved.append(np.array([perspective_centre(RoundTarget(u, v, 0.0, 0.0), views.dot_mm, camera, T,
                                                  iterations=1) for u, v in pix]))
    return Views(moved, views.board_mm, views.names, views.image_size, views.dot_mm)


def calibrate_views(views: Views, model: str | None = None,
                    candidates=MODEL_NAMES) -> IntrinsicsReport:
    """Fit the candidates, select (or use the forced ``model``), scale σ, run the trust checks."""
    views = drop_repeated_views(views)
    if len(views) < MIN_VIEWS_USABLE:
        raise CalibrationFailed(f"{len(views)} distinct views; at least {MIN_VIEWS_USABLE} are needed")
    if views.dot_mm:
        views = perspective_corrected(views)
    all_views = views
    views, refused, reference = refuse_outlier_views(views)
    import cv2
    fits = {}
    for m in candidates:
        try:
            f = fit_model(views, m)
        except cv2.error as exc:
            log.warning("intrinsics: model %s could not be fitted: %s", m, exc.err)
            continue
        f.cov = covariance(f, views)
        leave_one_view_out(views, f)
        f.sigma_scale = jackknife_scale(f)
        f.cov = f.cov * f.sigma_scale ** 2
        fits[m] = f
    if not fits or (model and model not in fits):
        raise CalibrationFailed(f"OpenCV could not fit {model or 'any model'} to these "
                                f"{len(views)} views")
    selected, reason = select_model(fits)
    chosen = fits[model] if model else fits[selected]
    cover = coverage(views)
    warns = trust_warnings(chosen, views, cover, fits, selected)
    from perception.intrinsics_mixed import two_cameras_problem
    # on every view: the refused ones may be the second camera's
    mixed = two_cameras_problem(*((all_views, reference) if reference else (views, chosen)))
    warns += [mixed] if mixed else []
    for w in warns:                 # the caller shows them (the CLI's summary, once)
        log.debug("intrinsics: %s", w)
    _say_valid_region(chosen, views)
    return IntrinsicsReport(chosen, fits, selected, reason, cover, warns, views, refused)


def _say_valid_region(fit: Fit, views: Views) -> None:
    """Log where downstream will use the lens when that is less than the whole image."""
    cam = region_camera(fit, views)
    if cam is None or cam.valid_radius_px is None:
        return                              # the whole image, or a trust warning says why not
    folds = checked_camera(fit.K, fit.dist, views.image_size).valid_radius_px
    why = ("the lens inverts monotonically" if folds is not None and folds <= cam.valid_radius_px
           else "the board points reach")
    log.warning("intrinsics: the lens is used only within %.1f px of the principal point (as far "
                "as %s; valid_radius_px in the camera file): calibrate, predict and the runtime "
                "refuse pixels beyond", cam.valid_radius_px, why)


def detect_views(board, images: list, dot_mm: float | None = None) -> Views:
    """Views from (name, greyscale image) pairs; images without a usable board are skipped.
    The views must share one image size (that of the first view with a board: an image
    without one, e.g. OpenCV's right.jpg among its right*.jpg, is skipped whatever its size).
    ``dot_mm``: circle grids' dot diameter (enables the perspective correction)."""
    pixels, board_mm, names, size = [], [], [], None
    for name, img in images:
        h, w = img.shape[:2]
        det = board.detect(img)
        if det.refused:
            log.warning("intrinsics: %s: %s: view not used", name, det.refused)
            continue
        if len(det) < MIN_POINTS_PER_VIEW:
            log.warning("intrinsics: %s: board not found%s: view not used", name,
                        _not_found_reason(board, img, len(det)))
            continue
        if size is None:
            size = (w, h)
        elif size != (w, h):
            from calib.errors import InputError
            raise InputError(f"image size {w}×{h} differs from {size[0]}×{size[1]} of {names[0]}, "
                             "the first view with a board: give the photos of one camera at one "
                             "resolution", source=name)
        pixels.append(det.pixels)
        board_mm.append(det.board_mm)
        names.append(name)
    if size is None and images:
        size = tuple(images[0][1].shape[1::-1])
    return Views(pixels, board_mm, names, size, dot_mm if board.kind in ("circles", "acircles") else None)


SATURATED_SHARE = 0.25        # of a view's pixels at ≥ 250 (or ≤ 5) grey: said when no board is found
READABLE_MARKER_PX = 12.0     # ChArUco markers smaller are not read (even enlarged ×2; measured)
BLURRED_EDGE_PX = 4.0         # a view whose sharpest edges are wider than this: said likewise


def _not_found_reason(board, img, n_points: int) -> str:
    """What may explain a view without a board: too few points, saturation, blur, and for grid
    boards that every point must be in view."""
    out = [f" ({n_points} of at least {MIN_POINTS_PER_VIEW} points)"] if n_points else []
    g = img.astype(np.float32)
    for share, what in ((np.mean(img >= 250), "over-exposed"), (np.mean(img <= 5), "under-exposed")):
        if share > SATURATED_SHARE:
            out.append(f"; {what}: {share:.0%} of its pixels are saturated")
    width = edge_width_px(g)
    if width is None:
        out.append(f"; flat: no edges at all (grey {np.median(img):.0f} almost everywhere)")
    elif width > BLURRED_EDGE_PX:
        out.append(f"; blurred: its sharpest edges are {width:.1f} px wide")
    if board.kind == "charuco":
        out.append(_marker_reason(board, img))
    else:
        what = {"chessboard": "a chessboard", "circles": "a circle grid",
                "acircles": "an asymmetric circle grid"}[board.kind]
        out.append(f"; {what} is found only with all its points in view and "
                   f"--squares as printed ({board.squares[0]} {board.squares[1]})")
    return "".join(out)


def _marker_reason(board, img) -> str:
    """ChArUco: how many markers are read and how large they are, when that explains a miss."""
    from perception.boards import SMALL_MARKER_PX
    sides = board.marker_sides_px(img)
    if len(sides) == 0:
        return f"; no {board.dictionary} marker read"
    side = float(np.median(sides))
    if side >= SMALL_MARKER_PX:
        return ""
    return (f"; its markers are small: {side:.0f} px per side ({len(sides)} read), and markers "
            f"under about {READABLE_MARKER_PX:g} px are not read: photograph the board larger")


def edge_width_px(img) -> float | None:
    """Width (px) of the image's sharpest edges: the contrast (2nd–98th percentile of grey)
    over the 99.5th percentile of the gradient (a step blurred by a Gaussian of σ gives ≈ 2.5 σ);
    None for a flat image (no gradient at that percentile: no edges to measure)."""
    import cv2
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    lo, hi = np.percentile(img, [2, 98])
    steep = float(np.percentile(np.hypot(gx, gy), 99.5))
    return float(hi - lo) / steep if steep > 0 else None


def coverage_plot(report: IntrinsicsReport, path) -> None:
    """PNG: covered cells shaded, every view's points, corners and fraction in the title."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    v = report.views
    w, h = v.image_size
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w + 0.6))
    ax.imshow(np.asarray(report.coverage["cells"], float), extent=(0, w, h, 0), cmap="Greens",
              vmin=0, vmax=2.5, alpha=0.8)
    for name, p in zip(v.names, v.pixels, strict=True):
        ax.plot(p[:, 0], p[:, 1], ".", ms=3, label=Path(str(name)).name[-24:])
    radius = calibrated_radius_px(report.fit, v)
    ax.add_patch(plt.Circle(tuple(report.fit.K[:2, 2]), radius, fill=False, ls="--", color="k"))
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    share = share_beyond(radius, report.fit.K[:2, 2], v.image_size)
    ax.set_title(f"{report.fit.model}: {len(v)} views, {v.n_points} points, "
                 f"{report.coverage['fraction']:.0%} of cells covered\ncalibrated radius "
                 f"{radius:.0f} px (dashed): {share:.0%} of the image beyond", fontsize=9)
    if len(v) <= 12:
        ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
