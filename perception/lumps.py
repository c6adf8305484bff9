"""Lump detection on belt images: segmentation, sub-pixel centroid, size, border flag, features.

Pipeline for one greyscale frame (H, W) uint8:

1. Belt level = median grey of a 1/8-size copy (the belt covers most of the frame).
2. Foreground = pixels differing from the belt level by more than ``contrast`` grey levels
   (one lookup table, so dark and bright material both segment; no smoothing: measured on
   rendered frames, a box filter before a fixed-level cut made centroids worse).
3. Outer contours (``findContours``, RETR_EXTERNAL, so glints inside a lump do not matter);
   regions smaller than ``min_area_px`` are dropped.
4. Local belt and lump levels on a coarse grid (:func:`level_maps`); per region
   (:func:`measure_region`) the edge is re-cut at half height between them; area and centroid
   are the pixel moments of the result; equivalent radius sqrt(area/π); ``border`` if the
   first region comes within ``border_margin_px`` of the image edge (then its centroid is
   that of the visible part only).
5. Features for classification from the region's interior (a band of ``feature_inset_px`` next
   to the outline is left out because it mixes belt and lump), see :data:`FEATURE_NAMES`.

Assumes lumps do not touch each other (touching lumps come out as one region).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FEATURE_NAMES = (
    "contrast",      # belt level − mean grey of the lump (grey levels; > 0 = darker than belt)
    "grey_std",      # std of grey inside the lump (grey levels)
    "fine_texture",  # mean |I(v+1, u) − I(v, u)| inside the lump: vertical neighbours, i.e.
                     # across the direction of motion blur (grey levels)
    "bright_fraction",  # fraction of interior pixels brighter than mean + 3·grey_std (glints)
)


@dataclass
class DetectorSettings:
    """Settings of :func:`detect_lumps`. Pixel sizes refer to the full-resolution image."""

    contrast: float = 20.0           # grey levels from the belt level to count as material
    min_area_px: float = 8000.0      # ≈ 27 mm equivalent diameter at 0.27 mm/px
    border_margin_px: int = 2
    feature_inset_px: int = 6        # band inside the first outline: no features from it;
                                     # deeper pixels always count as lump
    level_cell_px: int = 8           # grid of the local belt/lump level maps
    belt_level: float | None = None  # None: estimate per frame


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


def median_grey(image: np.ndarray) -> float:
    """Median grey level (float) of a uint8 image, from its histogram."""
    import cv2
    hist = cv2.calcHist([image], [0], None, [256], [0, 256]).ravel()
    cdf = np.cumsum(hist)
    return float(np.searchsorted(cdf, cdf[-1] / 2.0))


def segment(image: np.ndarray, belt_level: float, contrast: float) -> np.ndarray:
    """Foreground mask (H, W) uint8 ∈ {0, 255}: |grey − belt_level| > contrast."""
    import cv2
    levels = np.arange(256, dtype=float)
    lut = np.where(np.abs(levels - belt_level) > contrast, 255, 0).astype(np.uint8)
    return cv2.LUT(image, lut)


@dataclass
class LevelMaps:
    """Local grey levels on a coarse grid: ``belt`` and ``lump`` (h, w) float32, one cell =
    ``cell_px`` × ``cell_px`` image pixels; ``cut`` (H, W) uint8 = their mean at full size."""

    belt: np.ndarray
    lump: np.ndarray
    cut: np.ndarray
    cell_px: int

    def at(self, u: float, v: float) -> tuple[float, float]:
        """(belt, lump) levels at image point (u, v)."""
        h, w = self.belt.shape
        i = min(h - 1, max(0, int(v // self.cell_px)))
        j = min(w - 1, max(0, int(u // self.cell_px)))
        return float(self.belt[i, j]), float(self.lump[i, j])


def level_maps(image: np.ndarray, mask: np.ndarray, grey_small: np.ndarray, cell_px: int,
               sigma_cells: float = 2.0, erode_px: int = 4) -> LevelMaps:
    """Local belt and lump grey levels, and the half-height cut level at every pixel.

    Normalised convolution on a 1/``cell_px`` grid: the mean grey of the belt pixels
    (``mask`` == 0) and of the lump interiors (``mask`` eroded by ``erode_px``, away from the
    blurred edge), each smoothed with a Gaussian of ``sigma_cells`` cells and divided by the
    smoothed pixel fraction. Where no lump is near, the lump level is the belt level.
    ``grey_small`` is ``image`` area-averaged to the grid ((H // cell_px, W // cell_px) uint8).
    """
    import cv2
    h, w = image.shape
    small = (grey_small.shape[1], grey_small.shape[0])
    k = 2 * erode_px + 1
    interior = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))

    def area(a):
        return cv2.resize(a, small, interpolation=cv2.INTER_AREA).astype(np.float32)

    grey_all = grey_small.astype(np.float32)
    grey_masked = area(cv2.bitwise_and(image, mask))
    frac_mask = area(mask) / 255.0
    grey_interior = area(cv2.bitwise_and(image, interior))
    frac_interior = area(interior) / 255.0

    def normalised(num, den):
        num = cv2.GaussianBlur(num, (0, 0), sigma_cells)
        den = cv2.GaussianBlur(den, (0, 0), sigma_cells)
        return num / np.maximum(den, 1e-3), den

    belt, belt_w = normalised(grey_all - grey_masked, 1.0 - frac_mask)
    lump, lump_w = normalised(grey_interior, frac_interior)
    fallback = float(np.median(belt[belt_w > 0.5])) if (belt_w > 0.5).any() else 128.0
    belt = np.where(belt_w > 1e-2, belt, fallback).astype(np.float32)
    lump = np.where(lump_w > 1e-2, lump, belt).astype(np.float32)
    cut_small = np.clip(np.rint(0.5 * (belt + lump)), 0, 255).astype(np.uint8)
    cut = cv2.resize(cut_small, (w, h), interpolation=cv2.INTER_LINEAR)
    return LevelMaps(belt, lump, cut, cell_px)


def measure_region(image: np.ndarray, contour: np.ndarray, levels: LevelMaps, belt_level: float,
                   inset_px: int) -> tuple[float, float, float, np.ndarray] | None:
    """Sub-pixel centroid, area and features of one region found at the coarse cut.

    The first region (``contour`` (M, 2), cut at a fixed offset from the belt level) lies a
    little outside the lump's true outline. A level cut of a blurred edge lies on the true
    outline only at half height: a cut nearer the belt dilates the region by an amount that
    depends on blur and contrast, and dilating an irregular outline moves its centroid
    (≈ 0.1 × the dilation, measured); a single level for a lump that is lighter on one side
    shrinks it on that side. So the edge is re-cut at ``levels.cut`` (local belt + local lump
    level) / 2, inside the first region grown by 1 px; the part more than ``inset_px`` inside
    the first outline is kept whole (glints inside coal are not belt). Centroid and area are
    the pixel moments of the result (unbiased for any edge orientation, unlike the moments of
    a contour polygon through boundary pixel centres). Features (:data:`FEATURE_NAMES`) come
    from that inner part, away from the blurred edge.

    Returns (u, v, area_px, features (4,)) or None if nothing is left.
    """
    import cv2
    H, W = image.shape
    x, y, w, h = cv2.boundingRect(contour.reshape(-1, 1, 2))
    x0, y0 = max(0, x - 1), max(0, y - 1)
    x1, y1 = min(W, x + w + 1), min(H, y + h + 1)
    roi, cut = image[y0:y1, x0:x1], levels.cut[y0:y1, x0:x1]
    local = [(contour - [x0, y0]).reshape(-1, 1, 2).astype(np.int32)]
    first = np.zeros(roi.shape, np.uint8)
    cv2.drawContours(first, local, 0, 255, thickness=-1)
    core = first.copy()
    cv2.drawContours(core, local, 0, 0, thickness=2 * inset_px + 1)
    grown = first
    cv2.drawContours(grown, local, 0, 255, thickness=3)
    darker = bool(np.mean(image[contour[:, 1], contour[:, 0]] < belt_level) > 0.5)
    edge = cv2.compare(roi, cut, cv2.CMP_LT if darker else cv2.CMP_GT)
    refined = cv2.bitwise_or(cv2.bitwise_and(edge, grown), core)
    mom = cv2.moments(refined, binaryImage=True)
    if mom["m00"] <= 0:
        return None
    u, v = mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0
    if cv2.countNonZero(core) < 16:
        core = refined
    features = region_features(roi, core, levels.at(u, v)[0])
    return u, v, float(mom["m00"]), features


def region_features(roi: np.ndarray, interior: np.ndarray, belt_level: float) -> np.ndarray:
    """:data:`FEATURE_NAMES` of the pixels of ``roi`` (h, w) uint8 where ``interior`` (h, w)
    uint8 is non-zero, relative to ``belt_level``; float64 (4,)."""
    import cv2
    h = roi.shape[0]
    n = max(cv2.countNonZero(interior), 1)
    mean, std = cv2.meanStdDev(roi, mask=interior)
    mean, std = float(mean[0, 0]), float(std[0, 0])
    # vertical neighbour differences on every other row pair (half the pairs, half the cost)
    diff = cv2.absdiff(roi[1::2][: h // 2], roi[0::2][: h // 2])
    fine = float(cv2.mean(diff, mask=interior[0::2][: h // 2])[0])
    bright = cv2.compare(roi, mean + 3.0 * max(std, 1.0), cv2.CMP_GT)
    bright_fraction = cv2.countNonZero(cv2.bitwise_and(bright, interior)) / n
    return np.array([belt_level - mean, std, fine, bright_fraction])


def detect_lumps(image: np.ndarray, settings: DetectorSettings | None = None,
                 classifier=None) -> list[Lump]:
    """Detect lumps in a greyscale frame (H, W) uint8; classify them if ``classifier`` is given.

    ``classifier`` is anything with ``classify(features (N, F)) -> (labels list[str],
    scores (N,))`` (see :mod:`perception.classify`). Lumps come sorted by ``v`` then ``u``.
    """
    import cv2
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a greyscale uint8 image, got {image.dtype} {image.shape}")
    s = settings or DetectorSettings()
    H, W = image.shape
    cell = s.level_cell_px
    grey_small = cv2.resize(image, (max(1, W // cell), max(1, H // cell)),
                            interpolation=cv2.INTER_AREA)
    belt = median_grey(grey_small) if s.belt_level is None else float(s.belt_level)
    mask = segment(image, belt, s.contrast)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contours = [c for c in contours if len(c) >= 8 and cv2.contourArea(c) >= s.min_area_px]
    lumps: list[Lump] = []
    if not contours:
        return lumps
    levels = level_maps(image, mask, grey_small, cell)
    m = s.border_margin_px
    for c in contours:
        pts = c.reshape(-1, 2)
        measured = measure_region(image, pts, levels, belt, s.feature_inset_px)
        if measured is None or measured[2] < s.min_area_px:
            continue
        u, v, area, feats = measured
        x, y, w, h = cv2.boundingRect(c)
        border = x <= m or y <= m or x + w - 1 >= W - 1 - m or y + h - 1 >= H - 1 - m
        lumps.append(Lump(u, v, area, float(np.sqrt(area / np.pi)), bool(border), (x, y, w, h),
                          feats, pts))
    lumps.sort(key=lambda l: (l.v, l.u))
    if classifier is not None and lumps:
        labels, scores = classifier.classify(np.stack([l.features for l in lumps]))
        for lump, label, score in zip(lumps, labels, scores, strict=False):
            lump.cls, lump.score = str(label), float(score)
    return lumps
