"""The coarse cut on the segmentation grid: the frame reduced, material against the belt model
(:func:`segment_coarse`, :func:`hysteresis`), the belt's pixel noise, the local belt around a
region, and touching lumps split at the ridge of the distance map (:func:`split_region`).
"""
from __future__ import annotations

import logging

import numpy as np

from perception.background import BeltBackground, light_gain, reduce
from perception.lumps.masks import close_within
from perception.lumps.medians import _mad_of_whole_numbers
from perception.lumps.records import Coarse, DetectorSettings

log = logging.getLogger(__name__)


def _peaks(dist: np.ndarray, min_cells: float) -> list[tuple[float, int, int]]:
    """Plateaus of local maxima of ``dist`` higher than ``min_cells``: (height, row, col)."""
    import cv2
    is_max = cv2.bitwise_and(cv2.compare(dist, cv2.dilate(dist, np.ones((5, 5), np.uint8)),
                                         cv2.CMP_GE), cv2.compare(dist, min_cells, cv2.CMP_GE))
    n, lab = cv2.connectedComponents(is_max, connectivity=8)
    if n <= 1:
        return []
    on = cv2.findNonZero(is_max).reshape(-1, 2)          # the few plateau cells (x, y)
    at = on[:, 1].astype(np.int64) * lab.shape[1] + on[:, 0]
    first = np.full(n, at.max())
    np.minimum.at(first, lab[on[:, 1], on[:, 0]], at)    # each plateau's first cell
    rows, cols = np.divmod(first[1:], lab.shape[1])
    out = [(float(dist[r, c]), int(r), int(c)) for r, c in zip(rows, cols, strict=True)]
    return sorted(out, reverse=True)


def split_region(region: np.ndarray, saddle: float, min_cells: float = 3.0
                 ) -> tuple[np.ndarray, int]:
    """Split one region (h, w) uint8 ∈ {0, 255} of the coarse mask into its lumps.

    Peaks of the distance transform, highest first: a peak that a higher one reaches over a
    ridge that stays above ``saddle`` × its own height (one component of dist above that
    level) belongs to that lump; otherwise it starts a lump of its own. Touching lumps meet
    at a neck narrower than either lump, so the ridge between them dips; an irregular single
    lump's does not. Every cell of the ROI then goes to the nearest lump marker
    (:func:`nearest_marker`).
    Returns (labels (h, w) int32 ∈ 1…n over the whole ROI, n); n = 1: labels all 1.
    """
    import cv2
    dist = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    peaks = _peaks(dist, min_cells)
    single = (np.ones(region.shape, np.int32), 1)
    if len(peaks) < 2:
        return single
    tops = [peaks[0]]          # one per lump: a peak that no higher peak reaches over a ridge
    for q in peaks[1:]:        # ≥ saddle × its own height (highest first)
        reached = _reached(cv2.compare(dist, saddle * q[0], cv2.CMP_GT), q[1], q[2])
        if not any(reached[t[1] + 1, t[2] + 1] for t in tops):
            tops.append(q)
    if len(tops) < 2:
        return single
    return nearest_marker(dist, tops, saddle), len(tops)


