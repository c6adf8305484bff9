"""Outline bands of touching lumps kept only past the edge's own blur: the blur measured on the
lump's outline (:func:`edge_spread`), the lump unblurred (:func:`lump_level`), the
bands the blurred lump does not explain (:func:`kept_band_pixels`; as a mask
:func:`bands_past_blur`), per lump of a group
(:func:`with_part_outline_veins`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from kinematics.frozen import frozen
from perception.lumps.at_pixels import FractionAt, FractionGiven, blur_at
from perception.lumps.masks import _cells_box, _half, components
from perception.lumps.medians import _percentile_linear, median_of_columns
from perception.lumps.records import Coarse, DetectorSettings
from perception.lumps.veins import BAND_SHARE, has_veins, with_outline_veins


def with_part_outline_veins(parts: np.ndarray, n: int, roi: np.ndarray, core: np.ndarray,
                            edge: np.ndarray, grown: np.ndarray, belt: np.ndarray,
                            lump: np.ndarray, coarse: Coarse, s: DetectorSettings,
                            clear_px: int = 2, boxes=None, halves=None) -> None:
    """:func:`with_outline_veins` of each lump of a touching group (``parts`` uint8 labels
    1…n, in place), in the lump's own box (:func:`_band_box`; the whole ROI where that is not
    whole cells), then kept past the edge's blur (:func:`kept_band_pixels`): searched only
    where no other lump lies within ``clear_px`` (the other's pixels and its blurred edge
    never become this lump's band), and added only where no lump is. ``boxes``: per lump a
    window (y0, y1, x0, x1) px on whole cells that holds all its pixels, or None
    (:func:`.veins.part_veins`' boxes): its box is found from that window only. The test
    takes the lump's vein level from the half-resolution search (:class:`VeinLevel`).
    ``halves``: :func:`group_halves` of ``core`` and ``edge`` when the caller has them."""
    import cv2
    kk = np.ones((2 * clear_px + 1,) * 2, np.uint8)
    halves = group_halves(core, edge) if halves is None else halves
    for p in range(1, n + 1):
        known = boxes[p - 1] if boxes is not None else None
        if known is None:
            own = cv2.compare(parts, p, cv2.CMP_EQ)
            box = _band_box(own, s.scale, s.vein_band_px)
            if box is None and not cv2.countNonZero(own):
                continue
        else:
            Y0, Y1, X0, X1 = known
            box = _band_box(parts, s.scale, s.vein_band_px,
                            (cv2.compare(parts[Y0:Y1, X0:X1], p, cv2.CMP_EQ), (Y0, X0)))
        if box is None:
            win, cells, origin = np.s_[:, :], np.s_[:, :], (0, 0)
        else:
            (y0, y1, x0, x1), cells = box
            win, origin = np.s_[y0:y1, x0:x1], (y0, x0)
        window = parts[win]
        mine = cv2.compare(window, p, cv2.CMP_EQ)
        interior = part_interior(mine, origin, halves, s.scale)
        if interior is None:
            continue                    # with_outline_veins would add nothing
        occupied = cv2.compare(window, 0, cv2.CMP_GT)       # (0/255 masks: a − b = a ∧ ¬b
        others = cv2.subtract(occupied, mine)               # where b is in a, or a ∧ b = 0)
        free = cv2.subtract(grown[win], cv2.dilate(others, kk))
        level = VeinLevel()     # (core and edge None: the interior is given)
        band = with_outline_veins(mine.copy(), roi[win], None, None, free, belt[cells],
                                  lump[cells], coarse, s, (interior,), level)
        added = cv2.subtract(band, occupied)                # on no lump
        if cv2.countNonZero(added):     # (nor its interior here: the vein level is given)
            rows, cols = kept_band_pixels(added, mine, None, free, roi[win], belt[cells],
                                          lump[cells], s.scale, coarse.pixel_noise,
                                          vein_level=level.v)
            window[rows, cols] = p          # (a few hundred pixels: no pass over the window)


def group_halves(core: np.ndarray, edge: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A touching group's interior ``core`` (255 where all 4 pixels are) and its pixels past
    the half-height cut ``edge`` (255 where any of 4 is) at half resolution, the ROI cropped
    to whole pixel pairs: each lump's :func:`.veins.veined_interior` from them
    (:func:`part_interior`)."""
    H, W = core.shape
    crop = np.s_[:H // 2 * 2, :W // 2 * 2]
    return _half(core[crop], 255), _half(edge[crop], 1)


def part_interior(mine: np.ndarray, origin: tuple[int, int], halves, scale: int):
    """:func:`.veins.veined_interior` of one lump of a group (its mask ``mine``, uint8, in a
    window of the ROI from pixel ``origin`` (row, column, even) on) from the group's
    ``halves`` (:func:`group_halves`) and one reduction of its mask, not two of its interior
    and edge: the same mask — a half-resolution pixel whose 4 pixels are all the lump's
    interior is one of the group's all-interior pixels whose 4 are all the lump's, and past
    those the lump's edge pixels are the group's."""
    import cv2
    H, W = mine.shape
    h, w = H // 2, W // 2
    if scale % 2 or h < 8 or w < 8:
        return None
    y, x = origin[0] // 2, origin[1] // 2
    core2 = cv2.bitwise_and(halves[0][y:y + h, x:x + w], _half(mine[:2 * h, :2 * w], 255))
    return core2 if has_veins(cv2.subtract(core2, halves[1][y:y + h, x:x + w])) else None


EDGE_SIGMAS_PX = (0.4, 0.6, 0.8, 1.0, 1.25, 1.5, 1.8, 2.2, 2.7, 3.3)


@functools.lru_cache(maxsize=None)
def _gauss_1d(sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    t = np.arange(-r, r + 1, dtype=np.float32)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    return frozen((g / g.sum()).astype(np.float32))


def edge_spread(frac, mine01: np.ndarray, level: float, ring: np.ndarray, along_u: bool,
                sigmas: tuple[float, ...] = EDGE_SIGMAS_PX) -> float:
    """The Gaussian σ (px, one of ``sigmas``) along u (``along_u``) or v of a lump's
    edge blur: the one for which the lump unblurred (``level`` on its pixels ``mine01``,
    uint8 0/1, 0 outside it: see :func:`lump_level`) blurred along that axis gives, on the
    ``ring`` pixels ((N, 2) x, y: just outside its outline across that axis, on clean outline
    segments, :func:`_clean_rings`), the median of their measured fraction (belt 0 … lump 1;
    ``frac.at(rows, cols)``, :mod:`.at_pixels`). Evaluated at those pixels only."""
    r = _spread_kernels(sigmas).shape[0] // 2
    across = _across(mine01, ring, along_u, r).astype(np.float32) * np.float32(level)
    return _spread_from(across, frac.at(ring[:, 1], ring[:, 0]), sigmas)


def _across(values: np.ndarray, xy: np.ndarray, along_u: bool, r: int) -> np.ndarray:
    """``values`` at the 2 ``r`` + 1 pixels across the axis (along u if ``along_u``, else
    along v) centred on each pixel of ``xy`` ((N, 2) x, y): (N, 2 r + 1), 0 beyond the
    array (as outside the lump)."""
    t = np.arange(-r, r + 1)
    y, x = xy[:, 1:], xy[:, :1]
    across = (x if along_u else y) + t
    inside = np.clip(across, 0, values.shape[1 if along_u else 0] - 1)
    rows = values[y, inside] if along_u else values[inside, x]
    rows[inside != across] = 0
    return rows


def _spread_from(across: np.ndarray, seen: np.ndarray, sigmas: tuple[float, ...]) -> float:
    """:func:`edge_spread`'s σ from the unblurred level ``across`` its ring's pixels (float32,
    (N, rows of :func:`_spread_kernels`)) and their measured fractions ``seen`` (N)."""
    pred = median_of_columns(across @ _spread_kernels(sigmas))
    observed = float(median_of_columns(seen[:, None])[0])
    return sigmas[int(np.argmin(np.abs(pred - observed)))]


@functools.lru_cache(maxsize=None)
def _spread_kernels(sigmas: tuple[float, ...] = EDGE_SIGMAS_PX) -> np.ndarray:
    """The Gaussians of ``sigmas`` (ascending) as the columns of one matrix (centred,
    zero-padded to the widest)."""
    r = _gauss_1d(sigmas[-1]).size // 2
    kernels = np.zeros((2 * r + 1, len(sigmas)), np.float32)
    for i, sigma in enumerate(sigmas):
        g = _gauss_1d(sigma)
        kernels[r - g.size // 2:r + g.size // 2 + 1, i] = g
    return frozen(kernels)


@dataclass(frozen=True)
class BlurGrid:
    """The pixel sizes of :func:`kept_band_pixels`' test on one grid: the candidate
    ``sigmas`` of the edge spread, the lump's unblurred level from its pixels ``depth_px``
    inside (:func:`lump_level`), the outline pixels within ``clear_px`` of a band left
    out of the spread's fit, a band's pixels counted from ``away_px`` outside the outline, and
    the independent samples of the blur per pixel."""

    sigmas: tuple[float, ...]
    depth_px: tuple[int, int]
    clear_px: int
    away_px: float
    samples_per_pixel: float


FULL_GRID = BlurGrid(EDGE_SIGMAS_PX, (2, 4), 2, 2.0, 0.25)   # a 2 × 2 block: one sample
HALF_GRID = BlurGrid(tuple(x / 2 for x in EDGE_SIGMAS_PX), (1, 2), 1, 2.0, 1.0)


def _inner_pixels(mine: np.ndarray, depth_px: tuple[int, int]) -> np.ndarray | None:
    """The pixels (x, y) of the lump ``mine`` (uint8) ``depth_px`` (a, b) inside its
    outline (in an erosion by a, not by b), or None."""
    import cv2
    a, b = depth_px
    inner = cv2.subtract(cv2.erode(mine, np.ones((2 * a + 1,) * 2, np.uint8)),
                         cv2.erode(mine, np.ones((2 * b + 1,) * 2, np.uint8)))
    xy = cv2.findNonZero(inner)
    return None if xy is None else xy.reshape(-1, 2)


def lump_level(frac, mine: np.ndarray, depth_px: tuple[int, int]) -> float:
    """The level of the lump ``mine`` (uint8 mask) as it would be unblurred, one for the
    whole lump: the median of its measured fraction (``frac.at``) over its pixels
    ``depth_px`` inside the outline (1 if it has none). The grid's lump grey is an average
    over veins and surface; the edge's own blur starts from the grey next to it. It decides
    the same bands as a local level (the mean within ± 7 px) on 23 of 23 captured calls at
    half resolution and on 52 of 58 touching groups at full resolution (speed17)."""
    xy = _inner_pixels(mine, depth_px)
    return 1.0 if xy is None else float(np.median(frac.at(xy[:, 1], xy[:, 0])))


class VeinLevel:
    """A ``past_blur`` for :func:`.veins.with_outline_veins` that keeps every band and
    records the lump's vein level ``v`` (:func:`.veins.outline_veins`' 15 % quantile of the
    fraction of its interior pixels between belt and half height, from the least mean excess
    it is called with, ``BAND_SHARE`` × v); 0 until called."""

    def __init__(self):
        self.v = 0.0

    def __call__(self, bands, lump, free, frac, noise, least):
        self.v = least / BAND_SHARE
        return bands


def bands_past_blur(added: np.ndarray, mine: np.ndarray, core: np.ndarray, free: np.ndarray,
                    roi: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                    noise: float, z: float = 3.0, half: float = 0.5,
                    vein_level: float | None = None) -> np.ndarray:
    """:func:`kept_band_pixels` as a mask (uint8 0/255, the shape of ``added``)."""
    out = np.zeros_like(added)
    out[kept_band_pixels(added, mine, core, free, roi, belt, lump, scale, noise, z, half,
                         vein_level)] = 255
    return out


def kept_band_pixels(added: np.ndarray, mine: np.ndarray, core: np.ndarray, free: np.ndarray,
                     roi: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                     noise: float, z: float = 3.0, half: float = 0.5,
                     vein_level: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Of a lump's outline bands ``added`` (uint8, full resolution, outside its mask ``mine``,
    within ``free``), the connected ones that its own edge blur does not explain. At half
    resolution 1–2 px of blurred edge look like a thin band; here the lump unblurred (one
    level, :func:`lump_level`) blurred with the lump's own edge spread
    (:func:`edge_spread` along u and v, measured on its outline pixels next to no band)
    predicts each pixel's fraction from belt to lump grey, and a band is kept if, over its
    pixels 2 px or more outside the outline (no lump pixel among their 8 neighbours: a
    half-pixel error in the outline's place no longer counts), its measured fraction exceeds
    the prediction by more than ``z`` standard errors of the pixel ``noise`` (a 2 × 2 block
    ≈ one independent sample of the blur) and by more than ``half`` × v, the lump's vein
    level: ``vein_level`` (the half-resolution search's, :class:`VeinLevel`), or if None a
    low quantile (15 %) of the fraction of its interior ``core`` pixels between belt and half
    height. ``belt``, ``lump``: greys on the ``scale`` grid, the ROI starting on a cell.
    Every figure at the pixels it needs only (:mod:`.at_pixels`: the lump's box holds
    0.1–0.7 Mpx, the bands a few thousand). Returns the kept pixels (rows, columns) of
    ``added`` (int arrays), so the caller sets them without a pass over its window."""
    import cv2
    if not cv2.countNonZero(added):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    crop = _bands_box(mine, added)                  # all the figures below hold in it
    top, left = crop[0].start or 0, crop[1].start or 0
    added, mine, free = added[crop], mine[crop], free[crop]
    frac = FractionAt(roi[crop], belt, lump, scale, (top, left))
    v = _vein_level(frac, core[crop]) if vein_level is None else vein_level
    kept = _past_blur(added, mine, free, frac, noise / frac.contrast, (z, half * v),
                      FULL_GRID)
    if kept is None:                                # all of them
        xy = cv2.findNonZero(added).reshape(-1, 2)
        return xy[:, 1] + top, xy[:, 0] + left
    return kept[0] + top, kept[1] + left


def _vein_level(frac: FractionAt, core: np.ndarray) -> float:
    """The 15 % quantile of the fraction over the ``core`` pixels between belt and half
    height (0.02 … 0.5), or 0 if fewer than 80 are."""
    import cv2
    xy = cv2.findNonZero(core)
    if xy is None:
        return 0.0
    xy = xy.reshape(-1, 2)
    f = frac.at(xy[:, 1], xy[:, 0])
    f = f[(f > 0.02) & (f < 0.5)]
    return _percentile_linear(f, 15) if f.size >= 80 else 0.0


def half_bands_past_blur(bands: np.ndarray, lump: np.ndarray, free: np.ndarray,
                         frac: np.ndarray, noise: float, least: float, z: float = 3.0
                         ) -> np.ndarray | None:
    """:func:`kept_band_pixels`' test on the half-resolution grid where a single lump's
    bands are found (:func:`.veins.outline_veins`, whose figures it takes: ``bands`` its
    bands, ``lump`` the lump's mask, ``free`` where bands may lie, ``frac`` the fraction from
    belt to lump grey, ``noise`` the pixel noise as a fraction, ``least`` the least mean
    excess: the share of its vein level its own test asks of a band's mean, 0.3 v; a pair's
    full-resolution test asks half v). The bands the lump's own edge blur explains are dropped
    (along u, the motion blur: 1–2 px of blurred edge pass the half-resolution test). Returns
    the kept bands (uint8 0/255), or None (none kept)."""
    crop = _bands_box(lump, bands, HALF_GRID)
    kept = _past_blur(bands[crop], lump[crop], free[crop], FractionGiven(frac[crop]), noise,
                      (z, least), HALF_GRID)
    if kept is None:
        return bands
    if not kept[0].size:
        return None
    out = np.zeros_like(bands)
    out[kept[0] + (crop[0].start or 0), kept[1] + (crop[1].start or 0)] = 255
    return out


def _clean_rings(added, mine, free, clear_px: int):
    """The outline pixels :func:`edge_spread` measures on, along u and along v ((N, 2) x, y
    each, in raster order): just outside ``mine`` across that axis (a pixel of it beside them
    along the axis, none across it), within ``free`` and with no band pixel of ``added``
    within ``clear_px`` (in the (2 ``clear_px`` + 1)² square around); None where either has
    fewer than 20 (too little clean edge). The band test at the ring's pixels only."""
    import cv2
    du = cv2.dilate(mine, np.ones((1, 3), np.uint8))
    dv = cv2.dilate(mine, np.ones((3, 1), np.uint8))
    xy = cv2.findNonZero(cv2.bitwise_and(cv2.bitwise_xor(du, dv), free))
    if xy is None:
        return None
    xy = xy.reshape(-1, 2)
    square = np.ones(2 * clear_px + 1, np.float32)
    xy = xy[blur_at(added, xy[:, 1], xy[:, 0], square, square) == 0]
    along_u = du[xy[:, 1], xy[:, 0]] > 0
    ring_u, ring_v = xy[along_u], xy[~along_u]
    if len(ring_u) < 20 or len(ring_v) < 20:
        return None
    return ring_u, ring_v


def _past_blur(added, mine, free, frac, noise, limits, grid: BlurGrid):
    """The core of :func:`kept_band_pixels` on one grid (all arrays in the bands' box;
    ``frac`` the fraction at pixels, ``frac.at(rows, cols)``: :mod:`.at_pixels`): the kept
    bands' pixels (rows, columns), or None where the outline holds too little clean edge to
    measure its blur (then all are kept). Every figure at the pixels it needs only: the
    lump's level at its pixels ``depth_px`` inside, the edge spreads at the clean rings, the
    prediction and the 8-neighbours (``away_px`` 2: no lump pixel in the 3 × 3 around) at
    the bands' pixels."""
    import cv2
    rings = _clean_rings(added, mine, free, grid.clear_px)
    if rings is None:
        return None
    level = lump_level(frac, mine, grid.depth_px)
    mine01 = cv2.min(mine, 1)
    spreads = [edge_spread(frac, mine01, level, ring, along_u, grid.sigmas)
               for ring, along_u in zip(rings, (True, False), strict=True)]
    x, y, w, h = cv2.boundingRect(added)           # (labelled in the bands' own box)
    n, lab = components(added[y:y + h, x:x + w])
    xy = cv2.findNonZero(added[y:y + h, x:x + w]).reshape(-1, 2)
    label = lab[xy[:, 1], xy[:, 0]]
    rows, cols = xy[:, 1] + y, xy[:, 0] + x
    near = np.ones(3, np.float32)
    away = blur_at(mine01, rows, cols, near, near) == 0
    pred = np.float32(level) * blur_at(mine01, rows, cols, _gauss_1d(spreads[0]),
                                       _gauss_1d(spreads[1]))
    keep = _kept_components(label, n, away, frac.at(rows, cols) - pred, noise, limits,
                            grid.samples_per_pixel)
    return rows[keep[label]], cols[keep[label]]


def _kept_components(label, n, away, excess, noise, limits, samples_per_pixel):
    """Per component 0…n−1 of the bands (``label`` of each band pixel): kept (bool) if the
    mean ``excess`` over its pixels ``away`` from the outline (at least 2) is more than z
    standard errors of the pixel ``noise`` and more than the least mean excess (``limits``
    (z, least)); the background (0) never."""
    z, least = limits
    count = np.bincount(label[away], minlength=n).astype(float)
    mean = np.bincount(label[away], excess[away], minlength=n) / np.maximum(count, 1.0)
    stderr = noise / np.sqrt(np.maximum(count * samples_per_pixel, 1.0))
    keep = (mean > z * stderr) & (mean > least) & (count >= 2)
    keep[0] = False
    return keep


def _bands_box(mine: np.ndarray, added: np.ndarray, grid: BlurGrid = FULL_GRID):
    """Slices of the box of :func:`bands_past_blur`'s figures on ``grid``: that of ``mine``
    and ``added`` (uint8) grown by the widest Gaussian's radius and 2 px (its blur and
    8-neighbours at the bands' pixels then lie as they would in the whole array)."""
    import cv2
    xm, ym, wm, hm = cv2.boundingRect(mine)
    xa, ya, wa, ha = cv2.boundingRect(added)
    if wm == 0 or wa == 0:
        return np.s_[:, :]
    reach = _gauss_1d(grid.sigmas[-1]).size // 2 + 2
    H, W = mine.shape
    return np.s_[max(0, min(ym, ya) - reach):min(H, max(ym + hm, ya + ha) + reach),
                 max(0, min(xm, xa) - reach):min(W, max(xm + wm, xa + wa) + reach)]


def _band_box(mask: np.ndarray, scale: int, band_px: float, within=None):
    """The box in which a lump of a pair (``mask``) gets its outline bands: that of
    :func:`_vein_box` with ``band_px`` (the bands reach that far; the box adds the margin of
    the closing's radius twice and two cells). Its own function: the bands are defined on
    this box (the contrast they are measured against is its cells'), the veins are not.
    ``within``: as for :func:`.masks._cells_box`."""
    return _cells_box(mask, scale, band_px, within)
