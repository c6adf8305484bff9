"""The belt's background: per-pixel grey and spread of the belt, on a reduced grid.

A camera over a belt sees the same lamps and lens in every frame: illumination gradients and
vignetting stay put in the image while the belt and its load move through. So the belt's grey
at each pixel, learned over frames of the empty or moving belt, is the flat field; its spread
says how far the belt itself strays from it (its texture, sensor noise). :func:`perception.lumps
.detect_lumps` cuts lumps against this model and updates it slowly from the pixels it found to
be belt, so slow drifts of the light are followed and lumps never enter it.

The model lives on a grid ``scale`` times coarser than the image (one cell = ``scale`` ×
``scale`` pixels, area-averaged), which is where the detector segments.
Without a learned model, :meth:`BeltBackground.estimate` builds one from a single frame: a
wide, masked smoothing of the frame with the lumps left out (no per-pixel spread then: one
robust figure for the whole frame).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from kinematics.frozen import frozen

log = logging.getLogger(__name__)


def whole_cells(image: np.ndarray, scale: int) -> np.ndarray:
    """``image`` (a view) without its last H mod ``scale`` rows and W mod ``scale`` columns:
    the pixels of whole cells of the model's grid. A sensor whose sides are not multiples of
    the cell (1921 × 1081) keeps every cell exactly ``scale`` × ``scale`` px, as the detector's
    cells ↔ pixels resizes take them (the remainder is less than a cell at the far edges)."""
    h, w = image.shape[:2]
    if not (h % scale or w % scale) or min(h, w) < scale:   # (a frame under a cell: as it is)
        return image
    return image[:h - h % scale, :w - w % scale]


def reduce(image: np.ndarray, scale: int) -> np.ndarray:
    """Area-average (H, W) uint8 to (H // scale, W // scale) float32 (the model's grid), over
    whole cells (:func:`whole_cells`)."""
    import cv2
    image = whole_cells(image, scale)
    h, w = image.shape
    if scale == 4 and image.dtype == np.uint8 and h % 4 == 0 and w % 4 == 0:
        return _reduce_by_4(image)
    small = cv2.resize(image, (max(1, w // scale), max(1, h // scale)),
                       interpolation=cv2.INTER_AREA)
    return small.astype(np.float32)


def _reduce_by_4(image: np.ndarray) -> np.ndarray:
    """``cv2.resize(image, (W / 4, H / 4), interpolation=INTER_AREA)`` as float32, exactly,
    for (H, W) uint8 with H and W divisible by 4, in about half the time (OpenCV's area
    average has no vectorised path for 4 × 4): each block's sum from NumPy's sum of its four
    rows (uint16; ≈ 20 % quicker than OpenCV's adds of uint8 into uint16) and of four
    neighbouring sums at once (the four 16-bit lanes of one uint64 add up in its top lane,
    ≤ 4080: no carry), then rounded half to even as OpenCV rounds the mean."""
    h, w = image.shape
    columns = image.reshape(h // 4, 4, w).sum(axis=1, dtype=np.uint16)     # (H / 4, W)
    sums = (columns.view(np.uint64) * np.uint64(0x0001_0001_0001_0001)) >> np.uint64(48)
    return np.rint(sums.astype(np.float32) * np.float32(1 / 16))


@lru_cache(maxsize=8)
def _poly_basis(h: int, w: int, degree: int) -> np.ndarray:
    """Monomials u^i v^j (i + j ≤ degree) of cell centres scaled to [−1, 1], (h·w, n)."""
    v, u = np.mgrid[0:h, 0:w]
    u = (u.ravel() + 0.5) / w * 2 - 1
    v = (v.ravel() + 0.5) / h * 2 - 1
    return frozen(np.stack([u ** i * v ** j for i in range(degree + 1)
                            for j in range(degree + 1 - i)], axis=1))


def _poly_surface(coef: np.ndarray, shape: tuple[int, int], degree: int) -> np.ndarray:
    """The polynomial with ``coef`` (ordered as :func:`_poly_basis`) on an (h, w) grid, as
    V · C · Uᵀ (separable: no (h·w, n) basis)."""
    h, w = shape
    u = (np.arange(w) + 0.5) / w * 2 - 1
    v = (np.arange(h) + 0.5) / h * 2 - 1
    C = np.zeros((degree + 1, degree + 1))
    terms = [(i, j) for i in range(degree + 1) for j in range(degree + 1 - i)]
    for (i, j), c in zip(terms, coef, strict=True):
        C[j, i] = c
    V = v[:, None] ** np.arange(degree + 1)
    U = u[:, None] ** np.arange(degree + 1)
    return (V @ C @ U.T).astype(np.float32)


LIGHT_TOLERANCE = 0.25     # of the contrast (3 %): a frame's light further from 1 is taken out
LIGHT_BANDS = 64           # row bands of the light profile (rolling-shutter bands of a lamp)
LIGHT_SIGNIFICANCE = 3.0   # a band's level counts as off only this many standard errors out


def light_gain(small: np.ndarray, mean: np.ndarray, contrast: float,
               tolerance: float = LIGHT_TOLERANCE) -> np.ndarray | None:
    """This frame's light relative to the learned belt's, per cell row ((h, 1) float32), or
    None when it is within ``tolerance`` × ``contrast`` of 1 in every band of rows (the
    default: the frame is cut against the model as it is).

    A lamp that flickers (50 Hz mains, frame to frame), one dimmed or changed since the belt
    was learned, or a rolling shutter's bands under such a lamp multiply belt and lumps alike;
    against the unchanged model a 12 % darker frame is all material. The gain is the ratio
    frame / model on the belt: over a sample of cells, the peak of the ratios' histogram
    (:func:`_belt_ratio`: lumps left out, however much of the view they cover); per band of rows
    (:data:`LIGHT_BANDS`) the median of its sample within 2 × ``contrast`` of the frame's gain
    (a lamp's bands span more than the frame's peak), then within ``contrast`` of that,
    interpolated between the bands' centres (a band without belt takes its neighbours'). A band
    counts as off only beyond :data:`LIGHT_SIGNIFICANCE` standard errors of its level: in a
    view that one lump fills (a crop, a small sensor) a band's few belt cells scatter by 3–4 %
    and were taken for a change of light (a veined lump's centroid 0.20 → 0.27 px)."""
    off = tolerance * contrast
    sparse = _band_levels(small, mean, contrast, 8)       # a quick look first: our frames
    if sparse is None or not _light_off(sparse, off):
        return None
    bands = _band_levels(small, mean, contrast, 4)
    if bands is None or not _light_off(bands, off):
        return None
    levels, known, centres, _ = bands
    profile = np.interp(np.arange(small.shape[0], dtype=float), centres[known], levels[known])
    return profile.astype(np.float32)[:, None]


# the ratios' histogram: 0.5 % bins over 0 … 4, float32 as np.histogram makes them for float32
RATIO_BINS = np.linspace(0.0, 4.0, 801, dtype=np.float32)
# bisected, the number of ratios below each: [k + 3] − [k] is bin k's count and its two
# neighbours' (bins −1 and 800 empty; the last bin closed: below the float32 after 4)
_SMOOTHED_EDGES = np.concatenate((RATIO_BINS[:1], RATIO_BINS[:-1],
                                  np.full(2, np.nextafter(RATIO_BINS[-1], np.float32(np.inf)))))


def _belt_ratio(flat: np.ndarray, contrast: float, least: float = 0.1) -> float | None:
    """The belt's ratio frame / model among a sample of cells' ``flat`` (finite, float32):
    the peak of their histogram (:data:`RATIO_BINS`, smoothed over three; the belt is the
    tightest cluster even where lumps cover most of the view, which moves a median), then
    twice the median within ``contrast`` of it; None when fewer than ``least`` of the cells
    lie there. From one sort: the smoothed counts by bisection (``np.histogram``'s) and the
    medians by index (``np.median``'s: the two middle values' float32 mean), the same figures
    in half the time (a frame calls it with cold caches: every NumPy call counts)."""
    ordered = np.sort(flat)
    below = np.searchsorted(ordered, _SMOOTHED_EDGES)
    peak = int(np.argmax(below[3:] - below[:-3]))
    g = 0.5 * (RATIO_BINS[peak] + RATIO_BINS[peak + 1])
    for _ in range(2):
        near = ordered[np.abs(ordered - g) < contrast * g]      # still in order
        n = near.size
        if n < least * flat.size:
            return None
        g = float(near[n // 2] if n % 2 else (near[n // 2 - 1] + near[n // 2]) / 2)
    return g


def _band_levels(small: np.ndarray, mean: np.ndarray, contrast: float, step: int):
    """(levels, known, centres) of :func:`light_gain` from every ``step``-th cell each way:
    each band's gain, whether it had ≥ 8 belt cells, its middle (cell rows); None without
    belt. Each band's ratios are sorted once: the values within a width of a level are then
    one run of the row (|x − level| falls, then rises), its median found by index."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = small[::step, ::step] / mean[::step, ::step]   # NaN compares false: left out
    flat = ratio[np.isfinite(ratio)]
    if flat.size == 0:
        return None
    g = _belt_ratio(flat, contrast)
    if g is None:
        return None
    bands = min(LIGHT_BANDS, max(1, ratio.shape[0] // 2))   # ≥ 2 sample rows a band
    per = ratio.shape[0] // bands                      # sample rows per band (the rest left out)
    rows = np.arange(bands)
    part = np.sort(ratio[:bands * per].reshape(bands, -1), axis=1)     # NaN last
    levels = np.float64(g)                            # (float64, as each band's levels)
    for width in (2 * contrast, contrast):             # about the frame's gain, then the band's
        inside = np.abs(part - levels) < width * levels
        n = np.count_nonzero(inside, axis=1)
        first = np.argmax(inside, axis=1)              # the run's start (none: n = 0, unused)
        mid = 0.5 * (part[rows, first + (n - 1) // 2] + part[rows, first + n // 2])
        levels = np.where(n > 0, mid, g)[:, None]
    levels = levels[:, 0]
    centres = (rows + 0.5) * per * step - 0.5          # the bands' middle, in cell rows
    # each level's standard error, × 1.2533 / √n for a median, from one cell's noise: the
    # spread of neighbours' differences along the rows (a band of a few belt cells, e.g. a
    # view a lump fills, scatters by several %; a streak or a lamp's band along the rows does
    # not widen it, as a band's own spread would: round 10 left a streak uncorrected)
    m = np.maximum(n, 1)
    error = np.where(n > 0, 1.2533 * _cell_noise(ratio, g, contrast) / np.sqrt(m), np.inf)
    return levels, n >= 8, centres, error


def _cell_noise(ratio: np.ndarray, g: float, contrast: float) -> float:
    """One belt cell's σ in ``ratio`` (frame / model, sampled cells): 1.4826 × the median
    |difference| of neighbours along a row, both within ``contrast`` of the belt's ``g``, / √2
    (0 without such neighbours: every band's level then counts as exact)."""
    a, b = ratio[:, :-1], ratio[:, 1:]
    with np.errstate(invalid="ignore"):
        both = (np.abs(a - g) < contrast * g) & (np.abs(b - g) < contrast * g)
    d = np.abs(a[both] - b[both])
    return float(1.4826 * np.median(d) / np.sqrt(2.0)) if d.size else 0.0


def _light_off(bands, off: float) -> bool:
    """Whether some band with belt is further than ``off`` from 1, beyond
    :data:`LIGHT_SIGNIFICANCE` standard errors of its level (noise is no change of light)."""
    levels, known, _, error = bands
    excess = np.abs(levels[known] - 1.0) - LIGHT_SIGNIFICANCE * error[known]
    return bool(np.any(excess > off))


def least_frame_side(scale: int) -> int:
    """The smallest image side the belt model takes: 2 × 2 cells of ``scale`` px."""
    return 2 * scale


def check_frame_size(shape: tuple, scale: int) -> None:
    """Refuse (ValueError) a frame too small for 2 × 2 cells of ``scale`` px."""
    least = least_frame_side(scale)
    if min(shape[:2]) < least:
        raise ValueError(f"frame of {shape[1]}×{shape[0]} px is too small for the belt model "
                         f"(at least {least} px each way)")


@dataclass
class BeltBackground:
    """Belt grey ``mean`` and ``var`` (h, w) float32 on the 1/``scale`` grid; ``weight`` (h, w)
    = how many frames have seen the belt at each cell (capped; the update rate is
    max(``rate``, 1/weight)); ``frames`` counts updates."""

    scale: int
    mean: np.ndarray
    var: np.ndarray
    weight: np.ndarray
    rate: float = 0.02
    frames: int = 0

    @classmethod
    def estimate(cls, small: np.ndarray, scale: int, contrast: float, *, degree: int = 4,
                 rounds: int = 3, exclude: np.ndarray | None = None) -> "BeltBackground":
        """A model from one reduced frame ``small`` (h, w) float32: a smooth surface (2-D
        polynomial of ``degree`` in u, v: light gradients and vignetting are smooth) fitted by
        least squares to the belt cells, ``rounds`` times, each leaving out the cells that differ
        from the previous fit by more than ``contrast`` × its grey (dilated by two cells). A
        polynomial has no edge bias where the light falls off fastest, in the corners (a wide
        smoothing there leans on the brighter inside). The spread is one robust figure
        (1.4826 × MAD) of the belt cells. ``exclude`` (h, w) bool: cells known not to be belt
        (e.g. labelled lumps)."""
        import cv2
        h, w = small.shape
        f = max(1, min(h, w) // 64)                        # fit on a ≈ 64-cell grid
        tiny = cv2.resize(small, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
        th, tw = tiny.shape
        basis = _poly_basis(th, tw, degree)                # (th·tw, n_terms)
        values = tiny.ravel().astype(np.float64)
        known = np.zeros(tiny.shape, np.uint8)
        if exclude is not None:
            share = cv2.resize(exclude.astype(np.float32), (tw, th), interpolation=cv2.INTER_AREA)
            known = (share > 0).astype(np.uint8)
        belt = np.full(tiny.shape, float(np.median(tiny)), np.float32)
        coef = np.zeros(basis.shape[1])
        coef[0] = float(belt[0, 0])
        kernel = np.ones((3, 3), np.uint8)
        for _ in range(rounds):
            off = (np.abs(tiny - belt) > contrast * belt).astype(np.uint8) | known
            use = cv2.dilate(off, kernel, iterations=2).ravel() == 0
            if use.sum() < 4 * basis.shape[1]:
                break
            coef, *_ = np.linalg.lstsq(basis[use], values[use], rcond=None)
            belt = (basis @ coef).reshape(th, tw).astype(np.float32)
        mean = _poly_surface(coef, (h, w), degree)
        resid = (small - mean)[::4, ::4]                  # a sample is enough for one figure
        on_belt = np.abs(resid) <= contrast * mean[::4, ::4]
        mad = float(np.median(np.abs(resid[on_belt]))) if on_belt.any() else 1.0
        var = np.full_like(mean, (1.4826 * max(mad, 0.25)) ** 2)
        return cls(scale, mean, var, np.ones_like(mean))

    def lit(self, gain: np.ndarray) -> "BeltBackground":
        """The model under this frame's light (:func:`light_gain`): a copy with its grey times
        ``gain`` and its spread with it (weights shared; update the model itself, in its own
        light, with the frame divided by ``gain``)."""
        import cv2
        g = np.broadcast_to(gain, self.mean.shape).astype(np.float32)
        return BeltBackground(self.scale, cv2.multiply(self.mean, g),
                              cv2.multiply(self.var, cv2.multiply(g, g)), self.weight,
                              self.rate, self.frames)

    @classmethod
    def learn(cls, frames, scale: int = 4, contrast: float = 0.08, k_sigma: float = 4.0,
              rate: float = 0.02) -> "BeltBackground":
        """Learn from frames (H, W) uint8 of the empty or moving belt: start from the first
        frame's :meth:`estimate`, then average every frame's belt cells in (per cell, equal
        weight until 1/``rate`` frames, then exponential forgetting)."""
        model, smalls, always = None, [], None
        for image in frames:
            check_frame_size(image.shape, scale)
            small = reduce(image, scale)
            if model is None:
                model = cls.estimate(small, scale, contrast)
                model.rate = rate
                model.weight[:] = 0.0
            foreground = model.foreground(small, contrast, k_sigma)
            model.update(small, foreground)
            always = foreground if always is None else np.minimum(always, foreground)
            smalls.append(small)
        if model is None:
            raise ValueError("no belt frames to learn the background from")
        model.learn_fixed(smalls, always)
        log.info("belt background learned from %d frames", model.frames)
        return model

    def learn_fixed(self, smalls: list, always: np.ndarray, least_frames: int = 3) -> None:
        """Cells that were not belt in every one of ``smalls`` (≥ ``least_frames`` reduced
        belt frames; ``always`` uint8) hold something that does not move with the belt — the
        conveyor's frame beyond the belt's edges, a bracket, a fixed stain: lumps move on.
        There the model takes the frames' median grey and their spread (before, it kept the
        first frame's smooth estimate of the belt, and every frame had that structure as
        material)."""
        if len(smalls) < least_frames or not always.any():
            return
        fixed = always > 0
        stack = np.stack([s[fixed] for s in smalls])
        self.mean[fixed] = np.median(stack, axis=0)
        self.var[fixed] = np.maximum(stack.var(axis=0), float(np.median(self.var)))
        self.weight[fixed] = min(len(smalls), 1.0 / self.rate)
        log.info("belt background: %d cells hold a fixed structure (not belt in any of the %d "
                 "frames)", int(fixed.sum()), len(smalls))

    def threshold(self, contrast: float, k_sigma: float) -> np.ndarray:
        """Grey difference from the belt that counts as material, per cell: the larger of
        ``contrast`` × belt grey (relative: unchanged by the light) and ``k_sigma`` × spread."""
        return np.sqrt(self._threshold_sq(contrast, k_sigma))

    def _threshold_sq(self, contrast: float, k_sigma: float) -> np.ndarray:
        import cv2
        rel = cv2.multiply(self.mean, self.mean, scale=contrast * contrast)
        return cv2.max(rel, cv2.multiply(self.var, k_sigma * k_sigma))

    def foreground(self, small: np.ndarray, contrast: float, k_sigma: float,
                   also: float | None = None):
        """Cells (h, w) uint8 ∈ {0, 255} that are not belt; with ``also`` = f, also those
        for the threshold scaled by f (a pair of masks: same differences, one pass)."""
        import cv2
        d = cv2.subtract(small, self.mean)
        d2 = cv2.multiply(d, d)
        t2 = self._threshold_sq(contrast, k_sigma)
        mask = cv2.compare(d2, t2, cv2.CMP_GT)
        if also is None:
            return mask
        return mask, cv2.compare(d2, cv2.multiply(t2, also * also), cv2.CMP_GT)

    def update(self, small: np.ndarray, foreground: np.ndarray, guard_cells: int = 2) -> None:
        """Blend the belt cells of a reduced frame in (cells within ``guard_cells`` of the
        foreground are left out: a lump's blurred edge is not belt)."""
        import cv2
        k = 2 * guard_cells + 1
        belt = cv2.compare(cv2.dilate(foreground, np.ones((k, k), np.uint8)), 0, cv2.CMP_EQ)
        # OpenCV's masked copies rather than numpy's where=: the same figures, fewer passes
        cv2.copyTo(cv2.min(cv2.add(self.weight, 1.0), 1.0 / self.rate), belt, self.weight)
        a = cv2.copyTo(cv2.divide(1.0, self.weight), belt, np.zeros_like(self.mean))
        d = cv2.subtract(small, self.mean)
        d2 = cv2.multiply(d, d)
        cv2.add(self.mean, cv2.multiply(a, d), dst=self.mean)
        first = cv2.bitwise_and(belt, cv2.compare(self.weight, 1.0, cv2.CMP_LE))
        cv2.add(self.var, cv2.multiply(a, cv2.subtract(d2, self.var)), dst=self.var)
        cv2.copyTo(cv2.max(self.var, d2), first, self.var)   # first sight: no spread yet
        self.frames += 1