def _reached(above: np.ndarray, row: int, col: int) -> np.ndarray:
    """The 8-connected component of ``above`` (uint8 mask) holding (row, col), as a mask one
    pixel wider on every side (uint8, 1 on it): a flood fill visits that component only, where
    labelling visits the whole region twice (the same component)."""
    import cv2
    h, w = above.shape
    reached = np.zeros((h + 2, w + 2), np.uint8)
    cv2.floodFill(above, reached, (col, row), 0, 0, 0, 8 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
    return reached


def nearest_marker(dist: np.ndarray, tops: list[tuple[float, int, int]], saddle: float
                   ) -> np.ndarray:
    """Labels 1…n (h, w) int32: each cell goes to the nearest of the lumps' markers. The
    markers are the components of dist above one common level (``saddle`` × the lowest top)
    holding each top, so every marker's edge lies equally far inside its lump's outline and
    the fronts meet at the neck between them. If that level joins two tops, each top's own
    level (``saddle`` × its height) is used instead."""
    import cv2
    level = saddle * min(t[0] for t in tops)
    n, comp = cv2.connectedComponents(cv2.compare(dist, level, cv2.CMP_GT), connectivity=8)
    ids = [comp[t[1], t[2]] for t in tops]
    if len(set(ids)) == len(ids):
        to_lump = np.zeros(n, np.int32)               # component → its lump (0: none)
        to_lump[ids] = np.arange(1, len(ids) + 1)
        markers = to_lump[comp]
    else:
        markers = np.zeros(dist.shape, np.int32)
        for label, t in enumerate(tops, start=1):
            _, own = cv2.connectedComponents((dist > saddle * t[0]).astype(np.uint8))
            markers[own == own[t[1], t[2]]] = label
    src = cv2.compare(markers, 0, cv2.CMP_LE)
    _, nearest = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(nearest.max()) + 1, np.int32)
    on = src == 0
    lut[nearest[on]] = markers[on]
    return lut[nearest]


def segment_coarse(image: np.ndarray, s: DetectorSettings,
                   background: BeltBackground | None) -> tuple[Coarse, BeltBackground]:
    """Reduce the frame, get the belt model, cut material, close. Returns the coarse frame and
    the model used (estimated from this frame when ``background`` is None)."""
    small = reduce(image, s.scale)
    light = None
    if s.belt_level is not None:
        h, w = small.shape
        background = BeltBackground(s.scale, np.full((h, w), s.belt_level, np.float32),
                                    np.ones((h, w), np.float32), np.ones((h, w), np.float32))
    elif background is None:
        background = BeltBackground.estimate(small, s.scale, s.contrast)
    elif background.mean.shape != small.shape or background.scale != s.scale:
        raise ValueError(f"belt background {background.mean.shape} at 1/{background.scale} "
                         f"does not fit a {image.shape} frame at 1/{s.scale}")
    else:
        light = light_gain(small, background.mean, s.contrast)
    lit = background if light is None else lit_model(background, light, s.contrast)
    strong, weak = lit.foreground(small, s.contrast, s.k_sigma, also=s.weak)
    mask = hysteresis(weak, strong, s.weak_reach_cells)
    if s.close_cells:
        k = np.ones((2 * s.close_cells + 1,) * 2, np.uint8)
        strong, mask = close_within(strong, k), close_within(mask, k)
    noise = pixel_noise(image, mask, s.scale)
    return Coarse(small, lit.mean, mask, strong, s.scale, noise, light), background


def lit_model(background: BeltBackground, light: np.ndarray, contrast: float) -> BeltBackground:
    """The learned model under the frame's ``light`` (:func:`light_gain`); a warning when the
    light differs from the model's by more than ``contrast`` (without it the frame's belt
    would have been material)."""
    lo, mid, hi = (float(q) for q in np.percentile(light, [0, 50, 100]))
    if max(abs(lo - 1.0), abs(hi - 1.0)) > contrast:
        log.warning("the frame's light is %+.0f %% off the learned belt's (rows %+.0f … %+.0f "
                    "%%; a lamp changed or flickers?): taken out", 100 * (mid - 1.0),
                    100 * (lo - 1.0), 100 * (hi - 1.0))
    return background.lit(light)


