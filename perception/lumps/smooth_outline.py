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
def _directions(bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bin centres (bins,) rad in −π…π, their cosines, their sines), read-only."""
    angle = (np.arange(bins) + 0.5) * (2 * np.pi / bins) - np.pi
    out = angle, np.cos(angle), np.sin(angle)
    for a in out:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _harmonics(bins: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres (bins,) rad in −π…π, the Fourier design matrix (bins, 2 · order + 1))."""
    angle = _directions(bins)[0]
    k = np.arange(1, order + 1)[None, :] * angle[:, None]
    design = np.hstack([np.ones((bins, 1)), np.cos(k), np.sin(k)])
    design.setflags(write=False)
    return angle, design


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
    Worked out per run of such bins (a run none of whose bins is that deep has no such
    piece: skipped), in its sector of the ring between the mask's least radius there and
    the fit (:func:`_sectors`), the pieces of each run apart. The same array if nothing is
    added, else a new one."""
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
    _, fit, envelope = fitted
    deficit = np.nan_to_num(fit - envelope, nan=0.0)     # px the mask lies inside the fit
    start, firsts, ends = _runs(deficit > inside_px)
    deep = np.concatenate([[0], np.cumsum(np.roll(deficit >= depth_px, -start))])
    reaches = deep[ends] > deep[firsts]
    if not reaches.any():
        return refined
    runs = _Runs(start, firsts[reaches], ends[reaches], fit.size)
    ys, xs, run = _sector_pixels(refined, grown, runs, _sectors(centre, fit, envelope, runs))
    where = _bins(xs - centre[0], ys - centre[1], fit.size)
    keep = (runs.of_bin()[where] == run) & (deficit[where] > 0)   # each pixel in its own run
    ys, xs, run, where = ys[keep], xs[keep], run[keep], where[keep]
    piece = _pieces(ys, xs, run, runs.count, least_px)
    if piece is None:
        return refined
    size = np.bincount(piece)
    deepest = np.zeros(size.size)
    np.maximum.at(deepest, piece, deficit[where])
    take = (size >= least_px) & (deepest >= depth_px)
    take[0] = False
    sel = take[piece]
    if not sel.any():
        return refined
    out = refined.copy()
    out[ys[sel], xs[sel]] = 255
    return out


def _runs(flags: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """The runs of set ``flags`` on a circle of bins, on the circle turned to start at a clear
    bin ``start`` (bin 0 if none is): (``start``, each run's first and its end (one past its
    last) there). Run j's bins are ``(start + arange(firsts[j], ends[j])) % flags.size``."""
    if flags.all():
        return 0, np.array([0]), np.array([flags.size])
    start = int(np.argmin(flags))                 # a clear bin: no run wraps past it
    step = np.diff(np.roll(flags, -start).astype(np.int8), prepend=0, append=0)
    return start, np.flatnonzero(step == 1), np.flatnonzero(step == -1)


class _Runs:
    """Runs of bins on a circle of ``bins`` (:func:`_runs`): their bins, each with one more
    each side, and each bin's run."""

    def __init__(self, start: int, firsts: np.ndarray, ends: np.ndarray, bins: int):
        self.start, self.firsts, self.ends, self.bins = start, firsts, ends, bins
        self.count = firsts.size

    def spans(self, more: int) -> tuple[np.ndarray, np.ndarray]:
        """(every run's bins with ``more`` more each side, run after run; each one's count)."""
        sizes = self.ends - self.firsts + 2 * more
        run = np.repeat(np.arange(self.count), sizes)
        offset = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        rolled = np.arange(sizes.sum()) - offset[run] + self.firsts[run] - more
        return (rolled + self.start) % self.bins, sizes

    def of_bin(self) -> np.ndarray:
        """Each bin's run (−1: none)."""
        bins, sizes = self.spans(0)
        out = np.full(self.bins, -1, np.intp)
        out[bins] = np.repeat(np.arange(self.count), sizes)
        return out


