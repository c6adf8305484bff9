"""The detector's records: its settings, a detected lump, the frame on the segmentation grid
(:class:`Coarse`) and a region at full resolution (:class:`Group`), and the feature names.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np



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
    veined_notches: bool = True      # ... or any grey, in a single lump whose interior has veins
    notch_fit_order: int = 16        # veined single lumps: pockets inside a Fourier fit of this
                                     # order to the outline's radius (:mod:`.smooth_outline`; 0: off)
    notch_fit_px: tuple[float, float] = (1.5, 3.0)   # ... bins this far inside / outside the fit
                                     # left out of it; inside by the first: a pocket's bins
    notch_depth_px: float = 3.0      # ... a pocket reaching this far inside the fit somewhere
    notch_least_px: int = 20         # ... and of at least this many pixels is the lump's
    notch_fit_wave_px: float = 30.0  # ... lower on small lumps: it bridges pockets this wide
                                     # (half its wavelength, π r / order; ≥ 8; 0: fixed order)
    pair_pockets: bool = True        # ... and in the veined lumps of a touching pair, but not
                                     # the pieces that border the other lump (the wedges)
    vein_band_px: int = 7            # veined lumps: belt-grey bands up to this far outside the
                                     # outline that are off the belt's grey (0: off)
    bands_past_blur: bool = True     # ... a single lump's kept only past its own edge blur
                                     # (:func:`.bands.half_bands_past_blur`; a pair's always)
    glint_rim_px: int = 3            # belt glints beside a light lump (and this rim) left out of
                                     # its cut and its outline's mending (:mod:`.glints`; -1: off)
    feature_inset_px: int = 8        # band inside the outline without features (≥ scale)
    membership_band_px: float = 2.0  # centroid: pixels up to this far outside the cut add
                                     # their membership (:mod:`.membership`; 0: off)
    membership_ring_px: tuple[float, float] = (2.0, 4.0)   # its levels: rings this far out
                                     # and in
    membership_step_px: int = 3      # one profile across the outline every this many pixels
    membership_min_contrast: float = 4.0   # grey levels; below it a pixel weighs as cut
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
    ``pixel_noise`` the belt's grey noise per full-resolution pixel; ``light`` the frame's
    light relative to the learned model per cell row ((h, 1), :func:`perception.background
    .light_gain`), None when it is the model's (``belt`` is then the model's grey)."""

    small: np.ndarray
    belt: np.ndarray
    mask: np.ndarray
    strong: np.ndarray
    scale: int
    pixel_noise: float = 2.0
    light: np.ndarray | None = None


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