def pixel_noise(image: np.ndarray, mask: np.ndarray, scale: int, every: int = 64) -> float:
    """The belt's grey noise per pixel (std, grey levels): from the differences of pixels two
    apart along every ``every``-th row (every third pair), on belt cells away from material (``mask`` on the
    ``scale`` grid): sensor noise and the belt's fine grain, without its slow shading."""
    import cv2
    rows = image[::every].astype(np.int16)
    d = rows[:, 2::3] - rows[:, :-2:3]
    free = cv2.dilate(mask, np.ones((5, 5), np.uint8)) == 0
    cell_rows = np.minimum(np.arange(0, image.shape[0], every) // scale, mask.shape[0] - 1)
    cols = np.minimum(np.arange(d.shape[1]) * 3 // scale, mask.shape[1] - 1)
    use = free[cell_rows][:, cols]
    if use.sum() < 100:
        return 2.0
    return float(1.4826 * _mad_of_whole_numbers(d[use]) / np.sqrt(2.0))


def hysteresis(weak: np.ndarray, strong: np.ndarray, reach_cells: int) -> np.ndarray:
    """``strong`` plus the cells of ``weak`` within ``reach_cells`` of it (uint8 masks): a
    lump's faint edge joins it, faint belt patches further away (mottle) do not, and cannot
    bridge two lumps."""
    import cv2
    k = np.ones((2 * reach_cells + 1,) * 2, np.uint8)
    return cv2.bitwise_or(strong, cv2.bitwise_and(weak, cv2.dilate(strong, k)))


def local_belt(small: np.ndarray, belt: np.ndarray, material: np.ndarray,
               sigma_cells: float = 4.0) -> np.ndarray:
    """The belt model ``belt`` (cells) corrected by this frame's belt around a region: the
    difference frame − model on the belt cells (``material`` (uint8) dilated by a cell left
    out: blurred edges are not belt), averaged over a box ± ``sigma_cells`` and spread under the
    region. A learned model holds the mean over many frames of a moving belt; the belt under
    the camera now has its own shading (mottle, wear, wet patches) of a few grey levels, which
    a fractional edge measurement would otherwise read as lump."""
    import cv2
    free = cv2.compare(cv2.dilate(material, np.ones((3, 3), np.uint8)), 0, cv2.CMP_EQ)
    if cv2.countNonZero(free) < 8:
        return belt
    free = cv2.min(free, 1).astype(np.float32)
    k = (2 * int(round(sigma_cells)) + 1,) * 2      # a box ≈ the Gaussian's width, cheaper
    num = cv2.blur(cv2.multiply(cv2.subtract(small, belt), free), k)
    den = cv2.blur(free, k)
    shift = np.zeros(den.shape, np.float32)         # 0 where no belt cell is near
    cv2.copyTo(cv2.divide(num, den), cv2.compare(den, 1e-3, cv2.CMP_GT), shift)
    return cv2.add(belt, shift)



def off_band_across_view(contour: np.ndarray, shape: tuple[int, int], thin_cells: float
                         ) -> list[np.ndarray] | None:
    """None when a coarse region (``contour`` on the grid of ``shape``) does not reach two
    opposite edges of the image. Else it holds a band across the whole view — the belt's
    edge moved (the belt sways), a streak along the belt, a seam across it: a lump that long
    would be larger than the view — and the outlines (grid contours) of what lies on it are
    returned: its parts thicker than 2 × ``thin_cells`` (an opening), grown back within the
    region by ``thin_cells`` (their own outline, and stubs of the band that short); none for
    a band alone. None too when what would be left out is less than a band one cell thick
    half the way across (a lump larger than the view, cut by two edges)."""
    import cv2
    x, y, w, h = cv2.boundingRect(contour)
    hs, ws = shape
    if not ((x == 0 and w == ws) or (y == 0 and h == hs)):
        return None
    pad = int(np.ceil(thin_cells)) + 1
    region = np.zeros((h + 2 * pad, w + 2 * pad), np.uint8)
    cv2.drawContours(region, [contour - [x - pad, y - pad]], 0, 255, thickness=-1)
    r = int(np.ceil(thin_cells))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
    thick = cv2.morphologyEx(region, cv2.MORPH_OPEN, disc)
    if not thick.any():
        return []
    lumps = cv2.bitwise_and(region, cv2.dilate(thick, disc))
    if cv2.countNonZero(region) - cv2.countNonZero(lumps) < max(w, h) / 2:
        return None            # nothing like a band left out: a lump larger than the view
    parts, _ = cv2.findContours(lumps, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [p + [x - pad, y - pad] for p in parts]
