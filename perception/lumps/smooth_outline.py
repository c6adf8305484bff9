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
def _directions(bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres (bins,) rad in −π…π, their unit vectors (bins, 2): cos, sin), read-only."""
    angle = (np.arange(bins) + 0.5) * (2 * np.pi / bins) - np.pi
    out = angle, np.stack([np.cos(angle), np.sin(angle)], 1)
    for a in out:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=32)
def _harmonics(bins: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres (bins,) rad in −π…π, the Fourier design matrix (bins, 2 · order + 1))."""
    angle = _directions(bins)[0]
    k = np.arange(1, order + 1)[None, :] * angle[:, None]
    design = np.hstack([np.ones((bins, 1)), np.cos(k), np.sin(k)])
    design.setflags(write=False)
    return angle, design


@functools.lru_cache(maxsize=32)
def _products(bins: int, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The normal matrix of :func:`_harmonics`' series over any set of bins from that set's
    sums of cos m θ and sin m θ (m = 0…2 · order): a product of two of the series' terms is
    half a sum or difference of two such (cos a cos b = (cos(a − b) + cos(a + b)) / 2, sin a
    sin b = (cos(a − b) − cos(a + b)) / 2, cos a sin b = (sin(a + b) − sin(a − b)) / 2).
    Returns (the table (bins, 2 (2 · order + 1)): cos m θ, then sin m θ; per entry of the
    matrix, the two sums' columns and the second's sign), read-only."""
    angle = _directions(bins)[0]
    m = np.arange(2 * order + 1)
    table = np.hstack([np.cos(m * angle[:, None]), np.sin(m * angle[:, None])])
    k = np.concatenate([np.arange(order + 1), np.arange(1, order + 1)])   # each term's m
    sine = np.arange(2 * order + 1) > order                                # ... a sine?
    a, b = k[:, None], k[None, :]
    sa, sb = sine[:, None], sine[None, :]
    same = sa == sb
    sines = m.size                                       # where the sines begin in the table
    first = np.where(same, np.abs(a - b), a + b + sines)
    second = np.where(same, a + b, np.abs(a - b) + sines)
    sign = np.where(same, np.where(sa, -1.0, 1.0), np.sign(a - b) * np.where(sa, 1.0, -1.0))
    out = table, first, second, sign
    for x in out:
        x.setflags(write=False)
    return out


def _bins(dx: np.ndarray, dy: np.ndarray, bins: int) -> np.ndarray:
    return ((np.arctan2(dy, dx) + np.pi) * (bins / (2 * np.pi))).astype(np.intp) % bins


def fitted_radius(outline: np.ndarray, centre: tuple[float, float], order: int,
                  inside_px: float, outside_px: float, bins: int = ANGLE_BINS,
                  bridged: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The outline ((N, 2) px) as its radius around ``centre`` per angle bin, the largest of
    its pixels' in each (the outer envelope), and a Fourier series of ``order`` fitted to it
    by least squares, repeated with the bins more than ``inside_px`` inside the fit or more
    than ``outside_px`` outside it left out, until they no longer change. Returns (the bins'
    centre angles, the fit's radius per bin, the envelope's radius (NaN where no pixel
    falls)) or None (too few bins for the series). ``bridged``: the bins where no pixel falls
    are fitted to the envelope interpolated across them (a gap left open lets the series swing
    freely there), and get no envelope (NaN) in the result."""
    dx, dy = outline[:, 0] - centre[0], outline[:, 1] - centre[1]
    envelope = np.full(bins, -np.inf)
    np.maximum.at(envelope, _bins(dx, dy, bins), np.hypot(dx, dy))
    have = np.isfinite(envelope)
    gaps = None
    if bridged and 0 < np.count_nonzero(have) < bins:
        gaps = ~have
        at = np.flatnonzero(have)
        envelope[gaps] = np.interp(np.flatnonzero(gaps), at, envelope[at], period=bins)
        have = np.ones(bins, bool)
    if np.count_nonzero(have) < 4 * order + 8:
        return None
    angle, design = _harmonics(bins, order)
    table, first, second, sign = _products(bins, order)
    use = have
    for _ in range(FIT_ROUNDS):     # least squares by its normal equations (33 × 33)
        sums = use.astype(np.float64) @ table
        normal = (sums[first] + sign * sums[second]) * 0.5
        coef = np.linalg.solve(normal, design.T @ np.where(use, envelope, 0.0))
        fit = design @ coef
        off = envelope - fit
        again = have & (off > -inside_px) & (off < outside_px)
        if np.array_equal(again, use):
            break
        use = again
    if gaps is not None:
        have = ~gaps
    return angle, fit, np.where(have, envelope, np.nan)


def fill_outline_notches(refined: np.ndarray, grown: np.ndarray, order: int,
                         inside_px: float, outside_px: float, depth_px: float,
                         least_px: int, wave_px: float = 0.0, least_order: int = 8,
                         leave_out: np.ndarray | None = None) -> np.ndarray:
    """``refined`` (uint8 ∈ {0, 255}, one lump) with its outline's pockets filled: the
    pixels (within ``grown``) between it and its fitted outline (:func:`fitted_radius` of
    its longest outer outline around that outline's centroid) in the angle bins where the
    mask lies more than ``inside_px`` inside the fit, taken in pieces (8-connected) of at
    least ``least_px`` pixels that reach at least ``depth_px`` inside the fit somewhere.
    Worked out per run of such bins (a run none of whose bins is that deep has no such
    piece: skipped), in its sector of the ring between the mask's least radius there and
    the fit (:func:`_sectors`), the pieces of each run apart. ``wave_px`` > 0: the
    series' order is at most π r / ``wave_px`` (r the outline's equivalent radius; at least
    ``least_order``, the renderer's outlines reach harmonic 8), so that it bridges pockets
    about ``wave_px`` wide on any lump (half its shortest wavelength; a fixed order bridges
    π r / order, 20 px on a lump of radius 100 px, where the fit bent into wider pockets).
    ``leave_out``: a mask (uint8) of where the outline is not the lump's own (a touching
    lump's contact): its pixels there are left out, the fit bridges their bins (their
    neighbours' radii interpolated), and those bins get nothing.
    The same array if nothing is added, else a new one."""
    import cv2
    contours = cv2.findContours(refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
    if not contours:
        return refined
    longest = max(contours, key=len)
    m = cv2.moments(longest)
    if m["m00"] <= 0:
        return refined
    centre = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    if wave_px:
        radius = np.sqrt(m["m00"] / np.pi)
        order = int(min(order, max(least_order, round(np.pi * radius / wave_px))))
    points = longest.reshape(-1, 2)
    if leave_out is not None:
        points = points[leave_out[points[:, 1], points[:, 0]] == 0]
    fitted = fitted_radius(points.astype(np.float64), centre, order, inside_px, outside_px,
                           bridged=leave_out is not None)
    if fitted is None:
        return refined
    _, fit, envelope = fitted
    deficit = np.nan_to_num(fit - envelope, nan=0.0)     # px the mask lies inside the fit
    start, firsts, ends = _runs(deficit > inside_px)
    deep = np.cumsum(np.concatenate([[False], deficit[start:] >= depth_px,
                                     deficit[:start] >= depth_px]))   # deep bins before each
    reaches = deep[ends] > deep[firsts]
    if not reaches.any():
        return refined
    runs = _Runs(start, firsts[reaches], ends[reaches], fit.size)
    boxes, polygons = _sectors(centre, fit, envelope, runs, refined.shape)
    ys, xs, run = _sector_pixels(refined, grown, boxes, polygons)
    where = _bins(xs - centre[0], ys - centre[1], fit.size)
    keep = (runs.of_bin()[where] == run) & (deficit[where] > 0)   # each pixel in its own run
    ys, xs, run, where = ys[keep], xs[keep], run[keep], where[keep]
    piece = _pieces(ys, xs, run, boxes, least_px)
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
    turned = np.concatenate([[False], flags[start:], flags[:start], [False]])
    return (start, np.flatnonzero(turned[1:] > turned[:-1]),
            np.flatnonzero(turned[1:] < turned[:-1]))


class _Runs:
    """Runs of bins on a circle of ``circle`` bins (:func:`_runs`: ``start``, ``firsts``,
    ``ends``): ``bins`` every run's bins, run after run, ``sizes`` their counts, ``at`` where
    each run begins in ``bins``."""

    def __init__(self, start: int, firsts: np.ndarray, ends: np.ndarray, circle: int):
        self.start, self.firsts, self.ends, self.circle = start, firsts, ends, circle
        self.count = firsts.size
        self.bins, self.sizes, self.at = self.spans(0)

    def spans(self, more: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(every run's bins with ``more`` more each side, run after run; each one's count;
        where each begins)."""
        sizes = self.ends - self.firsts + 2 * more
        at = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        run = np.repeat(np.arange(self.count), sizes)
        rolled = np.arange(at[-1] + sizes[-1]) + (self.firsts - more - at)[run]
        return (rolled + self.start) % self.circle, sizes, at

    def of_bin(self) -> np.ndarray:
        """Each bin's run (−1: none)."""
        out = np.full(self.circle, -1, np.intp)
        out[self.bins] = np.repeat(np.arange(self.count), self.sizes)
        return out


def _sectors(centre, fit, envelope, runs: _Runs, shape: tuple[int, int]
             ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Each run's sector of the ring between the mask's least radius in it (less 2 px) and
    the fit, over its bins and one more each side: (the boxes (runs, 4) x0, y0, x1, y1 (the
    columns and rows of an image of ``shape`` they span; x1 ≤ x0 or y1 ≤ y0: outside it), the
    polygons (M, 1, 2) int32 in their boxes)."""
    drawn, sizes, at = runs.spans(1)
    run = np.repeat(np.arange(runs.count), sizes)
    inner = np.maximum(np.fmin.reduceat(envelope[runs.bins], runs.at) - 2.0, 0.0)[run]
    unit = _directions(fit.size)[1][drawn]
    outer = np.asarray(centre) + fit[drawn, None] * unit          # (x, y) of each bin drawn
    inward = np.asarray(centre) + inner[:, None] * unit
    low = np.minimum.reduceat(np.minimum(outer, inward), at)
    high = np.maximum.reduceat(np.maximum(outer, inward), at)
    corner = np.maximum(np.floor(low).astype(np.intp) - 1, 0)
    boxes = np.hstack([corner, np.minimum(np.ceil(high).astype(np.intp) + 2, shape[::-1])])
    corner = corner[run]
    outer = np.rint(outer - 0.5 - corner).astype(np.int32)
    inward = np.rint(inward - 0.5 - corner).astype(np.int32)
    return boxes, [np.concatenate([outer[a:b], inward[a:b][::-1]]).reshape(-1, 1, 2)
                   for a, b in zip(at.tolist(), (at + sizes).tolist(), strict=True)]


def _sector_pixels(refined, grown, boxes, polygons) -> tuple[np.ndarray, ...]:
    """The pixels (within ``grown``, not ``refined``'s) of each run's sector polygon
    (:func:`_sectors`): (rows, columns, the run's index), run after run."""
    import cv2
    found, counts = [np.empty((0, 2), np.int32)], []
    for (x0, y0, x1, y1), ring in zip(boxes.tolist(), polygons, strict=True):
        gain = None
        if x1 > x0 and y1 > y0:
            sector = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillPoly(sector, [ring], 255)
            gain = cv2.findNonZero(cv2.bitwise_and(cv2.subtract(sector, refined[y0:y1, x0:x1]),
                                                   grown[y0:y1, x0:x1]))
        if gain is not None:
            found.append(gain.reshape(-1, 2))
        counts.append(0 if gain is None else len(gain))
    run = np.repeat(np.arange(len(counts)), counts)
    found = np.concatenate(found).astype(np.intp) + boxes[run, :2]
    return found[:, 1], found[:, 0], run


def _pieces(ys, xs, run, boxes, least_px: int) -> np.ndarray | None:
    """Each pixel's piece (8-connected among its own run's pixels, in the run's box of
    ``boxes``; pixels ordered by run): labels 1… over all runs, 0 for the pixels of runs
    with fewer than ``least_px`` (none of their pieces could be that large); None if no run
    has as many."""
    import cv2
    counts = np.bincount(run, minlength=len(boxes))
    if not (counts >= least_px).any():
        return None
    piece = np.zeros(ys.size, np.intp)
    base, a = 0, 0
    for n, (x0, y0, x1, y1) in zip(counts.tolist(), boxes.tolist(), strict=True):
        if n >= least_px:
            y, x = ys[a:a + n] - y0, xs[a:a + n] - x0
            pocket = np.zeros((y1 - y0, x1 - x0), np.uint8)
            pocket[y, x] = 255
            labels, lab = cv2.connectedComponents(pocket, connectivity=8)
            piece[a:a + n] = lab[y, x] + base
            base += labels - 1
        a += n
    return piece


WEDGE_PX = 8      # a pair lump's pocket piece this near the other lump: a belt wedge


def fill_pair_pockets(parts: np.ndarray, n: int, halves, grown: np.ndarray, s,
                      boxes=None) -> None:
    """The vein pockets of each veined lump of a touching group (``parts`` uint8 labels 1…n, in
    place) filled as a single lump's are (:func:`fill_outline_notches`, the same settings
    ``s``), with the pixels on no lump (within ``grown``) only, and only the pieces that
    come no nearer another lump than ``WEDGE_PX``: beside the contact the fit of one lump's
    outline bridges the belt wedges between the two lumps, which lie between both (the test
    :func:`.pairs.wedges` makes; the fit stops short of the other lump, so the piece it
    takes of a wedge need not touch it); a vein pocket lies in its own lump. The outline
    that near another lump is the contact, not the lump's smooth outline: left out of the
    fit. A lump is veined if its interior holds veins, as a single lump's
    (:func:`.veins.veined_interior`, from the group's ``halves``, :func:`.bands.group_halves`).
    ``boxes``: per lump a window (y0, y1, x0, x1) px on whole cells that holds all its pixels
    with room to spare, or None (the whole ROI)."""
    import cv2

    from perception.lumps.bands import part_interior
    near = np.ones((2 * WEDGE_PX + 1,) * 2, np.uint8)     # (a square: quick to dilate)
    for p in range(1, n + 1):
        box = boxes[p - 1] if boxes is not None else None
        y0, y1, x0, x1 = box if box is not None else (0, parts.shape[0], 0, parts.shape[1])
        window = parts[y0:y1, x0:x1]
        own = cv2.compare(window, p, cv2.CMP_EQ)
        if part_interior(own, (y0, x0), halves, s.scale) is None:
            continue
        free = cv2.bitwise_and(cv2.compare(window, 0, cv2.CMP_EQ), grown[y0:y1, x0:x1])
        others = cv2.dilate(cv2.bitwise_and(cv2.compare(window, 0, cv2.CMP_GT),
                                            cv2.bitwise_not(own)), near)
        filled = fill_outline_notches(own, free, s.notch_fit_order, *s.notch_fit_px,
                                      s.notch_depth_px, s.notch_least_px, s.notch_fit_wave_px,
                                      leave_out=others)
        if filled is own:
            continue
        _take_pieces_apart_from(window, p, cv2.bitwise_and(filled, cv2.bitwise_not(own)), others)


def _take_pieces_apart_from(window: np.ndarray, p: int, new: np.ndarray, others: np.ndarray
                            ) -> None:
    """``window``'s pixels (uint8 labels, in place) in the 8-connected pieces of ``new``
    (uint8) that meet none of ``others`` (uint8) become lump ``p``'s; in ``new``'s box."""
    import cv2
    x, y, w, h = cv2.boundingRect(new)
    if w == 0:
        return
    box = np.s_[y:y + h, x:x + w]
    count, labels = cv2.connectedComponents(new[box], connectivity=8)
    keep = np.ones(count, bool)
    keep[0] = False
    keep[labels[others[box] > 0]] = False
    window[box][keep[labels]] = p
