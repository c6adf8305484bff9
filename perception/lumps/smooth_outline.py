"""A veined lump's vein pockets filled up to a smooth fit of its outline
(:func:`fill_outline_notches`).

Where a vein reaches a lump's outline its grey comes within a few levels of the belt's, and
the cut leaves a pocket there. :func:`.veins.vein_patches` takes the pockets narrower than its
closing; a vein that runs along the outline or meets it at a junction leaves a wider, shallow
one (mouths 30–60 px, 5–16 px deep on the dark belt), which a wider closing cannot take
without the outline's real bays. The outline itself is smooth over a scale much larger than a
vein (a lump's outline bends over tens of pixels, a vein is a few pixels wide): so the mask's
outline is fitted, as its radius around its centroid against the angle, by a short Fourier
series, robustly (the bins far inside the fit, the pockets, and those far outside it, bumps,
left out and the fit repeated), and the pixels between the mask and the fitted outline where
the mask lies well inside it are the lump's.
"""
from __future__ import annotations

import functools

import numpy as np

ANGLE_BINS = 720          # the outline's radius is taken per half degree
FIT_ROUNDS = 6


@functools.lru_cache(maxsize=8)
def _harmonics(bins: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres (bins,) rad in −π…π, the Fourier design matrix (bins, 2 · order + 1))."""
    angle = (np.arange(bins) + 0.5) * (2 * np.pi / bins) - np.pi
    k = np.arange(1, order + 1)[None, :] * angle[:, None]
    return angle, np.hstack([np.ones((bins, 1)), np.cos(k), np.sin(k)])


def _bins(dx: np.ndarray, dy: np.ndarray, bins: int) -> np.ndarray:
    return ((np.arctan2(dy, dx) + np.pi) * (bins / (2 * np.pi))).astype(np.intp) % bins


def fitted_radius(outline: np.ndarray, centre: tuple[float, float], order: int,
                  inside_px: float, outside_px: float, bins: int = ANGLE_BINS
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The outline ((N, 2) px) as its radius around ``centre`` per angle bin, the largest of
    its pixels' in each (the outer envelope), and a Fourier series of ``order`` fitted to it
    by least squares, repeated with the bins more than ``inside_px`` inside the fit or more
    than ``outside_px`` outside it left out, until they no longer change. Returns (the bins'
    centre angles, the fit's radius per bin, the envelope's radius (NaN where no pixel
    falls)) or None (too few bins for the series)."""
    dx, dy = outline[:, 0] - centre[0], outline[:, 1] - centre[1]
    envelope = np.full(bins, -np.inf)
    np.maximum.at(envelope, _bins(dx, dy, bins), np.hypot(dx, dy))
    have = np.isfinite(envelope)
    if np.count_nonzero(have) < 4 * order + 8:
        return None
    angle, design = _harmonics(bins, order)
    use = have
    for _ in range(FIT_ROUNDS):
        coef = np.linalg.lstsq(design[use], envelope[use], rcond=None)[0]
        fit = design @ coef
        off = envelope - fit
        again = have & (off > -inside_px) & (off < outside_px)
        if np.array_equal(again, use):
            break
        use = again
    return angle, fit, np.where(have, envelope, np.nan)


def fill_outline_notches(refined: np.ndarray, grown: np.ndarray, order: int,
                         inside_px: float, outside_px: float, depth_px: float,
                         least_px: int) -> np.ndarray:
    """``refined`` (uint8 ∈ {0, 255}, one lump) with its outline's pockets filled: the
    pixels (within ``grown``) between it and its fitted outline (:func:`fitted_radius` of
    its longest outer outline around its centroid) in the angle bins where the mask lies
    more than ``inside_px`` inside the fit, taken in pieces (8-connected) of at least
    ``least_px`` pixels that reach at least ``depth_px`` inside the fit somewhere. The same
    array if nothing is added, else a new one."""
    import cv2
    contours = cv2.findContours(refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
    if not contours:
        return refined
    outline = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    m = cv2.moments(refined, binaryImage=True)
    if m["m00"] <= 0:
        return refined
    centre = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    fitted = fitted_radius(outline, centre, order, inside_px, outside_px)
    if fitted is None:
        return refined
    angle, fit, envelope = fitted
    deficit = np.nan_to_num(fit - envelope, nan=0.0)     # px the mask lies inside the fit
    notch = deficit > inside_px
    if not notch.any():
        return refined
    polygon = np.stack([centre[0] + fit * np.cos(angle), centre[1] + fit * np.sin(angle)], 1)
    inside_fit = np.zeros_like(refined)
    cv2.fillPoly(inside_fit, [np.rint(polygon - 0.5).astype(np.int32).reshape(-1, 1, 2)], 255)
    gain = cv2.bitwise_and(cv2.subtract(inside_fit, refined), grown)
    x, y, w, h = cv2.boundingRect(gain)
    if w == 0:
        return refined
    ys, xs = np.nonzero(gain[y:y + h, x:x + w])
    ys, xs = ys + y, xs + x
    where = _bins(xs - centre[0], ys - centre[1], angle.size)
    keep = notch[where]
    if not keep.any():
        return refined
    ys, xs, where = ys[keep], xs[keep], where[keep]
    pocket = np.zeros((h, w), np.uint8)
    pocket[ys - y, xs - x] = 255
    n, lab = cv2.connectedComponents(pocket, connectivity=8)
    label = lab[ys - y, xs - x]
    size = np.bincount(label, minlength=n)
    deepest = np.zeros(n)
    np.maximum.at(deepest, label, deficit[where])
    take = (size >= least_px) & (deepest >= depth_px)
    take[0] = False
    if not take.any():
        return refined
    out = refined.copy()
    sel = take[label]
    out[ys[sel], xs[sel]] = 255
    return out
