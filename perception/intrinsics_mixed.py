"""Photos of two cameras mixed in one ``sortcal intrinsics`` run (docs/spec.md §13).

One camera's views agree on one focal length; two cameras' views do not, and the joint fit is a
compromise that fits neither (its σ(f) is large and nothing else says why). The test:

1. a first split of the views in two groups by their jackknife pseudo-values of fx (the
   leave-one-view-out fits already made: the outlier check's k3 on every view, or with fewer
   views than it needs the chosen model's): the split of the sorted values with the least
   within-group spread, each group at least :data:`MIN_GROUP_VIEWS` views;
2. each group fitted alone, then every view moved to the group whose lens predicts it better
   (its pose fitted with that group's intrinsics), up to :data:`REASSIGN_ROUNDS` times;
3. two cameras when the groups' fx, fy, cx or cy differ by more than :data:`SPLIT_SIGMA` times
   their combined σ (Jacobian, residual-variance scaled) **and** the joint fit's RMS exceeds the
   groups' pooled RMS by more than :data:`SPLIT_RMS_RATIO` (one lens fits the views much worse
   than two: an effect size, because on real photos of one camera the best split of the views
   lowers the RMS a little and moves the intrinsics by several optimistic Jacobian σ).

Measured (``python -m studies.bench.intrinsics_mixed --rendered``; the real sets and the
simulated 10 / 30 % also in tests/test_intrinsics_mixed.py): OpenCV's left and right chessboard
photos, each one camera, give at most 8.1 σ (cx of the right) and RMS ratios 1.05 / 1.07; the
two sets mixed (two cameras of one model, f 0.8 % apart, principal points 15 px apart) 27 σ and
1.32, split exactly. Two cameras whose f differs by 3 / 10 / 30 %: rendered (corner error
0.02 px) 57 / 195 / 476 σ and 1.85 / 5.5 / 14, all flagged; projected points with 0.05 px of
noise per axis 16 / 54 / 111 σ and 1.09 / 1.80 / 3.7 (3 % not flagged); with 0.11 px, the real
photos' level, 7 / 24 / 51 σ and 1.02 / 1.20 / 1.9: **10 % is on the threshold, not flagged**
(the ratio is an effect size against the corners' noise; one real camera's best split already
gives 1.07). The test adds 0.1–0.2 s of CPU to a calibration of 13–26 views (its joint fit and
leave-one-view-out fits are the outlier check's). With fewer than 2 × :data:`MIN_GROUP_VIEWS`
views there is no test (the four real ChArUco photos).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

MIN_GROUP_VIEWS = 3
REASSIGN_ROUNDS = 3
SPLIT_SIGMA = 15.0
SPLIT_RMS_RATIO = 1.2


def first_split(fit, n: int) -> list[int] | None:
    """Indices of the lower group of the sorted fx pseudo-values (None: too few views)."""
    jk = fit.jackknife[:, 0] if fit.jackknife is not None else None
    if jk is None or n < 2 * MIN_GROUP_VIEWS or not np.all(np.isfinite(jk)):
        return None
    pseudo = n * fit.K[0, 0] - (n - 1) * jk
    order = np.argsort(pseudo)
    spread = [np.var(pseudo[order[:k]]) * k + np.var(pseudo[order[k:]]) * (n - k)
              for k in range(MIN_GROUP_VIEWS, n - MIN_GROUP_VIEWS + 1)]
    k = MIN_GROUP_VIEWS + int(np.argmin(spread))
    return sorted(int(i) for i in order[:k])


def _group_fits(views, group: list[int], model: str):
    from perception.intrinsics import covariance, fit_model
    other = [i for i in range(len(views)) if i not in set(group)]
    fits = []
    for idx in (group, other):
        sub = views.subset(idx)
        f = fit_model(sub, model)
        f.cov = covariance(f, sub)
        fits.append(f)
    return fits, other


def _reassigned(views, fits) -> list[int]:
    """Views whose points the first group's lens predicts better than the second's."""
    from perception.intrinsics import view_rms
    return [i for i in range(len(views))
            if view_rms(fits[0].K, fits[0].dist, views.board_mm[i], views.pixels[i])
            <= view_rms(fits[1].K, fits[1].dist, views.board_mm[i], views.pixels[i])]


@dataclass
class Split:
    """The best split of the views in two groups and what it says (:func:`two_camera_split`)."""
    groups: tuple[list[int], list[int]]
    fits: tuple                 # each group's own fit (its ``cov``: Jacobian)
    z: np.ndarray               # |fx, fy, cx, cy of one − the other| / their combined σ
    joint_rms_px: float         # the one lens of every view
    pooled_rms_px: float        # the two groups' lenses, pooled

    @property
    def rms_ratio(self) -> float:
        return self.joint_rms_px / self.pooled_rms_px if self.pooled_rms_px > 0 else np.inf

    @property
    def two_cameras(self) -> bool:
        return bool(np.max(self.z) > SPLIT_SIGMA and self.rms_ratio > SPLIT_RMS_RATIO)


def two_camera_split(views, fit) -> Split | None:
    """The split of ``views`` (``fit``: their joint fit with its leave-one-view-out fits) into
    the two groups that look most like two cameras; None when there are too few views."""
    import cv2
    n = len(views)
    group = first_split(fit, n)
    if group is None:
        return None
    model = "k1k2" if fit.model == "k1k2" else "k3"      # groups of 3 views: no richer model
    try:
        for _ in range(REASSIGN_ROUNDS):
            fits, other = _group_fits(views, group, model)
            moved = _reassigned(views, fits)
            if moved == group or not MIN_GROUP_VIEWS <= len(moved) <= n - MIN_GROUP_VIEWS:
                break
            group = moved
        fits, other = _group_fits(views, group, model)
    except cv2.error as exc:
        log.info("two-camera test: a group could not be fitted: %s", exc.err)
        return None
    a, b = fits
    z = np.abs(_intrinsics(a) - _intrinsics(b)) / np.hypot(_sigma(a), _sigma(b))
    counts = [sum(len(views.pixels[i]) for i in g) for g in (group, other)]
    pooled = float(np.sqrt((a.rms_px ** 2 * counts[0] + b.rms_px ** 2 * counts[1]) / sum(counts)))
    split = Split((group, other), (a, b), z, float(fit.rms_px), pooled)
    log.info("two-camera test: fx fy cx cy %s vs %s (%s σ), RMS joint %.3f / groups %.3f px",
             np.round(_intrinsics(a), 2), np.round(_intrinsics(b), 2), np.round(z, 1),
             split.joint_rms_px, pooled)
    return split


def two_cameras_problem(views, fit) -> str | None:
    """The warning when the views look like two cameras' (None when they do not, or when there
    are too few views to tell)."""
    split = two_camera_split(views, fit)
    if split is None or not split.two_cameras:
        return None
    names = [", ".join(_short(views.names[i]) for i in g) for g in split.groups]
    worst = ("fx", "fy", "cx", "cy")[int(np.argmax(split.z))]
    pair = " and ".join(f"fx {f.K[0, 0]:.1f} ± {f.f_sigma[0]:.1f}, (cx, cy) ({f.K[0, 2]:.1f}, "
                        f"{f.K[1, 2]:.1f})" for f in split.fits)
    return (f"the views look like two cameras (views {names[0]} against {names[1]}): fitted "
            f"alone they give {pair} px ({np.max(split.z):.0f} σ apart in {worst}), and one lens "
            f"fits them with {split.rms_ratio:.2f} × the RMS of two ({split.joint_rms_px:.3f} "
            f"against {split.pooled_rms_px:.3f} px): give the photos of one camera at one focus "
            "and zoom")


def _intrinsics(fit) -> np.ndarray:
    return np.array([fit.K[0, 0], fit.K[1, 1], fit.K[0, 2], fit.K[1, 2]])


def _sigma(fit) -> np.ndarray:
    return np.sqrt(np.clip(np.diag(fit.cov)[:4], 0.0, None))


def _short(name) -> str:
    from pathlib import Path
    return Path(str(name)).name
