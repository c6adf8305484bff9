"""Outline bands of touching lumps kept only past the edge's own blur: the blur measured on the
lump's outline (:func:`edge_spread`), the lump unblurred (:func:`lump_level_inside`), the
bands the blurred lump does not explain (:func:`kept_band_pixels`; as a mask
:func:`bands_past_blur`), per lump of a group
(:func:`with_part_outline_veins`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from kinematics.frozen import frozen
from perception.lumps.masks import _cells_box, _grown_box, components
from perception.lumps.medians import _percentile_linear, median_of_columns
from perception.lumps.records import Coarse, DetectorSettings
from perception.lumps.veins import _fraction_half, veined_interior, with_outline_veins


def with_part_outline_veins(parts: np.ndarray, n: int, roi: np.ndarray, core: np.ndarray,
                            edge: np.ndarray, grown: np.ndarray, belt: np.ndarray,
                            lump: np.ndarray, coarse: Coarse, s: DetectorSettings,
                            clear_px: int = 2, boxes=None) -> None:
    """:func:`with_outline_veins` of each lump of a touching group (``parts`` uint8 labels
    1…n, in place), in the lump's own box (:func:`_band_box`; the whole ROI where that is not
    whole cells), then kept past the edge's blur (:func:`kept_band_pixels`): searched only
    where no other lump lies within ``clear_px`` (the other's pixels and its blurred edge
    never become this lump's band), and added only where no lump is. ``boxes``: per lump a
    window (y0, y1, x0, x1) px on whole cells that holds all its pixels, or None
    (:func:`.veins.part_veins`' boxes): its box is found from that window only."""
    import cv2
    kk = np.ones((2 * clear_px + 1,) * 2, np.uint8)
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
            win = cells = np.s_[:, :]
        else:
            (y0, y1, x0, x1), cells = box
            win = np.s_[y0:y1, x0:x1]
        window = parts[win]
        mine = cv2.compare(window, p, cv2.CMP_EQ)
        core_mine = cv2.bitwise_and(core[win], mine)
        edge_mine = cv2.bitwise_and(edge[win], mine)
        interior = veined_interior(core_mine, edge_mine, s.scale)
        if interior is None:
            continue                    # with_outline_veins would add nothing
        occupied = cv2.compare(window, 0, cv2.CMP_GT)       # (0/255 masks: a − b = a ∧ ¬b
        others = cv2.subtract(occupied, mine)               # where b is in a, or a ∧ b = 0)
        free = cv2.subtract(grown[win], cv2.dilate(others, kk))
        band = with_outline_veins(mine.copy(), roi[win], core_mine, edge_mine, free,
                                  belt[cells], lump[cells], coarse, s, (interior,))
        added = cv2.subtract(band, occupied)                # on no lump
        if cv2.countNonZero(added):
            rows, cols = kept_band_pixels(added, mine, core_mine, free, roi[win], belt[cells],
                                          lump[cells], s.scale, coarse.pixel_noise)
            window[rows, cols] = p          # (a few hundred pixels: no pass over the window)


EDGE_SIGMAS_PX = (0.4, 0.6, 0.8, 1.0, 1.25, 1.5, 1.8, 2.2, 2.7, 3.3)


@functools.lru_cache(maxsize=None)
def _gauss_1d(sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    t = np.arange(-r, r + 1, dtype=np.float32)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    return frozen((g / g.sum()).astype(np.float32))


def edge_spread(frac: np.ndarray, level: np.ndarray, ring: np.ndarray, along_u: bool,
                sigmas: tuple[float, ...] = EDGE_SIGMAS_PX) -> float:
    """The Gaussian σ (px, one of ``sigmas``) along u (``along_u``) or v of a lump's
    edge blur: the one for which the lump unblurred ``level`` (float32, 0 outside it: see
    :func:`lump_level_inside`) blurred along that axis gives, on the ``ring`` pixels (uint8
    mask: just outside its outline across that axis, on clean outline segments), the median of
    their measured ``frac`` (belt 0 … lump 1). Evaluated at those pixels only."""
    import cv2
    xy = cv2.findNonZero(ring).reshape(-1, 2)
    kernels = _spread_kernels(sigmas)
    r = kernels.shape[0] // 2
    t = np.arange(-r, r + 1)
    y, x = xy[:, 1:], xy[:, :1]
    across = (x if along_u else y) + t
    inside = np.clip(across, 0, level.shape[1 if along_u else 0] - 1)
    rows = level[y, inside] if along_u else level[inside, x]
    rows[inside != across] = 0.0                # beyond the array: 0, as outside the lump
    pred = median_of_columns(rows @ kernels)
    seen = float(median_of_columns(frac[xy[:, 1], xy[:, 0]][:, None])[0])
    return sigmas[int(np.argmin(np.abs(pred - seen)))]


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


def _blurred_near(level: np.ndarray, mask: np.ndarray, su: float, sv: float,
                  away_px: float = 2.0):
    """``level`` blurred (Gaussian σ ``su`` along u, ``sv`` along v) and where its nonzero
    pixels are ``away_px`` or more away (:func:`_far_from`), in the box of ``mask`` (uint8)
    only: (box slices, blurred, far (bool)). The box is grown by the kernel's radius, so both
    are exact in ``mask``'s box."""
    import cv2
    gu, gv = _gauss_1d(su), _gauss_1d(sv)
    r = max(gu.size, gv.size) // 2 + 2
    H, W = mask.shape
    x, y, w, h = cv2.boundingRect(mask)
    y0, x0 = max(0, y - r), max(0, x - r)
    y1, x1 = min(H, y + h + r), min(W, x + w + r)
    big = np.s_[y0:y1, x0:x1]
    blurred = cv2.sepFilter2D(level[big], -1, gu, gv, borderType=cv2.BORDER_CONSTANT)
    far = _far_from(cv2.compare(level[big], 0, cv2.CMP_EQ), away_px)
    inner = np.s_[y - y0:y - y0 + h, x - x0:x - x0 + w]
    return np.s_[y:y + h, x:x + w], blurred[inner], far[inner]


def _far_from(empty: np.ndarray, away_px: float) -> np.ndarray:
    """Where the distance to the nearest zero pixel of ``empty`` (uint8), OpenCV's L2
    distance transform with the 5 × 5 mask, is at least ``away_px`` (bool). Its steps are 1,
    1.4 and 2.1969 px, so for 1.4 < ``away_px`` ≤ 2 that is: no zero pixel in the 3 × 3
    around (an erosion, several times cheaper than the transform)."""
    import cv2
    if 1.4 < away_px <= 2.0:
        return cv2.erode(empty, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                         borderValue=255) > 0
    return cv2.distanceTransform(empty, cv2.DIST_L2, 5) >= away_px


def lump_level_inside(frac: np.ndarray, mine: np.ndarray, depth_px: tuple[int, int] = (2, 4),
                      reach_px: int = 7) -> np.ndarray:
    """The lump ``mine`` (uint8 mask) as it would be unblurred (float32: 0 outside, inside
    the local level of its measured ``frac``): the mean over its pixels ``depth_px`` inside
    the outline within ± ``reach_px`` (1 where none is near). The grid's lump grey is an
    average over veins and surface; the edge's own blur starts from the grey next to it."""
    import cv2
    a, b = depth_px
    out = np.zeros(frac.shape, np.float32)
    box = _grown_box(mine, max(b, reach_px))    # the rest is 0 (outside) or 1 (deep inside)
    if box is None:
        return out
    frac, mine = frac[box], mine[box]
    inner = cv2.subtract(cv2.erode(mine, np.ones((2 * a + 1,) * 2, np.uint8)),
                         cv2.erode(mine, np.ones((2 * b + 1,) * 2, np.uint8)))
    w = cv2.min(inner, 1)
    k = (2 * reach_px + 1,) * 2
    den = cv2.boxFilter(w, cv2.CV_32F, k, normalize=False)     # counts (summed as int32)
    num = cv2.boxFilter(cv2.multiply(frac, w, dtype=cv2.CV_32F), -1, k, normalize=False)
    level = cv2.min(mine, 1).astype(np.float32)                 # 1 where no inner pixel is near
    cv2.copyTo(cv2.divide(num, den), cv2.bitwise_and(mine, cv2.compare(den, 0.5, cv2.CMP_GT)),
               level)
    out[box] = level
    return out


@dataclass(frozen=True)
class BlurGrid:
    """The pixel sizes of :func:`kept_band_pixels`' test on one grid: the candidate
    ``sigmas`` of the edge spread, the lump's unblurred level from its pixels ``depth_px``
    inside within ± ``reach_px`` (:func:`lump_level_inside`), the outline pixels within
    ``clear_px`` of a band left out of the spread's fit, a band's pixels counted from
    ``away_px`` outside the outline, and the independent samples of the blur per pixel.
    ``reach_px`` 0: one level for the whole lump (:func:`lump_level_flat`)."""

    sigmas: tuple[float, ...]
    depth_px: tuple[int, int]
    reach_px: int
    clear_px: int
    away_px: float
    samples_per_pixel: float


FULL_GRID = BlurGrid(EDGE_SIGMAS_PX, (2, 4), 7, 2, 2.0, 0.25)   # a 2 × 2 block: one sample
HALF_GRID = BlurGrid(tuple(x / 2 for x in EDGE_SIGMAS_PX), (1, 2), 0, 1, 2.0, 1.0)


def lump_level_flat(frac: np.ndarray, mine: np.ndarray, depth_px: tuple[int, int]
                    ) -> np.ndarray:
    """:func:`lump_level_inside` with one level for the whole lump: the median of its
    measured ``frac`` over its pixels ``depth_px`` inside the outline (1 if it has none).
    On the half-resolution grid it decides the same bands at half the cost (23 of 23
    captured calls of dark seeds 300–315)."""
    import cv2
    a, b = depth_px
    inner = cv2.subtract(cv2.erode(mine, np.ones((2 * a + 1,) * 2, np.uint8)),
                         cv2.erode(mine, np.ones((2 * b + 1,) * 2, np.uint8)))
    xy = cv2.findNonZero(inner)
    if xy is None:
        level = 1.0
    else:
        xy = xy.reshape(-1, 2)
        level = float(np.median(frac[xy[:, 1], xy[:, 0]]))
    return cv2.multiply(cv2.min(mine, 1), level, dtype=cv2.CV_32F)


def bands_past_blur(added: np.ndarray, mine: np.ndarray, core: np.ndarray, free: np.ndarray,
                    roi: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                    noise: float, z: float = 3.0, away_px: float = 2.0, half: float = 0.5
                    ) -> np.ndarray:
    """:func:`kept_band_pixels` as a mask (uint8 0/255, the shape of ``added``)."""
    out = np.zeros_like(added)
    out[kept_band_pixels(added, mine, core, free, roi, belt, lump, scale, noise, z, away_px,
                         half)] = 255
    return out


def kept_band_pixels(added: np.ndarray, mine: np.ndarray, core: np.ndarray, free: np.ndarray,
                     roi: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                     noise: float, z: float = 3.0, away_px: float = 2.0, half: float = 0.5
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Of a lump's outline bands ``added`` (uint8, full resolution, outside its mask ``mine``,
    within ``free``), the connected ones that its own edge blur does not explain. At half
    resolution 1–2 px of blurred edge look like a thin band; here the lump unblurred
    (:func:`lump_level_inside`) blurred with the lump's own edge spread (:func:`edge_spread`
    along u and v, measured on its outline pixels next to no band) predicts each pixel's
    fraction from belt to lump grey, and a band is kept if, over its pixels ``away_px`` or
    more outside the outline (where a half-pixel error in the outline's place no longer
    counts), its measured fraction exceeds the prediction by more than ``z`` standard errors
    of the pixel ``noise`` (a 2 × 2 block ≈ one independent sample of the blur) and by more
    than ``half`` × v, the lump's vein level (a low quantile, 15 %, of its interior pixels
    between belt and half height, as in :func:`outline_veins`). ``core``: the interior;
    ``belt``, ``lump``: greys on the ``scale`` grid, the ROI starting on a cell.
    Returns the kept pixels (rows, columns) of ``added`` (int arrays): a few hundred, so the
    caller sets them without a pass over its window."""
    import cv2
    if not cv2.countNonZero(added):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    crop = _bands_box(mine, added)                  # all the figures below hold in it
    top, left = crop[0].start or 0, crop[1].start or 0
    added, mine, core, free = added[crop], mine[crop], core[crop], free[crop]
    frac, contrast = _fraction_half(roi[crop], belt, lump, 2 * scale,
                                    (crop[0].start, crop[1].start))
    own = cv2.bitwise_and(core, cv2.bitwise_and(cv2.compare(frac, 0.02, cv2.CMP_GT),
                                                 cv2.compare(frac, 0.5, cv2.CMP_LT)))
    v = 0.0
    if cv2.countNonZero(own) >= 80:     # np.quantile's figure, from the pixels' list
        xy = cv2.findNonZero(own).reshape(-1, 2)
        v = _percentile_linear(frac[xy[:, 1], xy[:, 0]], 15)
    grid = FULL_GRID if away_px == FULL_GRID.away_px else replace(FULL_GRID, away_px=away_px)
    kept = _past_blur(added, mine, free, frac, noise / contrast, (z, half * v), grid)
    if kept is None:                                # all of them
        xy = cv2.findNonZero(added).reshape(-1, 2)
        return xy[:, 1] + top, xy[:, 0] + left
    return kept[0] + top, kept[1] + left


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
    kept = _past_blur(bands[crop], lump[crop], free[crop], frac[crop], noise, (z, least),
                      HALF_GRID)
    if kept is None:
        return bands
    if not kept[0].size:
        return None
    out = np.zeros_like(bands)
    out[kept[0] + (crop[0].start or 0), kept[1] + (crop[1].start or 0)] = 255
    return out


def _past_blur(added, mine, free, frac, noise, limits, grid: BlurGrid):
    """The core of :func:`kept_band_pixels` on one grid (all arrays in the bands' box): the
    kept bands' pixels (rows, columns), or None where the outline holds too little clean
    edge to measure its blur (then all are kept)."""
    import cv2
    mine01 = (lump_level_inside(frac, mine, grid.depth_px, grid.reach_px) if grid.reach_px
              else lump_level_flat(frac, mine, grid.depth_px))
    k = 2 * grid.clear_px + 1
    clean = cv2.bitwise_and(free, cv2.bitwise_not(cv2.dilate(added, np.ones((k, k), np.uint8))))
    du = cv2.dilate(mine, np.ones((1, 3), np.uint8))
    dv = cv2.dilate(mine, np.ones((3, 1), np.uint8))
    ring_u = cv2.bitwise_and(cv2.subtract(du, dv), clean)
    ring_v = cv2.bitwise_and(cv2.subtract(dv, du), clean)
    if cv2.countNonZero(ring_u) < 20 or cv2.countNonZero(ring_v) < 20:
        return None
    box, pred, far = _blurred_near(mine01, added,
                                   edge_spread(frac, mine01, ring_u, True, grid.sigmas),
                                   edge_spread(frac, mine01, ring_v, False, grid.sigmas),
                                   grid.away_px)
    rows, cols = _bands_in_excess(added, box, frac[box], pred, far, noise, limits,
                                  grid.samples_per_pixel)
    return rows + (box[0].start or 0), cols + (box[1].start or 0)


def _bands_in_excess(added: np.ndarray, box, frac: np.ndarray, pred: np.ndarray,
                     far: np.ndarray, noise: float, limits: tuple[float, float],
                     samples_per_pixel: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """The test of :func:`kept_band_pixels` on the bands ``added`` in ``box`` (``frac``,
    ``pred``: measured and predicted fraction there, ``far``: where the pixels lie ``away_px``
    or more outside the outline, ``noise`` the pixel noise as a fraction; ``limits`` (z,
    least mean excess)): the kept bands' pixels (rows, columns in ``box``). At the bands'
    pixels only (a list: they are a few hundred of the box's)."""
    import cv2
    z, least = limits
    bands = added[box]
    n, lab = components(bands)
    xy = cv2.findNonZero(bands).reshape(-1, 2)
    rows, cols = xy[:, 1], xy[:, 0]
    label = lab[rows, cols]
    away = far[rows, cols]
    excess = frac[rows, cols] - pred[rows, cols]
    count = np.bincount(label[away], minlength=n).astype(float)
    mean = np.bincount(label[away], excess[away], minlength=n) / np.maximum(count, 1.0)
    stderr = noise / np.sqrt(np.maximum(count * samples_per_pixel, 1.0))
    keep = (mean > z * stderr) & (mean > least) & (count >= 2)
    keep[0] = False
    kept = keep[label]
    return rows[kept], cols[kept]


def _bands_box(mine: np.ndarray, added: np.ndarray, grid: BlurGrid = FULL_GRID):
    """Slices of the box of :func:`bands_past_blur`'s figures on ``grid``: that of ``mine``
    and ``added`` (uint8) grown by the reach of :func:`_blurred_near` (its box then lies as
    it would in the whole array) and of :func:`lump_level_inside`'s average."""
    import cv2
    xm, ym, wm, hm = cv2.boundingRect(mine)
    xa, ya, wa, ha = cv2.boundingRect(added)
    if wm == 0 or wa == 0:
        return np.s_[:, :]
    reach = max(_gauss_1d(grid.sigmas[-1]).size // 2 + 2, grid.reach_px)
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