def _sectors(centre, fit, envelope, runs: _Runs) -> list[tuple[tuple[int, int, int, int],
                                                                np.ndarray]]:
    """Each run's sector of the ring between the mask's least radius in it (less 2 px) and
    the fit, over its bins and one more each side: (its box x0, y0, x1, y1 (the image's
    rows and columns before clipping), its polygon (M, 1, 2) int32 in the box)."""
    drawn, sizes = runs.spans(1)
    run = np.repeat(np.arange(runs.count), sizes)
    bins, inner_sizes = runs.spans(0)
    least = np.fmin.reduceat(envelope[bins], np.concatenate([[0], np.cumsum(inner_sizes)[:-1]]))
    inner = np.maximum(least - 2.0, 0.0)[run]
    _, cos, sin = _directions(fit.size)
    cos, sin = cos[drawn], sin[drawn]
    outer = np.stack([centre[0] + fit[drawn] * cos, centre[1] + fit[drawn] * sin], 1)
    inward = np.stack([centre[0] + inner * cos, centre[1] + inner * sin], 1)
    at = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    low = np.minimum(np.minimum.reduceat(outer, at), np.minimum.reduceat(inward, at))
    high = np.maximum(np.maximum.reduceat(outer, at), np.maximum.reduceat(inward, at))
    x0y0 = np.maximum(np.floor(low).astype(np.intp) - 1, 0)
    x1y1 = np.ceil(high).astype(np.intp) + 2
    corner = x0y0[run]
    outer = np.rint(outer - 0.5 - corner).astype(np.int32)
    inward = np.rint(inward - 0.5 - corner).astype(np.int32)
    out = []
    for j, (a, n) in enumerate(zip(at.tolist(), sizes.tolist(), strict=True)):
        ring = np.concatenate([outer[a:a + n], inward[a:a + n][::-1]])
        out.append(((*x0y0[j].tolist(), *x1y1[j].tolist()), ring.reshape(-1, 1, 2)))
    return out


def _sector_pixels(refined, grown, runs: _Runs, sectors) -> tuple[np.ndarray, ...]:
    """The pixels (within ``grown``, not ``refined``'s) of each run's sector polygon: (rows,
    columns, the run's index), run after run."""
    import cv2
    H, W = refined.shape
    found, run = [np.empty((0, 2), np.int32)], [np.empty(0, np.intp)]
    for j, ((x0, y0, x1, y1), ring) in enumerate(sectors):
        x1, y1 = min(W, x1), min(H, y1)
        if x1 <= x0 or y1 <= y0:
            continue
        sector = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(sector, [ring], 255)
        gain = cv2.findNonZero(cv2.bitwise_and(cv2.subtract(sector, refined[y0:y1, x0:x1]),
                                               grown[y0:y1, x0:x1]))
        if gain is not None:
            found.append(gain.reshape(-1, 2) + np.array([x0, y0], np.int32))
            run.append(np.full(len(gain), j, np.intp))
    found = np.concatenate(found).astype(np.intp)
    return found[:, 1], found[:, 0], np.concatenate(run)


def _pieces(ys, xs, run, runs: int, least_px: int) -> np.ndarray | None:
    """Each pixel's piece (8-connected among its own run's pixels; pixels ordered by run):
    labels 1… over all runs, 0 for the pixels of runs with fewer than ``least_px`` (none of
    their pieces could be that large); None if no run has as many."""
    import cv2
    counts = np.bincount(run, minlength=runs)
    if not (counts >= least_px).any():
        return None
    piece = np.zeros(ys.size, np.intp)
    base, a = 0, 0
    for n in counts.tolist():
        if n >= least_px:
            y, x = ys[a:a + n], xs[a:a + n]
            y0, x0 = int(y.min()), int(x.min())
            pocket = np.zeros((int(y.max()) - y0 + 1, int(x.max()) - x0 + 1), np.uint8)
            pocket[y - y0, x - x0] = 255
            labels, lab = cv2.connectedComponents(pocket, connectivity=8)
            piece[a:a + n] = lab[y - y0, x - x0] + base
            base += labels - 1
        a += n
    return piece
