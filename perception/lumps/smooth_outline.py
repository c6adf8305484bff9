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
        kept = np.flatnonzero(use)      # (take: 9× faster than a boolean index, same rows)
        rows = design.take(kept, axis=0)    # least squares by its normal equations (33 × 33)
        coef = np.linalg.solve(rows.T @ rows, rows.T @ envelope[kept])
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
    its longest outer outline around that outline's centroid) in the angle bins where the
    mask lies more than ``inside_px`` inside the fit, taken in pieces (8-connected) of at
    least ``least_px`` pixels that reach at least ``depth_px`` inside the fit somewhere.
    Worked out per run of such bins, in the box of its sector of the ring between the
    mask's least radius there and the fit. The same array if nothing is added, else a new
    one."""
    import cv2
    contours = cv2.findContours(refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
    if not contours:
        return refined
    longest = max(contours, key=len)
    m = cv2.moments(longest)
    if m["m00"] <= 0:
        return refined
    centre = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    fitted = fitted_radius(longest.reshape(-1, 2).astype(np.float64), centre, order,
                           inside_px, outside_px)
    if fitted is None:
        return refined
    angle, fit, envelope = fitted
    deficit = np.nan_to_num(fit - envelope, nan=0.0)     # px the mask lies inside the fit
    notch = deficit > inside_px
    out = refined
    deep = deficit >= depth_px     # a run without such a bin has no piece that deep: skipped
    for first, last in _runs(notch):
        if (deep[first:last + 1].any() if last >= first
                else deep[first:].any() or deep[:last + 1].any()):
            out = _fill_sector(out, refined, grown, centre, angle, fit, envelope, deficit,
                               (first, last), depth_px, least_px)
    return out


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """The runs (first, last bin, inclusive; last < first where a run wraps round) of set
    ``flags`` on a circle of bins."""
    if not flags.any():
        return []
    if flags.all():
        return [(0, flags.size - 1)]
    start = int(np.argmin(flags))                 # a clear bin: no run wraps past it
    rolled = np.concatenate([[0], np.roll(flags, -start).astype(np.int8), [0]])
    step = np.diff(rolled)
    firsts, ends = np.nonzero(step == 1)[0], np.nonzero(step == -1)[0]
    return [((a + start) % flags.size, (b - 1 + start) % flags.size)
            for a, b in zip(firsts, ends, strict=True)]


def _fill_sector(out, refined, grown, centre, angle, fit, envelope, deficit, run, depth_px,
                 least_px):
    """:func:`fill_outline_notches` in one run of pocket bins (``run``: first, last)."""
    import cv2
    first, last = run
    bins = np.arange(first, last + 1 if last >= first else last + 1 + angle.size) % angle.size
    inner = max(float(np.nanmin(envelope[bins])) - 2.0, 0.0)
    drawn = np.concatenate([[bins[0] - 1], bins, [bins[-1] + 1]]) % angle.size   # a bin more
    cos, sin = np.cos(angle[drawn]), np.sin(angle[drawn])                      # each side
    ring = np.concatenate([np.stack([centre[0] + fit[drawn] * cos, centre[1] + fit[drawn] * sin],
                                    1),
                           np.stack([centre[0] + inner * cos, centre[1] + inner * sin], 1)[::-1]])
    H, W = refined.shape
    x0, y0 = (max(0, int(np.floor(v)) - 1) for v in ring.min(0))
    x1, y1 = min(W, int(np.ceil(ring[:, 0].max())) + 2), min(H, int(np.ceil(ring[:, 1].max())) + 2)
    if x1 <= x0 or y1 <= y0:
        return out
    box = np.s_[y0:y1, x0:x1]
    sector = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(sector, [np.rint(ring - 0.5 - [x0, y0]).astype(np.int32).reshape(-1, 1, 2)], 255)
    gain = cv2.bitwise_and(cv2.subtract(sector, refined[box]), grown[box])
    ys, xs = np.nonzero(gain)
    if ys.size < least_px:
        return out
    where = _bins(xs + x0 - centre[0], ys + y0 - centre[1], angle.size)
    keep = deficit[where] > 0
    inside = np.zeros(angle.size, bool)
    inside[bins] = True
    keep &= inside[where]
    ys, xs, where = ys[keep], xs[keep], where[keep]
    if ys.size < least_px:
        return out
    pocket = np.zeros_like(gain)
    pocket[ys, xs] = 255
    n, lab = cv2.connectedComponents(pocket, connectivity=8)
    label = lab[ys, xs]
    size = np.bincount(label, minlength=n)
    deepest = np.zeros(n)
    np.maximum.at(deepest, label, deficit[where])
    take = (size >= least_px) & (deepest >= depth_px)
    take[0] = False
    if not take.any():
        return out
    if out is refined:
        out = refined.copy()
    sel = take[label]
    out[ys[sel] + y0, xs[sel] + x0] = 255
    return out
