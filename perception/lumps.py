"""Lump detection on belt images: segmentation, splitting, sub-pixel centroid, size, features.

Pipeline for one greyscale frame (H, W) uint8, built for real belts (uneven light, dark
material near the belt's grey, glints, touching and veined lumps):

1. The frame is area-averaged onto a grid ``scale`` (4) times coarser, where all segmentation
   happens. The belt's grey there comes from a :class:`perception.background.BeltBackground`:
   learned from belt frames and updated slowly (the flat field of light and lens, with the
   belt's own spread per cell), or estimated from the frame alone.
2. Material = cells whose grey differs from the belt's by more than the larger of
   ``contrast`` × the belt's grey (a ratio, so it holds under any light) and ``k_sigma`` ×
   the belt's spread; dark and bright material both count. A closing (``close_cells``,
   :func:`close_within`: the outside of the image is belt, except next to a region that
   already reaches the edge) joins fragments of one lump torn apart by its veins; outer
   contours fill the holes glints and veins leave.
3. Touching lumps (:func:`split_region`): peaks of the region's distance transform, merged
   when the ridge between them stays above ``split_saddle`` × the lower peak (one lump with
   an irregular outline), else split to the nearest marker.
4. Each region is refined at full resolution (:func:`refine_group`): its edge re-cut at half
   height between the local belt grey (the model corrected by this frame's belt around it,
   :func:`local_belt`) and each lump's own grey (:func:`part_levels`, per pixel polarity);
   veins that reach the outline are kept (:func:`vein_patches`: notches a 16 px closing
   takes in whose grey is off the belt's by more than its noise allows, whose grain is the
   lump's, or which the lump surrounds), and so are a veined lump's belt-grey bands along
   its outline (:func:`outline_veins`: measured against the lump's own veins). A touching
   pair is re-split (:func:`cut_at_neck`) along the grey boundary
   between the two neck notches (:func:`contact_path`), the belt wedges either side of the
   contact left out (:func:`wedges`), each lump the piece the boundary cuts off
   (:func:`pieces_by_cut`). Area and centroid are the pixel moments of the result;
   equivalent radius sqrt(area/π); ``border`` if it comes within ``border_margin_px`` of the
   image edge (its centroid is then that of the visible part only).
5. Features for classification from the part's interior (away from the blurred edge) with the
   light taken out (grey divided by the belt model and times its median), see
   :data:`FEATURE_NAMES`.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import numpy as np

from perception.background import BeltBackground, reduce
from perception.heap import retain_freed_memory

log = logging.getLogger(__name__)

FEATURE_NAMES = (
    "grey",          # mean grey inside the lump, light taken out (grey levels at the belt's
                     # median light)
    "log_contrast",  # ln(|belt − lump| / belt), the relative difference to the belt around
                     # it (floored at 1e-3); a log, so that belt-like regions (≈ 0) lie far out
    "grey_std",      # std of grey inside the lump (same scale as "grey")
    "fine_texture",  # mean |I(v+1, u) − I(v, u)| inside the lump: vertical neighbours, i.e.
                     # across the direction of motion blur (same scale as "grey")
    "bright_fraction",  # fraction of interior pixels brighter than mean + 3·grey_std (glints)
    "dark_fraction",    # fraction of interior pixels darker than mean − 3·grey_std
)


VEIN_TEXTURE = 3.0   # a vein patch's grey variance over the belt's noise variance (0: off)


@dataclass
class DetectorSettings:
    """Settings of :func:`detect_lumps`. Pixel sizes refer to the full-resolution image."""

    contrast: float = 0.12           # |grey − belt| / belt that counts as material
    k_sigma: float = 4.0             # ... and at least this many belt spreads (learned model)
    min_area_px: float = 8000.0      # ≈ 27 mm equivalent diameter at 0.27 mm/px
    border_margin_px: int = 2
    scale: int = 4                   # segmentation grid: one cell = scale × scale pixels
    close_cells: int = 1             # closing radius (cells) that joins fragments of a lump
    weak: float = 0.6                # a lump's edge cells reach down to weak × the cut ...
    weak_reach_cells: int = 2        # ... within this many cells of the strong cut
    split_saddle: float = 0.75       # ridge / lower peak of the distance map below this: split
    close_px: int = 3                # full-resolution closing of the refined outline
    edge_neighbours: int = 3         # where the cut lies within speck_sigma × the belt's pixel
    speck_sigma: float = 3.0         # noise of its grey, a pixel past it needs this many of
                                     # its 3 × 3 past it (itself included) (0: off)
    vein_level: float = 0.12          # pixels past this fraction from belt to lump grey ...
    vein_margin_px: int = 3          # ... and this far from the belt are lump (0: off)
    vein_close_px: float = 16.0      # veins reaching the outline: notches narrower than this
    vein_z: float = 5.0              # ... whose grey is this many standard errors off the belt
    vein_band_px: int = 7            # veined lumps: belt-grey bands up to this far outside the
                                     # outline that are off the belt's grey (0: off)
    feature_inset_px: int = 8        # band inside the outline without features (≥ scale)
    belt_level: float | None = None  # a fixed belt grey instead of the background model


@dataclass
class Lump:
    """One detected lump. ``u, v`` px (centre of pixel (0, 0) at (0, 0)); ``area_px`` px²."""

    u: float
    v: float
    area_px: float
    radius_px: float
    border: bool
    bbox: tuple[int, int, int, int]          # x, y, w, h
    features: np.ndarray                     # (len(FEATURE_NAMES),)
    contour: np.ndarray = field(repr=False)  # (M, 2) int32 outline (first, coarse cut)
    cls: str = "unknown"
    score: float = float("nan")

    @property
    def extent_px(self) -> float:
        """Largest distance from the centroid to the outline, px (≥ ``radius_px``; the radius
        a sieve needs to know whether a lump reaches the image edge)."""
        d = self.contour.astype(float) - [self.u, self.v]
        return float(np.sqrt((d ** 2).sum(axis=1).max())) if len(d) else 0.0

    def as_dict(self) -> dict:
        """The ``sortcal detect`` JSON record."""
        return {"u": round(float(self.u), 3), "v": round(float(self.v), 3),
                "area_px": round(float(self.area_px), 1),
                "radius_px": round(float(self.radius_px), 2),
                "extent_px": round(self.extent_px, 2), "border": bool(self.border),
                "class": self.cls,
                "score": None if np.isnan(self.score) else round(float(self.score), 4)}


@dataclass
class Coarse:
    """One frame on the segmentation grid: ``small`` reduced grey and ``belt`` its belt grey
    (model), both (h, w) float32; ``mask`` (h, w) uint8 material (strong cut plus the weak
    cells next to it) and ``strong`` the strong cut, both after the closing;
    ``pixel_noise`` the belt's grey noise per full-resolution pixel."""

    small: np.ndarray
    belt: np.ndarray
    mask: np.ndarray
    strong: np.ndarray
    scale: int
    pixel_noise: float = 2.0


def _peaks(dist: np.ndarray, min_cells: float) -> list[tuple[float, int, int]]:
    """Plateaus of local maxima of ``dist`` higher than ``min_cells``: (height, row, col)."""
    import cv2
    is_max = cv2.bitwise_and(cv2.compare(dist, cv2.dilate(dist, np.ones((5, 5), np.uint8)),
                                         cv2.CMP_GE), cv2.compare(dist, min_cells, cv2.CMP_GE))
    n, lab = cv2.connectedComponents(is_max, connectivity=8)
    flat = lab.ravel()
    on = np.flatnonzero(is_max)
    _, first = np.unique(flat[on], return_index=True)      # each plateau's first cell
    rows, cols = np.divmod(on[first], lab.shape[1])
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
        _, comp = cv2.connectedComponents(cv2.compare(dist, saddle * q[0], cv2.CMP_GT),
                                          connectivity=8)
        if not any(comp[q[1], q[2]] == comp[t[1], t[2]] for t in tops):
            tops.append(q)
    if len(tops) < 2:
        return single
    return nearest_marker(dist, tops, saddle), len(tops)


def nearest_marker(dist: np.ndarray, tops: list[tuple[float, int, int]], saddle: float
                   ) -> np.ndarray:
    """Labels 1…n (h, w) int32: each cell goes to the nearest of the lumps' markers. The
    markers are the components of dist above one common level (``saddle`` × the lowest top)
    holding each top, so every marker's edge lies equally far inside its lump's outline and
    the fronts meet at the neck between them. If that level joins two tops, each top's own
    level (``saddle`` × its height) is used instead."""
    import cv2
    level = saddle * min(t[0] for t in tops)
    _, comp = cv2.connectedComponents((dist > level).astype(np.uint8), connectivity=8)
    ids = [comp[t[1], t[2]] for t in tops]
    markers = np.zeros(dist.shape, np.int32)
    if len(set(ids)) == len(ids):
        for label, cid in enumerate(ids, start=1):
            markers[comp == cid] = label
    else:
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
    if s.belt_level is not None:
        h, w = small.shape
        background = BeltBackground(s.scale, np.full((h, w), s.belt_level, np.float32),
                                    np.ones((h, w), np.float32), np.ones((h, w), np.float32))
    elif background is None:
        background = BeltBackground.estimate(small, s.scale, s.contrast)
    elif background.mean.shape != small.shape or background.scale != s.scale:
        raise ValueError(f"belt background {background.mean.shape} at 1/{background.scale} "
                         f"does not fit a {image.shape} frame at 1/{s.scale}")
    strong, weak = background.foreground(small, s.contrast, s.k_sigma, also=s.weak)
    mask = hysteresis(weak, strong, s.weak_reach_cells)
    if s.close_cells:
        k = np.ones((2 * s.close_cells + 1,) * 2, np.uint8)
        strong, mask = close_within(strong, k), close_within(mask, k)
    noise = pixel_noise(image, mask, s.scale)
    return Coarse(small, background.mean, mask, strong, s.scale, noise), background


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


def _mad_of_whole_numbers(values: np.ndarray) -> np.float32:
    """``np.median(np.abs(x - np.median(x)))`` of ``x = values.astype(np.float32)`` for
    whole numbers in −255…255 (grey differences), exactly, from two histograms instead of two
    sorts: a median is the middle value or the mean of the two middle ones, so doubled it is
    a whole number."""
    v = values.astype(np.int32).ravel() + 255
    middle = ((v.size - 1) // 2, v.size // 2)
    lo, hi = _ranked(np.bincount(v, minlength=511), middle)
    lo2, hi2 = _ranked(np.bincount(np.abs(2 * v - (lo + hi))), middle)  # 2 |x − median|
    return np.float32((lo2 + hi2) / 4.0)


def _ranked(counts: np.ndarray, ranks: tuple[int, int]) -> tuple[int, int]:
    """The values of the given ranks (0 = smallest) of a sample given by its ``counts``
    per whole value 0, 1, …"""
    cum = np.cumsum(counts)
    return tuple(int(np.searchsorted(cum, r, side="right")) for r in ranks)


def close_within(mask: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Morphological closing of ``mask`` (uint8) that treats the outside of the image as
    background, plus ``mask`` itself: it bridges gaps inside the image but never grows a
    region towards the image edge (OpenCV's default border takes the outside as material for
    the erosion, so a closing there fills the belt between a lump and the edge and makes a
    complete lump look cut). Near where a region already reaches the edge it is closed as if
    it went on beyond it."""
    import cv2
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    out = cv2.bitwise_or(closed, mask)
    for side in _EDGES:     # where a region already reaches the edge (a cut lump), it goes
        if side(mask)[0].any():     # on beyond it: the outside counts as the region there
            _close_at_edge(side(mask), side(kernel), side(out))
    return out


# each edge of an array as the first row of a view (flipped / transposed), so that one
# function handles all four; applied to a kernel too, it gives the kernel of that view
_EDGES = (lambda a: a, lambda a: a[::-1], lambda a: a.T, lambda a: a.T[::-1])


def _close_at_edge(mask: np.ndarray, kernel: np.ndarray, out: np.ndarray) -> None:
    """``out`` |= the closing of ``mask`` with the outside left out (OpenCV's default border)
    where it lies within two ``kernel`` reaches (its dilation twice; odd kernel) of
    ``mask``'s pixels on the first row, in place. Computed in a strip of four reaches along
    that row: closing a pixel two reaches deep looks two reaches further, no more."""
    import cv2
    reach = 2 * (kernel.shape[0] // 2)
    depth = min(mask.shape[0], 2 * reach + 1)
    strip = np.ascontiguousarray(mask[:depth])
    kernel = np.ascontiguousarray(kernel)
    rim = np.zeros_like(strip)
    rim[0] = strip[0]
    near = cv2.dilate(rim, kernel, iterations=2)
    extra = cv2.bitwise_and(cv2.morphologyEx(strip, cv2.MORPH_CLOSE, kernel), near)
    band = min(depth, reach + 1)
    out[:band] |= extra[:band]


def hysteresis(weak: np.ndarray, strong: np.ndarray, reach_cells: int) -> np.ndarray:
    """``strong`` plus the cells of ``weak`` within ``reach_cells`` of it (uint8 masks): a
    lump's faint edge joins it, faint belt patches further away (mottle) do not, and cannot
    bridge two lumps."""
    import cv2
    k = np.ones((2 * reach_cells + 1,) * 2, np.uint8)
    return cv2.bitwise_or(strong, cv2.bitwise_and(weak, cv2.dilate(strong, k)))


def _up(cells: np.ndarray, scale: int, shape: tuple[int, int]) -> np.ndarray:
    """Cells → pixels (nearest), cropped to ``shape`` (the image edge may cut the last cell)."""
    import cv2
    h, w = cells.shape
    if scale == 4 and cells.dtype == np.uint8:    # each byte 4× across (one uint32), rows 4×
        wide = (cells.astype(np.uint32) * np.uint32(0x01010101)).view(np.uint8)
        big = np.empty((h, 4, 4 * w), np.uint8)
        big[:] = wide[:, None, :]                 # = INTER_NEAREST, ≈ 7× faster
        return big.reshape(4 * h, 4 * w)[:shape[0], :shape[1]]
    big = cv2.resize(cells, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    return big[:shape[0], :shape[1]]


@dataclass
class Group:
    """A region of the coarse mask at full resolution: ``roi`` (the image under it), ``origin``
    (x0, y0) px, ``refined`` (the half-height cut with veins and holes filled), ``core`` (the
    interior used for features) and ``parts`` (uint8 labels 1…n_parts, one per lump; None for
    one lump) — all the ROI's shape."""

    roi: np.ndarray
    origin: tuple[int, int]
    refined: np.ndarray
    core: np.ndarray
    parts: np.ndarray | None
    n_parts: int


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


def _upsample(cells: np.ndarray, scale: int, shape: tuple[int, int]) -> np.ndarray:
    """Cells (float32) → pixels, bilinear between cell centres, cropped to ``shape``."""
    import cv2
    h, w = cells.shape
    return cv2.resize(cells, (w * scale, h * scale),
                      interpolation=cv2.INTER_LINEAR)[:shape[0], :shape[1]]


def _upsample_window(cells: np.ndarray, scale: int, shape: tuple[int, int],
                     window: tuple[int, int, int, int]) -> np.ndarray:
    """``_upsample(cells, scale, shape)[y0:y1, x0:x1]`` for ``window`` (y0, y1, x0, x1),
    from the cells under the window and one more on each side only (bilinear between cell
    centres needs no further)."""
    y0, y1, x0, x1 = window
    h, w = cells.shape
    r0, r1 = max(0, y0 // scale - 1), min(h, (y1 - 1) // scale + 2)
    c0, c1 = max(0, x0 // scale - 1), min(w, (x1 - 1) // scale + 2)
    big = _upsample(cells[r0:r1, c0:c1], scale, ((r1 - r0) * scale, (c1 - c0) * scale))
    return big[y0 - r0 * scale:y1 - r0 * scale, x0 - c0 * scale:x1 - c0 * scale]


def part_levels(small: np.ndarray, strong: np.ndarray, region: np.ndarray,
                labels: np.ndarray, n: int, belt: np.ndarray, sigma_cells: float = 3.0,
                erode_cells: int = 2) -> np.ndarray:
    """Local grey of each lump's interior over a region's cells (float32): per lump (coarse
    ``labels`` 1…n), the box average (± ``sigma_cells``) of its interior cells
    (``strong`` eroded by ``erode_cells``), its mean where no interior is near. Per lump, so
    that a dark and a light lump touching each keep their own grey up to the split."""
    import cv2
    kk = 2 * erode_cells + 1
    interior = cv2.erode(strong, np.ones((kk, kk), np.uint8))      # (masks 0/255)
    box = (2 * int(round(sigma_cells)) + 1,) * 2
    out = belt.copy()
    for p in range(1, n + 1):
        own = cv2.compare(labels, p, cv2.CMP_EQ)
        cells = cv2.bitwise_and(interior, own)
        if not cv2.countNonZero(cells):
            cells = cv2.bitwise_and(strong, own)
            if not cv2.countNonZero(cells):
                cells = cv2.bitwise_and(own, region)
        if not cv2.countNonZero(cells):
            continue
        w = cv2.min(cells, 1).astype(np.float32)
        num = cv2.blur(cv2.multiply(small, w), box)
        den = cv2.blur(w, box)
        level = np.full(den.shape, float(small[cells > 0].mean()), np.float32)  # none near
        cv2.copyTo(cv2.divide(num, den), cv2.compare(den, 0.05, cv2.CMP_GT), level)
        cv2.copyTo(level, own, out)
    return out


def wrong_side_cells(lump: np.ndarray, small: np.ndarray, strong: np.ndarray,
                     region: np.ndarray, belt: np.ndarray):
    """The cells of a single lump (coarse ``region``) where its grey ``lump`` (float32
    cells, :func:`part_levels`) lies on the wrong side of the belt's grey, and half its own
    contrast there; None if there are none. A lump is darker or lighter than the belt as a
    whole (the side of most of its ``strong`` cells); near a coal lump's outline, glints and
    belt-grey veins can lift the local interior mean above the belt's grey, and the
    half-height cut there takes the lump's dark pixels for belt. Its own contrast: the local
    mean of its interior cells on its side (:func:`part_levels` of those), else their median.
    (Not for touching lumps: next to the contact the coarse split may give a cell the other
    lump's grey, which is right.) Returns (half the contrast (float32 cells: the largest of
    the 3 × 3 neighbours'), the wrong cells and their neighbours (uint8)) or None."""
    import cv2
    diff = lump - belt
    own = region > 0
    d = (small - belt)[own & (strong > 0)]
    side = 1.0 if d.size and np.count_nonzero(d > 0) * 2 > d.size else -1.0
    wrong = own & (side * diff <= 0)
    if not wrong.any():
        return None
    same = cv2.compare(side * (small - belt), 0, cv2.CMP_GT)
    labels = own.astype(np.uint8)
    out = part_levels(small, cv2.bitwise_and(strong, same), region, labels, 1, belt)
    good = own & (side * diff > 0)
    flat = wrong & (side * (out - belt) <= 0)
    out[flat] = belt[flat] + (np.median(diff[good]) if good.any() else side)
    k3 = np.ones((3, 3), np.uint8)    # and the cells next to them (the cut's bilinear spread
    half = np.where(wrong, 0.5 * np.abs(out - belt), 0).astype(np.float32)   # reaches a cell)
    return cv2.dilate(half, k3), cv2.dilate(wrong.astype(np.uint8) * 255, k3)


def past_either_cut(roi: np.ndarray, edge: np.ndarray, wrong, belt: np.ndarray, scale: int,
                    grown: np.ndarray) -> np.ndarray:
    """``edge`` (uint8, pixels past the half-height cut) re-cut on the cells of
    :func:`wrong_side_cells` (``wrong``: its result or None) and the cells next to them:
    there a pixel is past the cut if it lies further than half the lump's own contrast from
    the belt's grey, on either side. There the lump shows both its surface and the glints
    and veins that lifted the mean past the belt's grey; a cut between the belt and that
    mean would take belt noise for lump. In place; within ``grown``."""
    import cv2
    if wrong is None:
        return edge
    half, cells = wrong
    shape = edge.shape
    lo = _up(np.clip(np.rint(belt - half), 0, 255).astype(np.uint8), scale, shape)
    hi = _up(np.clip(np.rint(belt + half), 0, 255).astype(np.uint8), scale, shape)
    here = cv2.bitwise_and(_up(cells, scale, shape), grown)
    past = cv2.bitwise_or(cv2.compare(roi, lo, cv2.CMP_LT), cv2.compare(roi, hi, cv2.CMP_GT))
    cv2.bitwise_and(edge, cv2.bitwise_not(here), dst=edge)
    return cv2.bitwise_or(edge, cv2.bitwise_and(past, here), dst=edge)


def beyond(roi: np.ndarray, level: np.ndarray, darker: np.ndarray) -> np.ndarray:
    """Pixels (uint8 mask) past ``level`` (uint8) towards the lump: darker than it where the
    lump is darker than the belt (``darker``: uint8 mask, or True / False for all), lighter
    elsewhere."""
    import cv2
    if darker is True or darker is False:
        return cv2.compare(roi, level, cv2.CMP_LT if darker else cv2.CMP_GT)
    lighter = cv2.bitwise_not(darker)       # there 255 − x: a > b ⇔ 255 − a < 255 − b
    return cv2.compare(cv2.bitwise_xor(roi, lighter), cv2.bitwise_xor(level, lighter),
                       cv2.CMP_LT)


def refine_group(image: np.ndarray, coarse: Coarse, contour: np.ndarray,
                 s: DetectorSettings) -> Group | None:
    """Re-cut one coarse region at full resolution and split it into its lumps.

    The edge is cut at half height between the local belt and lump greys: a level cut of a
    blurred edge lies on the true outline only at half height (a cut nearer the belt dilates
    the region by an amount that depends on blur and contrast, and dilating an irregular
    outline moves its centroid). The cut is taken inside the coarse region grown by a cell;
    pixels ``feature_inset_px`` inside it count as lump whatever their grey (glints, veins).
    """
    import cv2
    sc = s.scale
    H, W = image.shape
    hs, ws = coarse.mask.shape
    x, y, w, h = cv2.boundingRect(contour)
    x0, y0, x1, y1 = max(0, x - 2), max(0, y - 2), min(ws, x + w + 2), min(hs, y + h + 2)
    region = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(region, [contour - [x0, y0]], 0, 255, thickness=-1)
    X0, Y0 = x0 * sc, y0 * sc
    X1, Y1 = W if x1 == ws else x1 * sc, H if y1 == hs else y1 * sc
    roi = image[Y0:Y1, X0:X1]
    shape = roi.shape
    small_c = coarse.small[y0:y1, x0:x1]
    belt_c = local_belt(small_c, coarse.belt[y0:y1, x0:x1], coarse.mask[y0:y1, x0:x1])
    strong = cv2.bitwise_and(coarse.strong[y0:y1, x0:x1], region)
    labels_c, n = split_region(region, s.split_saddle)
    lump_c = part_levels(small_c, strong, region, labels_c, n, belt_c)
    wrong = wrong_side_cells(lump_c, small_c, strong, region, belt_c) if n == 1 else None
    darker_c = cv2.compare(lump_c, belt_c, cv2.CMP_LT)         # per cell: both polarities
    n_dark = cv2.countNonZero(darker_c)
    darker = (True if n_dark == darker_c.size else False if n_dark == 0
              else _up(darker_c, sc, shape))
    cut, faint = _resize_u8_pair(0.5 * (belt_c + lump_c), sc, shape,
                                 belt_c + s.vein_level * (lump_c - belt_c) if s.vein_level else None)
    grown = _up(cv2.dilate(region, np.ones((3, 3), np.uint8)), sc, shape)
    k = 2 * int(np.ceil(s.feature_inset_px / sc)) + 1
    core = _up(cv2.erode(strong, np.ones((k, k), np.uint8)), sc, shape)
    edge = cv2.bitwise_and(beyond(roi, cut, darker), grown)
    edge = past_either_cut(roi, edge, wrong, belt_c, sc, grown)
    if s.edge_neighbours and s.speck_sigma:
        edge = drop_noise_past_cut(edge, region, belt_c, lump_c, sc,
                                   s.speck_sigma * coarse.pixel_noise, s.edge_neighbours)
    refined = cv2.bitwise_or(edge, core)
    if s.vein_level:    # veins: lighter than half height, but not belt, and away from it
        kv = np.ones((2 * s.vein_margin_px + 1,) * 2, np.uint8)
        veins = cv2.erode(cv2.bitwise_and(beyond(roi, faint, darker), grown), kv)
        veins = cv2.bitwise_and(veins, _up(strong, sc, shape))   # not a faint belt patch
        refined = cv2.bitwise_or(refined, veins)
    if s.close_px:      # narrow notches veins leave in the outline (the outline is smooth)
        kc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * s.close_px + 1,) * 2)
        refined = cv2.bitwise_and(close_within(refined, kc), grown)
    veins = None
    if s.vein_close_px:
        def veins(mask):
            return vein_patches(roi, mask, grown, belt_c, lump_c, sc, coarse.pixel_noise,
                                s.vein_close_px, s.vein_z)
    if veins is not None and n == 1:
        refined = cv2.bitwise_or(refined, veins(refined))
    refined = fill_holes(refined)
    if s.vein_band_px and n == 1:   # veins along the outline as thin bands (veined lumps)
        refined = with_outline_veins(refined, roi, core, edge, grown, belt_c, lump_c, coarse, s)
    parts = None
    if n > 1:
        parts = cv2.min(_up(labels_c.astype(np.uint8), sc, shape), refined)   # refined: 0/255
        if n == 2:
            parts = cut_at_neck(refined, parts, 6 * sc, roi, belt_c, sc)
        if veins is not None:      # per lump: the wedge between two lumps is no vein of one
            part_veins(parts, n, veins, roi, grown, belt_c, lump_c, coarse.pixel_noise, s)
        join_pieces(parts, n, grown)
        if s.vein_band_px:         # per lump, never across the contact
            with_part_outline_veins(parts, n, roi, core, edge, grown, belt_c, lump_c, coarse, s)
        refined = cv2.compare(parts, 0, cv2.CMP_GT)
    return Group(roi, (X0, Y0), refined, core, parts, n)


def part_veins(parts: np.ndarray, n: int, veins, roi: np.ndarray, grown: np.ndarray,
               belt: np.ndarray, lump: np.ndarray, noise: float, s: DetectorSettings) -> None:
    """:func:`vein_patches` of each lump of a group (``parts`` uint8 labels 1…n, in place):
    a vein of lump p that lies on no lump becomes p's (the wedge between two lumps is no vein
    of either). ``veins``: vein_patches of a mask over the whole ROI, used where the lump's
    box (:func:`_vein_box`) is not whole cells."""
    import cv2
    sc = s.scale
    for p in range(1, n + 1):
        own = cv2.compare(parts, p, cv2.CMP_EQ)
        box = _vein_box(own, sc, s.vein_close_px)
        if box is None:
            gain = cv2.bitwise_and(veins(own), cv2.compare(parts, 0, cv2.CMP_EQ))
            cv2.bitwise_or(parts, p, dst=parts, mask=gain)
            continue
        (Y0b, Y1b, X0b, X1b), cells = box
        found = vein_patches(roi[Y0b:Y1b, X0b:X1b], own[Y0b:Y1b, X0b:X1b],
                             grown[Y0b:Y1b, X0b:X1b], belt[cells], lump[cells], sc,
                             noise, s.vein_close_px, s.vein_z)
        if cv2.countNonZero(found):
            window = parts[Y0b:Y1b, X0b:X1b]
            window[(found > 0) & (window == 0)] = p


def join_pieces(parts: np.ndarray, n: int, grown: np.ndarray, gap_px: int = 4,
                least_px: int = 40) -> None:
    """Each lump of a group (``parts`` uint8 labels 1…n, in place) whose mask falls apart in
    pieces (one whose outline holds at least ``least_px`` cut off by a belt-grey vein that
    runs round it to the outline: neither a hole nor a notch) joined again across the gap:
    the pixels on no lump (within ``grown``) that a closing of the lump with a disc of radius
    ``gap_px`` takes in, where they touch both its largest piece and another. Only the largest
    piece is traced, so a piece left apart is lost from the outline."""
    import cv2
    for p in range(1, n + 1):
        own = cv2.compare(parts, p, cv2.CMP_EQ)
        outlines = cv2.findContours(own, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)[0]
        if len(outlines) < 2:       # (cheap: a labelling of the ROI costs ≈ 10 × more)
            continue
        areas = [cv2.contourArea(c) for c in outlines]
        main = int(np.argmax(areas))
        others = [outlines[i] for i in range(len(outlines))
                  if i != main and areas[i] >= least_px]
        if others:
            _join_in_box(parts, p, outlines[main], others, grown, gap_px)


def _join_in_box(parts, p, main, others, grown, gap_px):
    """:func:`join_pieces` for lump ``p`` (outlines ``main`` and ``others`` of its pieces) in
    the box of ``others`` grown by three closing radii (the closing is exact two radii in)."""
    import cv2
    H, W = parts.shape
    x, y, w, h = cv2.boundingRect(np.concatenate(others))
    x0, y0 = max(0, x - 3 * gap_px), max(0, y - 3 * gap_px)
    x1, y1 = min(W, x + w + 3 * gap_px), min(H, y + h + 3 * gap_px)
    box = np.s_[y0:y1, x0:x1]
    own = cv2.compare(parts[box], p, cv2.CMP_EQ)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gap_px + 1,) * 2)
    free = cv2.bitwise_and(cv2.compare(parts[box], 0, cv2.CMP_EQ), grown[box])
    gain = cv2.bitwise_and(cv2.morphologyEx(own, cv2.MORPH_CLOSE, disc), free)
    g, glab = cv2.connectedComponents(gain, connectivity=8)
    if g <= 1:
        return
    k3 = np.ones((3, 3), np.uint8)
    near = []
    for outlines in ([main], others):
        drawn = np.zeros_like(own)
        cv2.drawContours(drawn, outlines, -1, 255, -1, offset=(-x0, -y0))
        near.append(cv2.dilate(drawn, k3) > 0)
    both = np.intersect1d(np.unique(glab[near[0]]), np.unique(glab[near[1]]))
    both = both[both > 0]
    if both.size:
        parts[box][np.isin(glab, both)] = p


def with_part_outline_veins(parts: np.ndarray, n: int, roi: np.ndarray, core: np.ndarray,
                            edge: np.ndarray, grown: np.ndarray, belt: np.ndarray,
                            lump: np.ndarray, coarse: Coarse, s: DetectorSettings,
                            clear_px: int = 2) -> None:
    """:func:`with_outline_veins` of each lump of a touching group (``parts`` uint8 labels
    1…n, in place), in the lump's own box (:func:`_band_box`; the whole ROI where that is not
    whole cells), then kept past the edge's blur (:func:`bands_past_blur`): searched only
    where no other lump lies within ``clear_px`` (the other's pixels and its blurred edge
    never become this lump's band), and added only where no lump is."""
    import cv2
    kk = np.ones((2 * clear_px + 1,) * 2, np.uint8)
    for p in range(1, n + 1):
        own = cv2.compare(parts, p, cv2.CMP_EQ)
        box = _band_box(own, s.scale, s.vein_band_px)
        if box is None and not cv2.countNonZero(own):
            continue
        if box is None:
            win = cells = np.s_[:, :]
        else:
            (y0, y1, x0, x1), cells = box
            win = np.s_[y0:y1, x0:x1]
        mine, window = own[win], parts[win]
        occupied = cv2.compare(window, 0, cv2.CMP_GT)       # (0/255 masks: a − b = a ∧ ¬b
        others = cv2.subtract(occupied, mine)               # where b is in a, or a ∧ b = 0)
        free = cv2.subtract(grown[win], cv2.dilate(others, kk))
        core_mine = cv2.bitwise_and(core[win], mine)
        band = with_outline_veins(mine.copy(), roi[win], core_mine,
                                  cv2.bitwise_and(edge[win], mine), free, belt[cells],
                                  lump[cells], coarse, s)
        added = cv2.subtract(band, occupied)                # on no lump
        if cv2.countNonZero(added):
            added = bands_past_blur(added, mine, core_mine, free, roi[win], belt[cells],
                                    lump[cells], s.scale, coarse.pixel_noise)
            window[added > 0] = p


EDGE_SIGMAS_PX = (0.4, 0.6, 0.8, 1.0, 1.25, 1.5, 1.8, 2.2, 2.7, 3.3)


@functools.lru_cache(maxsize=None)
def _gauss_1d(sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    t = np.arange(-r, r + 1, dtype=np.float32)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    return (g / g.sum()).astype(np.float32)


def edge_spread(frac: np.ndarray, level: np.ndarray, ring: np.ndarray, along_u: bool
                ) -> float:
    """The Gaussian σ (px, one of ``EDGE_SIGMAS_PX``) along u (``along_u``) or v of a lump's
    edge blur: the one for which the lump unblurred ``level`` (float32, 0 outside it: see
    :func:`lump_level_inside`) blurred along that axis gives, on the ``ring`` pixels (uint8
    mask: just outside its outline across that axis, on clean outline segments), the median of
    their measured ``frac`` (belt 0 … lump 1). Evaluated at those pixels only."""
    import cv2
    xy = cv2.findNonZero(ring).reshape(-1, 2)
    kernels = _spread_kernels()
    r = kernels.shape[0] // 2
    t = np.arange(-r, r + 1)
    y, x = xy[:, 1:], xy[:, :1]
    across = (x if along_u else y) + t
    inside = np.clip(across, 0, level.shape[1 if along_u else 0] - 1)
    rows = level[y, inside] if along_u else level[inside, x]
    rows[inside != across] = 0.0                # beyond the array: 0, as outside the lump
    pred = np.median(rows @ kernels, axis=0)
    seen = float(np.median(frac[xy[:, 1], xy[:, 0]]))
    return EDGE_SIGMAS_PX[int(np.argmin(np.abs(pred - seen)))]


@functools.lru_cache(maxsize=None)
def _spread_kernels() -> np.ndarray:
    """The Gaussians of ``EDGE_SIGMAS_PX`` as the columns of one matrix (centred, zero-padded
    to the widest)."""
    r = _gauss_1d(EDGE_SIGMAS_PX[-1]).size // 2
    kernels = np.zeros((2 * r + 1, len(EDGE_SIGMAS_PX)), np.float32)
    for i, sigma in enumerate(EDGE_SIGMAS_PX):
        g = _gauss_1d(sigma)
        kernels[r - g.size // 2:r + g.size // 2 + 1, i] = g
    return kernels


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
    den = cv2.boxFilter(w, cv2.CV_16U, k, normalize=False).astype(np.float32)  # counts
    num = cv2.boxFilter(cv2.multiply(frac, w, dtype=cv2.CV_32F), -1, k, normalize=False)
    level = cv2.min(mine, 1).astype(np.float32)                 # 1 where no inner pixel is near
    cv2.copyTo(cv2.divide(num, den), cv2.bitwise_and(mine, cv2.compare(den, 0.5, cv2.CMP_GT)),
               level)
    out[box] = level
    return out


def _grown_box(mask: np.ndarray, margin: int):
    """Slices of ``mask``'s box (uint8) grown by ``margin`` px (within the array), or None
    if it is empty."""
    import cv2
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0:
        return None
    H, W = mask.shape
    return np.s_[max(0, y - margin):min(H, y + h + margin), max(0, x - margin):min(W, x + w + margin)]


def bands_past_blur(added: np.ndarray, mine: np.ndarray, core: np.ndarray, free: np.ndarray,
                    roi: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                    noise: float, z: float = 3.0, away_px: float = 2.0, half: float = 0.5
                    ) -> np.ndarray:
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
    ``belt``, ``lump``: greys on the ``scale`` grid, the ROI starting on a cell."""
    import cv2
    full, crop = added, _bands_box(mine, added)     # all the figures below hold in it
    added, mine, core, free = added[crop], mine[crop], core[crop], free[crop]
    frac, contrast = _fraction_half(roi[crop], belt, lump, 2 * scale,
                                    (crop[0].start, crop[1].start))
    mine01 = lump_level_inside(frac, mine)
    clean = cv2.bitwise_and(free, cv2.bitwise_not(cv2.dilate(added, np.ones((5, 5), np.uint8))))
    du = cv2.dilate(mine, np.ones((1, 3), np.uint8))
    dv = cv2.dilate(mine, np.ones((3, 1), np.uint8))
    ring_u = cv2.bitwise_and(cv2.subtract(du, dv), clean)
    ring_v = cv2.bitwise_and(cv2.subtract(dv, du), clean)
    if cv2.countNonZero(ring_u) < 20 or cv2.countNonZero(ring_v) < 20:
        return full
    box, pred, far = _blurred_near(mine01, added, edge_spread(frac, mine01, ring_u, True),
                                   edge_spread(frac, mine01, ring_v, False), away_px)
    own = cv2.bitwise_and(core, cv2.bitwise_and(cv2.compare(frac, 0.02, cv2.CMP_GT),
                                                 cv2.compare(frac, 0.5, cv2.CMP_LT)))
    v = float(np.quantile(frac[own > 0], 0.15)) if cv2.countNonZero(own) >= 80 else 0.0
    out = np.zeros_like(full)
    out[crop] = _bands_in_excess(added, box, frac[box] - pred, far, noise / contrast,
                                 (z, half * v))
    return out


def _bands_in_excess(added: np.ndarray, box, excess: np.ndarray, far: np.ndarray,
                     noise: float, limits: tuple[float, float]) -> np.ndarray:
    """The test of :func:`bands_past_blur` on the bands ``added`` in ``box`` (``excess``:
    measured − predicted fraction there, ``far``: where the pixels lie ``away_px`` or more
    outside the outline, ``noise`` the pixel noise as a fraction; ``limits`` (z, least mean
    excess)): the kept bands (the shape of ``added``)."""
    z, least = limits
    n, lab = components(added[box])
    at = added[box] > 0
    label = lab[at]
    away = far[at]
    count = np.bincount(label[away], minlength=n).astype(float)
    mean = np.bincount(label[away], excess[at][away], minlength=n) / np.maximum(count, 1.0)
    stderr = noise / np.sqrt(np.maximum(count / 4.0, 1.0))
    keep = (mean > z * stderr) & (mean > least) & (count >= 2)
    keep[0] = False
    out = np.zeros_like(added)
    out[box][at] = np.where(keep[label], 255, 0).astype(np.uint8)
    return out


def components(mask: np.ndarray) -> tuple[int, np.ndarray]:
    """``cv2.connectedComponents(mask, connectivity=8)``, labelled in 16 bits where fewer
    than 65535 pixels are set (so fewer components; ≈ 30 % quicker on a lump's box, the
    same components)."""
    import cv2
    small = cv2.countNonZero(mask) < 65535
    return cv2.connectedComponents(mask, connectivity=8,
                                   ltype=cv2.CV_16U if small else cv2.CV_32S)


def _bands_box(mine: np.ndarray, added: np.ndarray):
    """Slices of the box of :func:`bands_past_blur`'s figures: that of ``mine`` and ``added``
    (uint8) grown by the reach of :func:`_blurred_near` (its box then lies as it would in
    the whole array) and of :func:`lump_level_inside`'s average (7 px)."""
    import cv2
    xm, ym, wm, hm = cv2.boundingRect(mine)
    xa, ya, wa, ha = cv2.boundingRect(added)
    if wm == 0 or wa == 0:
        return np.s_[:, :]
    reach = max(_gauss_1d(EDGE_SIGMAS_PX[-1]).size // 2 + 2, 7)
    H, W = mine.shape
    return np.s_[max(0, min(ym, ya) - reach):min(H, max(ym + hm, ya + ha) + reach),
                 max(0, min(xm, xa) - reach):min(W, max(xm + wm, xa + wa) + reach)]


def drop_noise_past_cut(edge: np.ndarray, region: np.ndarray, belt: np.ndarray,
                        lump: np.ndarray, scale: int, noise_px: float, neighbours: int
                        ) -> np.ndarray:
    """``edge`` (uint8, pixels past the half-height cut) with :func:`drop_specks` applied on
    the cells (near the coarse ``region``) where the cut lies within ``noise_px`` grey levels
    of the belt's grey (``belt``, ``lump``: greys on the grid; the cut is half way between):
    there belt noise crosses the cut as isolated pixels, which the outline's closing would
    bridge to it. Elsewhere unchanged. Done in the box of those cells only (in place)."""
    import cv2
    noisy = cv2.compare(cv2.absdiff(lump, belt), 2.0 * noise_px, cv2.CMP_LT)
    noisy = cv2.bitwise_and(noisy, cv2.dilate(region, np.ones((3, 3), np.uint8)))
    if not cv2.countNonZero(noisy):
        return edge
    sc, shape = scale, edge.shape
    bx, by, bw, bh = cv2.boundingRect(noisy)
    y0, x0 = max(0, by * sc - 1), max(0, bx * sc - 1)       # one pixel more for the 3 × 3
    y1, x1 = min(shape[0], (by + bh) * sc + 1), min(shape[1], (bx + bw) * sc + 1)
    here = _up(noisy[by:by + bh, bx:bx + bw], sc, (bh * sc, bw * sc))
    here = cv2.copyMakeBorder(here, by * sc - y0, 1, bx * sc - x0, 1, cv2.BORDER_CONSTANT,
                              value=0)[:y1 - y0, :x1 - x0]
    sub = edge[y0:y1, x0:x1]
    kept = cv2.bitwise_and(drop_specks(sub, neighbours), here)
    edge[y0:y1, x0:x1] = cv2.bitwise_or(cv2.bitwise_and(sub, cv2.bitwise_not(here)), kept)
    return edge


def drop_specks(mask: np.ndarray, neighbours: int) -> np.ndarray:
    """``mask`` (uint8 ∈ {0, 255}) without the pixels that have fewer than ``neighbours`` set
    pixels in their 3 × 3 (themselves included). The half-height cut of a blurred outline is
    spatially coherent — a pixel on a straight edge has 5–6 such pixels, one on a line a
    pixel wide 3 — while belt noise past a cut that lies within a few noise σ of the belt's
    grey (a dark lump on a dark belt, in a dark corner of the light) comes as isolated pixels
    or pairs; the closing of the outline would otherwise bridge them to it and grow a rim of
    belt along the edge."""
    import cv2
    # the 3 × 3 mean of 0/255 is 255·k/9 rounded: k pixels set ⇔ mean > 255·(k − 1)/9 + 0.5
    mean = cv2.boxFilter(mask, -1, (3, 3), normalize=True, borderType=cv2.BORDER_CONSTANT)
    level = int(np.floor(255.0 * (neighbours - 1) / 9.0 + 0.5))
    return cv2.bitwise_and(mask, cv2.compare(mean, level, cv2.CMP_GT))


def _vein_box(mask: np.ndarray, scale: int, radius_px: float):
    """The window of the ROI in which :func:`vein_patches` of ``mask`` (uint8, one lump of
    a group) gives all it gives over the whole ROI: the lump's box grown by twice the closing
    radius and two cells (the closing reaches one radius beyond the lump, its erosion one more;
    each patch's box one cell), on whole cells. Returns ((y0, y1, x0, x1) px, cells slices)
    or None (no pixels, or an ROI not made of whole cells: then the whole ROI is used)."""
    return _cells_box(mask, scale, radius_px)


def _cells_box(mask: np.ndarray, scale: int, radius_px: float):
    """``mask``'s box grown by twice ``radius_px`` (in cells, at least 1) and two cells, on
    whole cells: ((y0, y1, x0, x1) px, cells slices), or None (see :func:`_vein_box`)."""
    import cv2
    h, w = mask.shape
    if h % scale or w % scale:
        return None
    x, y, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return None
    reach = 2 * max(1, int(round(radius_px / scale))) + 2
    r0, r1 = max(0, y // scale - reach), min(h // scale, (y + bh - 1) // scale + reach + 1)
    c0, c1 = max(0, x // scale - reach), min(w // scale, (x + bw - 1) // scale + reach + 1)
    return (r0 * scale, r1 * scale, c0 * scale, c1 * scale), np.s_[r0:r1, c0:c1]


def _band_box(mask: np.ndarray, scale: int, band_px: float):
    """The box in which a lump of a pair (``mask``) gets its outline bands: that of
    :func:`_vein_box` with ``band_px`` (the bands reach that far; the box adds the margin of
    the closing's radius twice and two cells). Its own function: the bands are defined on
    this box (the contrast they are measured against is its cells'), the veins are not."""
    return _cells_box(mask, scale, band_px)


def _resize_u8(cells: np.ndarray, scale: int, shape: tuple[int, int]) -> np.ndarray:
    """Cells (float) → uint8 pixels, bilinear between cell centres, cropped to ``shape``."""
    import cv2
    c = np.clip(np.rint(cells), 0, 255).astype(np.uint8)
    h, w = c.shape
    return cv2.resize(c, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)[:shape[0],
                                                                                 :shape[1]]


def _resize_u8_pair(cells: np.ndarray, scale: int, shape: tuple[int, int],
                    more: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`_resize_u8` of ``cells`` and of ``more`` (or None), in one resize of the two
    as channels of one image where there are two (the same figures, ≈ 30 % quicker)."""
    import cv2
    if more is None:
        return _resize_u8(cells, scale, shape), None
    both = cv2.merge([np.clip(np.rint(c), 0, 255).astype(np.uint8) for c in (cells, more)])
    h, w = cells.shape
    big = cv2.resize(both, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)
    one, two = cv2.split(big[:shape[0], :shape[1]])
    return one, two


def vein_patches(roi: np.ndarray, refined: np.ndarray, grown: np.ndarray, belt: np.ndarray,
                 lump: np.ndarray, scale: int, noise: float, radius_px: float, z: float,
                 min_share: float = 0.04, enclosed: float = 0.75,
                 texture: float | None = None) -> np.ndarray:
    """Veins that reach a lump's outline (uint8 mask): patches a closing of the outline with
    a disc of ``radius_px`` takes in (a notch whose mouth is narrower than the disc: a lump's
    outline is smooth at that scale; the closing is done on the ``scale`` grid), the cut left
    out, at least a few pixels thick, and whose mean grey is not the belt's: off it (either
    way: a vein on a shaded part of a lump can be lighter than the belt) by more than ``z``
    standard errors of the belt's pixel ``noise`` and by ``min_share`` of the contrast
    (``belt``, ``lump``: greys on the grid). Belt in a concave bay of the outline, or in the
    wedge between two touching lumps, has the belt's grey and stays out; a vein near the
    belt's grey is told from it by averaging over its many pixels. A patch whose rim lies on
    the lump for more than ``enclosed`` of its length (a deep notch with a narrow mouth) is
    lump whatever its grey; so is one whose grey varies more than ``texture`` × the belt's
    noise variance away from the blurred edge (:func:`_textured`; None: :data:`VEIN_TEXTURE`,
    0: off)."""
    import cv2
    texture = VEIN_TEXTURE if texture is None else texture
    hc, wc = belt.shape
    cells = mostly_set(refined, (hc, wc))
    r = max(1, int(round(radius_px / scale)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
    closed = cv2.morphologyEx(cells, cv2.MORPH_CLOSE, disc, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    out = np.zeros_like(refined)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cv2.subtract(closed, cells),
                                                        connectivity=8)
    patches = [c for c in range(1, n) if stats[c, cv2.CC_STAT_AREA] >= 2]
    if not patches:             # single cells the closing adds: the outline's pixel steps
        return out
    for c in patches:           # each patch of cells the closing adds, in its own box
        bx, by, bw, bh = stats[c, :4]
        X0, Y0 = max(0, (bx - 1) * scale), max(0, (by - 1) * scale)
        X1 = min(roi.shape[1], (bx + bw + 1) * scale)
        Y1 = min(roi.shape[0], (by + bh + 1) * scale)
        box = np.s_[Y0:Y1, X0:X1]
        up = _up(closed[Y0 // scale:by + bh + 1, X0 // scale:bx + bw + 1], scale, (Y1 - Y0, X1 - X0))
        outside = cv2.compare(refined[box], 0, cv2.CMP_EQ)
        cand = cv2.bitwise_and(cv2.bitwise_and(up, outside), grown[box])
        # not the pixel steps of the outline, nor the blurred edge's thin rim: only patches
        cand = cv2.morphologyEx(cand, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        if cv2.countNonZero(cand):
            found = _vein_test(roi[box], refined[box], cand, (X0, Y0), belt, lump, scale,
                               noise, z, min_share, enclosed, texture)
            out[box] = cv2.bitwise_or(out[box], found)
    return out


def mostly_set(mask: np.ndarray, cells: tuple[int, int]) -> np.ndarray:
    """``cv2.compare(cv2.resize(mask, cells[::-1], interpolation=INTER_AREA), 127, CMP_GT)``
    for a mask ∈ {0, 255}: 255 on the (h, w) ``cells`` at least half of whose pixels are
    set. For cells of 4 × 4 pixels as two area halvings (OpenCV's fast path, ≈ 3× quicker):
    a cell with k of its 16 pixels set sums to 255 k / 4 ± 1 after the first, so the second
    gives more than 127 exactly when k ≥ 8, as one area reduction does."""
    import cv2
    hc, wc = cells
    if mask.shape == (4 * hc, 4 * wc):
        half = cv2.resize(mask, (2 * wc, 2 * hc), interpolation=cv2.INTER_AREA)
        return cv2.compare(cv2.resize(half, (wc, hc), interpolation=cv2.INTER_AREA), 127,
                           cv2.CMP_GT)
    return cv2.compare(cv2.resize(mask, (wc, hc), interpolation=cv2.INTER_AREA), 127,
                       cv2.CMP_GT)


def _vein_test(roi, refined, cand, origin, belt, lump, scale, noise, z, min_share, enclosed,
               texture=0.0):
    """The tests of :func:`vein_patches` on its candidate patches ``cand`` (uint8) in a box
    of the ROI at ``origin``; the accepted patches as uint8."""
    import cv2
    hc, wc = belt.shape
    n, lab, stats, centres = cv2.connectedComponentsWithStats(cand, connectivity=8)
    if n <= 1:
        return np.zeros_like(refined)
    centres = centres + origin
    flat = lab.ravel()
    count = np.maximum(stats[:, cv2.CC_STAT_AREA].astype(float), 1.0)
    mean = np.bincount(flat, roi.ravel().astype(float), minlength=n) / count
    i = np.clip((centres[:, 1] // scale).astype(int), 0, hc - 1)
    j = np.clip((centres[:, 0] // scale).astype(int), 0, wc - 1)
    off = np.abs(mean - belt[i, j])
    # neighbouring pixels share the blur: ≈ 4 pixels per independent sample
    stderr = noise / np.sqrt(np.maximum(count / 4.0, 1.0))
    vein = (off > z * stderr) & (off > min_share * np.abs(lump[i, j] - belt[i, j]))
    if texture:     # or whose grain is the lump's (a belt-grey vein of a textured lump)
        vein |= _textured(roi, refined, lab, n, noise, texture)
    # a patch the lump surrounds (a vein's deep narrow mouth) is lump whatever its grey
    rim_lab = cv2.dilate(lab.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    rim = (rim_lab > 0) & (lab == 0)
    on_lump = np.bincount(rim_lab[rim], (refined[rim] > 0).astype(float), minlength=n)
    rim_n = np.bincount(rim_lab[rim], minlength=n)
    vein |= on_lump > enclosed * np.maximum(rim_n, 1)
    vein[0] = False
    return (vein[lab] * 255).astype(np.uint8)


def _textured(roi: np.ndarray, refined: np.ndarray, lab: np.ndarray, n: int, noise: float,
              ratio: float, min_px: int = 16) -> np.ndarray:
    """Per patch of ``lab`` (int32 labels 1…n−1 in a box of the ROI): True where the grey's
    variance over its pixels more than 2 px from the lump (``refined``; the blurred edge's
    tail left out) exceeds ``ratio`` × the belt's pixel ``noise`` ², over at least ``min_px``
    pixels. A belt-grey vein keeps its lump's grain (gangue) and glints (coal); the belt
    beside a lump has its noise only. Sums over the patches' pixels only: cheap."""
    import cv2
    far = (cv2.dilate(refined, np.ones((5, 5), np.uint8)) == 0) & (lab > 0)
    lf = lab[far]
    x = roi[far].astype(np.float64)
    count = np.bincount(lf, minlength=n).astype(float)
    m1 = np.bincount(lf, x, minlength=n) / np.maximum(count, 1.0)
    m2 = np.bincount(lf, x * x, minlength=n) / np.maximum(count, 1.0)
    return (m2 - m1 ** 2 > ratio * noise ** 2) & (count >= min_px)


def with_outline_veins(refined: np.ndarray, roi: np.ndarray, core: np.ndarray,
                       edge: np.ndarray, grown: np.ndarray, belt: np.ndarray, lump: np.ndarray,
                       coarse: Coarse, s: DetectorSettings) -> np.ndarray:
    """``refined`` (uint8 ∈ {0, 255}, one lump in its ROI ``roi``) with its
    :func:`outline_veins` (up to ``s.vein_band_px`` outside it) added, if its interior
    ``core`` holds veins (:func:`has_veins`; ``edge``: the pixels past the half-height cut);
    the same array otherwise. ``belt``, ``lump``: greys on the grid of ``coarse``. Works at
    half resolution (a quarter of the pixels) on the ROI cropped to whole pixel pairs (it
    starts on a cell, so half-resolution pixels tile the cells)."""
    import cv2
    scale, noise, reach_px = coarse.scale, coarse.pixel_noise, s.vein_band_px
    H, W = refined.shape
    h, w = H // 2, W // 2
    if scale % 2 or h < 8 or w < 8:
        return refined
    crop = np.s_[:2 * h, :2 * w]
    core2 = _half(core[crop], 255)
    if not has_veins(cv2.subtract(core2, _half(edge[crop], 1))):
        return refined
    halves = HalfRes(_half(refined[crop], 128), core2, _half(grown[crop], 128),
                     _half(refined[crop], 1),
                     cv2.resize(roi[crop], (w, h), interpolation=cv2.INTER_AREA))
    keep = outline_veins(halves, belt, lump, scale, noise, max(1, reach_px // 2))
    if keep is None:
        return refined
    x, y, bw, bh = cv2.boundingRect(keep)           # only where bands were kept
    box = np.s_[2 * y:2 * (y + bh), 2 * x:2 * (x + bw)]
    add = cv2.bitwise_and(_up(keep[y:y + bh, x:x + bw], 2, (2 * bh, 2 * bw)), grown[box])
    refined[box] = cv2.bitwise_or(refined[box], add)      # in place: the caller's own array
    return refined


def _half(mask: np.ndarray, least: int) -> np.ndarray:
    """A uint8 mask ∈ {0, 255} (even shape) at half resolution: 255 where the mean of its 4
    pixels is at least ``least`` (255: all set, 128: most, 1: any)."""
    import cv2
    h, w = mask.shape
    small = cv2.resize(mask, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return cv2.compare(small, least, cv2.CMP_GE)


def has_veins(belt_side: np.ndarray, share: float = 1e-4) -> bool:
    """Whether a lump's interior holds patches ≥ 3 × 3 (half-resolution pixels, ``belt_side``:
    interior pixels on the belt's side of the half-height cut) covering more than ``share``
    of the ROI: veins (and large glints; a plain lump's glints and grain are smaller).
    Cheap, so that plain lumps skip :func:`outline_veins`."""
    import cv2
    least = share * belt_side.size
    if cv2.countNonZero(belt_side) <= least:
        return False
    return cv2.countNonZero(cv2.erode(belt_side, np.ones((3, 3), np.uint8))) > least


@dataclass
class HalfRes:
    """One lump's ROI at half resolution: uint8 masks ∈ {0, 255} of the lump (``refined``,
    most of 4 pixels), its interior (``core``, all 4), the coarse region grown by a cell
    (``grown``), the pixels with any of the lump's (``near``: all 4 within 1 px of it);
    ``grey`` the image (uint8, area mean)."""

    refined: np.ndarray
    core: np.ndarray
    grown: np.ndarray
    near: np.ndarray
    grey: np.ndarray


def outline_veins(halves: HalfRes, belt: np.ndarray, lump: np.ndarray, scale: int,
                  noise: float, reach: int = 3, half: float = 0.5, z: float = 3.0
                  ) -> np.ndarray | None:
    """Belt-grey veins of a veined lump that run along its outline as bands a few pixels
    wide (too thin for :func:`vein_patches`' closing on the grid: a 1 px band along 100 px
    of a 30,000 px² lump's outline moves its centroid by ≈ 0.3 px), on half-resolution
    ``halves``. Measured against the lump's own veins: ``v`` is a low quantile (15 %) of the
    fraction from belt to lump grey (``belt``, ``lump`` on the ``scale`` grid) of its
    interior pixels that lie between the belt and half height. In the ring up to ``reach``
    pixels outside the lump (within ``grown``), a pixel is vein where the mean fraction of
    the ring's pixels around it (3 × 3) that lie 2 px or more from the outline (the blurred
    edge left out) exceeds ``half`` × v; a connected band is kept if its mean is more than
    ``z`` standard errors of the belt's pixel ``noise`` off the belt and above 0.3 v.
    Returns the kept bands (uint8, half resolution) or None."""
    import cv2
    frac, contrast = _fraction_half(halves.grey, belt, lump, scale)
    own = cv2.bitwise_and(halves.core, cv2.inRange(frac, 0.02, 0.5))
    if cv2.countNonZero(own) < 80:
        return None
    values = frac[::2, ::2][own[::2, ::2] > 0]         # a quarter of them is enough
    v = float(np.partition(values, values.size * 15 // 100)[values.size * 15 // 100])
    if v < 0.05:
        return None
    ring = cv2.dilate(halves.refined, np.ones((2 * reach + 1,) * 2, np.uint8))
    ring = cv2.bitwise_and(cv2.subtract(ring, halves.refined), halves.grown)
    use = cv2.subtract(ring, halves.near)
    k = (3, 3)
    den = cv2.boxFilter(use, cv2.CV_32F, k, normalize=False)           # 255 × the count
    num = cv2.boxFilter(cv2.multiply(frac, use, dtype=cv2.CV_32F), -1, k, normalize=False)
    found = cv2.compare(cv2.scaleAdd(den, -half * v, num), 0, cv2.CMP_GT)
    found = cv2.bitwise_and(found, cv2.bitwise_and(ring, cv2.compare(den, 2 * 255, cv2.CMP_GE)))
    n, lab = components(found)
    if n <= 1:
        return None
    xy = cv2.findNonZero(found).reshape(-1, 2)     # sparse: the found pixels only
    at = xy[:, 1] * found.shape[1] + xy[:, 0]
    label = lab.ravel()[at]
    outer = use.ravel()[at] > 0                    # their means over the ring's outer part
    count = np.bincount(label[outer], minlength=n).astype(float)
    mean = np.bincount(label[outer], frac.ravel()[at][outer], minlength=n) / np.maximum(count,
                                                                                         1.0)
    # a half-resolution pixel averages 4 pixels: ≈ one independent sample of the blur
    stderr = noise / contrast / np.sqrt(np.maximum(count, 1.0))
    keep = (mean > z * stderr) & (mean > 0.3 * v) & (count >= 2)
    keep[0] = False
    if not keep.any():
        return None
    out = np.zeros_like(found)
    out.ravel()[at[keep[label]]] = 255
    return out


def _fraction_half(grey: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                   at: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, float]:
    """The fraction (grey − belt) / (lump − belt) of the way from the belt's grey to the
    lump's of a half-resolution ROI ``grey`` (float32), and the typical |lump − belt|
    (mean over the grid's cells where it is at least 1); ``belt``, ``lump`` on the grid
    of ``scale`` px cells, the ROI starting on one (``grey`` is the part of it from pixel
    ``at`` (row, column) on)."""
    import cv2
    h, w = grey.shape
    window = (at[0], at[0] + h, at[1], at[1] + w)
    b = _upsample_window(belt, scale // 2, (h, w), window)
    contrast = cv2.subtract(_upsample_window(lump, scale // 2, (h, w), window), b)
    # (grey − belt) · contrast / max(contrast², 1): the fraction, damped where they agree
    square = cv2.max(cv2.multiply(contrast, contrast), 1.0)
    frac = cv2.divide(cv2.multiply(cv2.subtract(grey, b, dtype=cv2.CV_32F), contrast), square)
    typical = cv2.absdiff(lump, belt)
    lump_cells = cv2.compare(typical, 1.0, cv2.CMP_GE)
    return frac, max(cv2.mean(typical, mask=lump_cells)[0], 1.0)


def neck_notches(refined: np.ndarray, parts: np.ndarray, near_px: float
                 ) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """The two deepest notches (x, y) of the joint outline of two touching lumps (``parts``
    uint8 ∈ {0, 1, 2}, split to a cell) that lie within ``near_px`` of their dividing line
    (within 4 × ``near_px`` if fewer than two are that near): where two outlines meet, the
    joint outline turns inwards on both sides of the contact.
    None if two such notches are not found."""
    import cv2
    contours, _ = cv2.findContours(refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = max(contours, key=len)
    hull = cv2.convexHull(outline, returnPoints=False)
    try:
        defects = cv2.convexityDefects(outline, hull)
    except cv2.error:
        return None
    if defects is None or len(defects) < 2:
        return None
    on_divide = _divide(parts)
    if on_divide is None:
        return None
    du, dv = on_divide
    defects = defects.reshape(-1, 4)
    far = outline.reshape(-1, 2)[defects[:, 2]].astype(np.int64)
    d2 = ((far[:, :1] - du) ** 2 + (far[:, 1:] - dv) ** 2).min(axis=1)   # to the divide
    take = d2 <= near_px ** 2
    if take.sum() < 2:          # a long curved contact: the coarse split may lie far off it
        take |= d2 <= (4 * near_px) ** 2
    if take.sum() < 2:
        return None
    depth, x, y = defects[take, 3], far[take, 0], far[take, 1]
    first, second = np.lexsort((-y, -x, -depth))[:2]      # deepest first (then x, y: largest)
    return (int(x[first]), int(y[first])), (int(x[second]), int(y[second]))


def _divide(parts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Pixels (u, v) int64 of lump 1 next to lump 2 (8-neighbours) in ``parts`` (uint8 ∈
    {0, 1, 2}), taken only where both can be: in lump 1's box and lump 2's grown by a pixel.
    None if there are none."""
    import cv2
    one, two = cv2.compare(parts, 1, cv2.CMP_EQ), cv2.compare(parts, 2, cv2.CMP_EQ)
    x1, y1, w1, h1 = cv2.boundingRect(one)
    x2, y2, w2, h2 = cv2.boundingRect(two)
    x0, x3 = max(x1, x2 - 1), min(x1 + w1, x2 + w2 + 1)
    y0, y3 = max(y1, y2 - 1), min(y1 + h1, y2 + h2 + 1)
    if w1 == 0 or w2 == 0 or x0 >= x3 or y0 >= y3:
        return None
    h, w = parts.shape     # lump 2 one pixel beyond the window, so that its dilation is whole
    a0, a1, b0, b1 = max(0, y0 - 1), min(h, y3 + 1), max(0, x0 - 1), min(w, x3 + 1)
    grown = cv2.dilate(two[a0:a1, b0:b1], np.ones((3, 3), np.uint8))
    divide = cv2.bitwise_and(one[y0:y3, x0:x3], grown[y0 - a0:y3 - a0, x0 - b0:x3 - b0])
    on = cv2.findNonZero(divide)
    if on is None:
        return None
    du, dv = on.reshape(-1, 2).T.astype(np.int64)
    return du + x0, dv + y0


def contact_path(roi: np.ndarray, a, b, belt_grey: float | None = None, half_px: float = 12.0,
                 step: float = 0.5, level_px: float = 6.0, bend: float = 0.3):
    """Where the boundary between two touching lumps runs, as offsets (px) from the segment
    a → b (the two neck notches), one per px along it: the smooth path between the notches
    along which the grey is furthest from both lumps' greys — the belt showing through a gap
    (a valley between two lumps on the same side of the belt) or the middle of the step from
    one lump's grey to the other's — by dynamic programming (slope ≤ 1, each ``step`` of
    sideways shift costs ``bend`` (in units of a strong boundary sample), so texture next to
    the boundary does not pull the path off it; a weak pull towards the straight line where
    the image says nothing: two lumps of one grey in full contact).
    The lumps' greys are the medians of the samples ≥ ``level_px`` either side of the line;
    samples (median-filtered) beyond both them and ``belt_grey`` are no boundary (glints).
    Returns (offsets, (grey on the right, grey on the left))."""
    import cv2
    (xa, ya), (xb, yb) = a, b
    d = np.array([xb - xa, yb - ya], float)
    length = float(np.hypot(*d))
    if length < 2:
        return np.zeros(max(1, int(length) + 1)), None
    d /= length
    nrm = np.array([-d[1], d[0]])
    t = np.arange(0.0, length + 1e-9, 1.0)
    n = np.arange(-half_px, half_px + 1e-9, step)
    map_x = (xa + t[:, None] * d[0] + n[None, :] * nrm[0]).astype(np.float32)
    map_y = (ya + t[:, None] * d[1] + n[None, :] * nrm[1]).astype(np.float32)
    strip = cv2.remap(roi, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grey = median_5x5(strip).astype(np.float32)   # glints and grain out, a gap stays
    lo, hi = grey[:, n <= -level_px], grey[:, n >= level_px]
    level_lo, level_hi = _median_of_whole_numbers(lo), _median_of_whole_numbers(hi)
    score = np.minimum(np.abs(grey - level_lo), np.abs(grey - level_hi))
    ends = sorted((level_lo, level_hi, belt_grey)) if belt_grey is not None else None
    if ends is not None:        # a boundary pixel mixes belt and lumps: not beyond them
        score[(grey < ends[0]) | (grey > ends[2])] = 0.0
    scale = max(_percentile_linear(score, 95), 1.0)
    cost = -score / scale + 0.05 * (n[None, :] / half_px) ** 2
    k = max(1, int(round(1.0 / step)))          # slope ≤ 1 px per px
    m = n.size
    start = np.abs(n) <= 2.0                    # the path starts and ends at the notches
    shifts = np.arange(-k, k + 1)
    pen = (bend * np.abs(shifts))[:, None]
    acc = np.full((t.size, m + 2 * k), np.inf)     # best cost up to each sample, padded
    acc[0, k:k + m] = np.where(start, cost[0], np.inf)
    # moved[i, s] = row i of acc shifted by shifts[s]: a view, so the loop is 3 ufunc calls
    moved = np.lib.stride_tricks.sliding_window_view(acc, m, axis=1)
    cand = np.empty((2 * k + 1, m))
    for i in range(1, t.size):
        np.add(moved[i - 1], pen, out=cand)
        row = acc[i, k:k + m]
        np.minimum.reduce(cand, axis=0, out=row)
        row += cost[i]
    last = acc[-1, k:k + m]
    last[~start] = np.inf
    j = int(np.argmin(last))
    # the best predecessor of every sample, from the same sums the loop took the minimum of
    back = np.arange(m) + shifts[(moved[:-1] + pen).argmin(axis=1)]
    path = np.empty(t.size)
    for i in range(t.size - 1, 0, -1):
        path[i] = n[j]
        j = back[i - 1, j]
    path[0] = n[j]
    return path, (level_lo, level_hi)


def median_5x5(image: np.ndarray, least_width: int = 80) -> np.ndarray:
    """``cv2.medianBlur(image, 5)`` of a uint8 image, with the longer side along the rows
    and at least ``least_width`` columns (the border replicated): OpenCV's 5 × 5 median of
    uint8 takes ≈ 20× longer per pixel on images less than about 70 px wide. The same
    figures: the window is square and the filter replicates the border itself."""
    import cv2
    if image.shape[0] > image.shape[1]:
        return median_5x5(np.ascontiguousarray(image.T), least_width).T
    w = image.shape[1]
    if w >= least_width:
        return cv2.medianBlur(image, 5)
    wide = cv2.copyMakeBorder(image, 0, 0, 0, least_width - w, cv2.BORDER_REPLICATE)
    return cv2.medianBlur(wide, 5)[:, :w]


def _percentile_linear(values: np.ndarray, q: float) -> float:
    """``float(np.percentile(values, q))`` (linear interpolation, float32 ``values``), the
    same arithmetic from one partial sort without np.percentile's general machinery."""
    flat = values.ravel()
    at = (flat.size - 1) * (q / 100)
    if at >= flat.size - 1:
        return float(flat.max())
    lo = int(np.floor(at))
    part = np.partition(flat, (lo, lo + 1))
    a, b, t = part[lo], part[lo + 1], float(at - lo)
    return float(b - (b - a) * (1 - t)) if t >= 0.5 else float(a + (b - a) * t)


def _median_of_whole_numbers(values: np.ndarray) -> float:
    """``float(np.median(values))`` for whole-numbered values (greys as floats): the middle
    one, or the two middle ones' mean (exact for whole numbers), from one partial sort and
    without np.median's general machinery (a third of the contact path's time)."""
    flat = values.ravel()
    k = flat.size // 2
    if flat.size % 2:
        return float(np.partition(flat, k)[k])
    part = np.partition(flat, (k - 1, k))
    return (float(part[k - 1]) + float(part[k])) / 2.0


def cut_at_neck(refined: np.ndarray, parts: np.ndarray, near_px: float, roi=None,
                belt=None, scale: int = 4, band: float = 2.0) -> np.ndarray:
    """Two touching lumps (``parts`` uint8 ∈ {0, 1, 2}, split to a cell) re-split between
    the two neck notches (:func:`neck_notches`): along the boundary :func:`contact_path`
    finds in ``roi`` (the image), or along the straight line between the notches without
    one. Pixels within ``band`` × ``near_px`` of the segment between the notches go to the
    lump on their side of it; each side is the lump most of its pixels already belong to.
    There, the wedges of belt either side of the contact (:func:`wedges`; pixels nearer the
    belt's grey than half way to either lump's; ``belt`` (float32) on the grid of ``scale``
    px cells), which the closing and the coarse interior take in, are left out. Unchanged if
    two notches are not found."""
    notches = neck_notches(refined, parts, near_px)
    if notches is None:
        return parts
    (xa, ya), (xb, yb) = notches
    h, w = parts.shape
    reach = band * near_px
    x0, x1 = max(0, min(xa, xb) - int(reach)), min(w, max(xa, xb) + int(reach) + 1)
    y0, y1 = max(0, min(ya, yb) - int(reach)), min(h, max(ya, yb) + int(reach) + 1)
    b = None if belt is None else _upsample_window(belt, scale, (h, w), (y0, y1, x0, x1))
    path, levels = np.zeros(2), None
    if roi is not None:
        mid = b[(ya + yb) // 2 - y0, (xa + xb) // 2 - x0] if b is not None else None
        path, levels = contact_path(roi, (xa, ya), (xb, yb), mid)
    du = np.arange(x0 - xa, x1 - xa)[None, :]      # u − xa along a row, v − ya down a column
    dv = np.arange(y0 - ya, y1 - ya)[:, None]
    dx, dy = float(xb - xa), float(yb - ya)
    length = max(float(np.hypot(dx, dy)), 1.0)
    along = (du * dx + dv * dy) / length
    t = np.clip(along / length, 0.0, 1.0)
    near = (du - t * dx) ** 2 + (dv - t * dy) ** 2 <= reach ** 2
    window = parts[y0:y1, x0:x1]
    near &= window > 0
    offset = (dx * dv - dy * du) / length          # + to the left of a → b
    boundary = np.interp(along, np.arange(path.size, dtype=float), path)
    side = offset > boundary
    out = parts.copy()
    for s_ in (True, False):
        sel = near & (side == s_)
        if sel.any():
            votes = np.bincount(window[sel], minlength=3)[1:]
            out[y0:y1, x0:x1][sel] = 1 + int(np.argmax(votes))
    if b is not None and levels is not None:        # the belt wedges next to the boundary
        half = 0.5 * np.minimum(np.abs(levels[0] - b), np.abs(levels[1] - b))
        belt_like = near & (np.abs(roi[y0:y1, x0:x1].astype(np.float32) - b) < half)
        out[y0:y1, x0:x1][wedges(belt_like, out[y0:y1, x0:x1], refined[y0:y1, x0:x1])] = 0
        ts = np.arange(path.size, dtype=float)
        line = np.stack([xa + ts * dx / length - path * dy / length,
                         ya + ts * dy / length + path * dx / length], axis=1)
        out[y0:y1, x0:x1] = pieces_by_cut(out[y0:y1, x0:x1], line - [x0, y0])
    return out


def pieces_by_cut(parts: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Two touching lumps (``parts`` uint8 ∈ {0, 1, 2}) relabelled as the two pieces their
    boundary ``line`` ((M, 2) px, between the neck notches) cuts their joint outline into,
    once the belt wedges are out: beyond the notches a straight split goes astray (along the
    wedge a lump's edge may lie on the other's side of the line), connectivity does not. Each
    piece becomes the lump most of its pixels belong to; the line's own pixels keep their
    labels. Unchanged unless the cut leaves exactly two large pieces."""
    import cv2
    cut = np.zeros(parts.shape, np.uint8)
    cv2.polylines(cut, [np.rint(line).astype(np.int32).reshape(-1, 1, 2)], False, 1, 1)
    body = ((parts > 0) & (cut == 0)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(body, connectivity=4)
    if n < 3:
        return parts
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
    if stats[order[1], cv2.CC_STAT_AREA] < 0.1 * stats[order[0], cv2.CC_STAT_AREA]:
        return parts
    votes = np.bincount((lab * 3 + parts).ravel(), minlength=3 * n).reshape(n, 3)  # per piece
    new = [1 + int(np.argmax(votes[comp, 1:])) for comp in order[:2]]
    if new[0] == new[1]:
        return parts
    out = parts.copy()
    for comp, label in zip(order[:2], new, strict=True):
        out[lab == comp] = label
    return out


def wedges(belt_like: np.ndarray, parts: np.ndarray, refined: np.ndarray) -> np.ndarray:
    """Of the belt-grey pixels ``belt_like`` (bool) inside two touching lumps' joint outline
    (``refined`` uint8, ``parts`` ∈ {0, 1, 2}), the patches that border both lumps and the
    belt outside (bool): a notch between two lumps is belt; a notch in one lump, which borders
    that lump only, is a vein."""
    import cv2
    n, lab = cv2.connectedComponents(belt_like.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(belt_like.shape, bool)
    k = np.ones((3, 3), np.uint8)
    ok = np.ones(n, bool)
    ok[0] = False
    for region in ((parts == 1) & ~belt_like, (parts == 2) & ~belt_like, refined == 0):
        grown = cv2.dilate(region.astype(np.uint8), k) > 0
        ok &= np.bincount(lab[grown], minlength=n) > 0
    return ok[lab]


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` (uint8) with every hole inside its outer outlines filled."""
    import cv2
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros_like(mask)
    cv2.drawContours(out, contours, -1, 255, thickness=-1)
    return out


def region_features(roi: np.ndarray, interior: np.ndarray, belt: float, light: float
                    ) -> np.ndarray:
    """:data:`FEATURE_NAMES` of the pixels of ``roi`` (h, w) uint8 where ``interior`` (h, w)
    uint8 is non-zero; ``belt`` = the belt's grey there, ``light`` = factor that takes the
    light out (median belt grey / ``belt``). float64 (6,)."""
    import cv2
    h = roi.shape[0]
    n = max(cv2.countNonZero(interior), 1)
    mean, std = cv2.meanStdDev(roi, mask=interior)
    mean, std = float(mean[0, 0]), float(std[0, 0])
    # vertical neighbour differences on every other row pair (half the pairs, half the cost)
    diff = cv2.absdiff(roi[1::2][: h // 2], roi[0::2][: h // 2])
    fine = float(cv2.mean(diff, mask=interior[0::2][: h // 2])[0])
    spread = 3.0 * max(std, 1.0)
    bright = cv2.countNonZero(cv2.bitwise_and(cv2.compare(roi, mean + spread, cv2.CMP_GT),
                                              interior)) / n
    dark = cv2.countNonZero(cv2.bitwise_and(cv2.compare(roi, mean - spread, cv2.CMP_LT),
                                            interior)) / n
    contrast = max(abs(belt - mean) / max(belt, 1.0), 1e-3)
    return np.array([mean * light, np.log(contrast), std * light, fine * light, bright, dark])


def measure_parts(group: Group, coarse: Coarse, s: DetectorSettings, image_shape,
                  belt_median: float) -> list[Lump]:
    """Centroid, area, border flag, outline and features of each lump of a refined group."""
    import cv2
    H, W = image_shape
    X0, Y0 = group.origin
    m = s.border_margin_px
    out = []
    for p in range(1, group.n_parts + 1):
        part = group.refined if group.parts is None else cv2.compare(group.parts, p, cv2.CMP_EQ)
        contours = _outer_contours(part, group.parts is not None)
        if not contours:
            continue
        x, y, w, h = cv2.boundingRect(np.concatenate(contours))   # = the part's pixels' box
        # the rest in that box, from an even row of the ROI on (and one row below it), so
        # that the row pairs of the features' fine texture stay those of the whole ROI
        top = y - y % 2
        box = np.s_[top:min(part.shape[0], y + h + 1), x:x + w]
        part = part[box]
        m00, m10, m01 = first_moments(part)   # of 0/255: 255 × the binary moments
        area = m00 / 255.0
        if area < s.min_area_px:
            continue
        u, v = m10 / m00 + X0 + x, m01 / m00 + Y0 + top
        outline = max(contours, key=len).reshape(-1, 2) + [X0, Y0]
        x, y = x + X0, y + Y0
        border = x <= m or y <= m or x + w - 1 >= W - 1 - m or y + h - 1 >= H - 1 - m
        interior = cv2.bitwise_and(group.core[box], part)
        if cv2.countNonZero(interior) < 16:
            interior = part
        i = min(coarse.belt.shape[0] - 1, int(v // s.scale))
        j = min(coarse.belt.shape[1] - 1, int(u // s.scale))
        belt = float(coarse.belt[i, j])
        feats = region_features(group.roi[box], interior, belt, belt_median / max(belt, 1.0))
        out.append(Lump(u, v, float(area), float(np.sqrt(area / np.pi)), bool(border),
                        (int(x), int(y), int(w), int(h)), feats, outline.astype(np.int32)))
    return out


def first_moments(image: np.ndarray) -> tuple[float, float, float]:
    """``cv2.moments(image)``'s m00, m10, m01 of a uint8 image, from its column and row sums
    (whole numbers, so the same figures; ≈ 3× quicker than all the moments)."""
    import cv2
    cols = cv2.reduce(image, 0, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel().astype(np.int64)
    rows = cv2.reduce(image, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel().astype(np.int64)
    return (float(cols.sum()), float(cols @ np.arange(cols.size)),
            float(rows @ np.arange(rows.size)))


def _outer_contours(mask: np.ndarray, in_box: bool) -> tuple:
    """``cv2.findContours(mask, RETR_EXTERNAL, CHAIN_APPROX_NONE)``'s contours; with
    ``in_box``, traced in the mask's box grown by a pixel (one lump of a pair fills only part
    of the pair's ROI; the trace does not depend on where the box lies)."""
    import cv2
    if not in_box:
        return cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0:
        return ()
    x0, y0 = max(0, x - 1), max(0, y - 1)
    box = mask[y0:min(mask.shape[0], y + h + 1), x0:min(mask.shape[1], x + w + 1)]
    return cv2.findContours(box, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(x0, y0))[0]


def detect_lumps(image: np.ndarray, settings: DetectorSettings | None = None,
                 classifier=None, background: BeltBackground | None = None,
                 learn: bool = True) -> list[Lump]:
    """Detect lumps in a greyscale frame (H, W) uint8; classify them if ``classifier`` is given.

    ``background``: the belt model (:class:`perception.background.BeltBackground`, e.g.
    ``BeltBackground.learn(belt_frames)``); with ``learn`` it is updated from this frame's belt
    cells afterwards. Without one, the belt is estimated from the frame itself.
    ``classifier`` is anything with ``classify(features (N, F)) -> (labels list[str],
    scores (N,))`` (see :mod:`perception.classify`). Lumps come sorted by ``v`` then ``u``.
    """
    import cv2
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a greyscale uint8 image, got {image.dtype} {image.shape}")
    retain_freed_memory()       # else a third of the frame's time refaults freed pages
    s = settings or DetectorSettings()
    coarse, model = segment_coarse(image, s, background)
    contours, _ = cv2.findContours(coarse.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    min_cells = s.min_area_px / s.scale ** 2
    belt_median = float(np.median(coarse.belt[::4, ::4]))
    lumps: list[Lump] = []
    for c in contours:
        if cv2.contourArea(c) < 0.5 * min_cells:
            continue
        group = refine_group(image, coarse, c, s)
        if group is not None:
            lumps.extend(measure_parts(group, coarse, s, image.shape, belt_median))
    if background is not None and learn and s.belt_level is None:
        model.update(coarse.small, coarse.mask)
    lumps.sort(key=lambda d: (d.v, d.u))
    if classifier is not None and lumps:
        labels, scores = classifier.classify(np.stack([d.features for d in lumps]))
        for lump, label, score in zip(lumps, labels, scores, strict=False):
            lump.cls, lump.score = str(label), float(score)
    return lumps


def region_measure(image: np.ndarray, region: np.ndarray, origin: tuple[int, int],
                   background: BeltBackground, s: DetectorSettings | None = None
                   ) -> tuple[float, float, float, np.ndarray] | None:
    """Centroid, area and :data:`FEATURE_NAMES` of a region given as a mask (labelled training
    data, or any region offered to a classifier): ``region`` (h, w) uint8 is non-zero on the
    region, its top-left pixel at ``origin`` (x0, y0) of ``image``; ``background`` the belt
    model of the image. The same features as :func:`detect_lumps` gives (interior
    ``feature_inset_px`` inside the outline; the whole region if that leaves < 16 pixels).
    Returns (u, v, area_px, features) or None for an empty region."""
    import cv2
    s = s or DetectorSettings()
    x0, y0 = origin
    h, w = region.shape
    roi = image[y0:y0 + h, x0:x0 + w]
    mom = cv2.moments(region, binaryImage=True)
    if mom["m00"] <= 0:
        return None
    u, v = mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0
    k = 2 * s.feature_inset_px + 1
    interior = cv2.erode(region, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    if cv2.countNonZero(interior) < 16:
        interior = region
    i = min(background.mean.shape[0] - 1, int(v // background.scale))
    j = min(background.mean.shape[1] - 1, int(u // background.scale))
    belt = float(background.mean[i, j])
    belt_median = float(np.median(background.mean[::4, ::4]))
    feats = region_features(roi, interior, belt, belt_median / max(belt, 1.0))
    return u, v, float(mom["m00"]), feats
