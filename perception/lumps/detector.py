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
   lump's, or which the lump surrounds; in a single lump whose interior holds veins, every
   such notch, and the wider pockets inside a robust smooth fit of its outline
   (:func:`fill_outline_notches`)), and so are a veined lump's belt-grey bands along
   its outline (:func:`outline_veins`: measured against the lump's own veins). A touching
   pair is re-split (:func:`cut_at_neck`) along the grey boundary
   between the two neck notches (:func:`contact_path`), the belt wedges either side of the
   contact left out (:func:`wedges`), each lump the piece the boundary cuts off
   (:func:`pieces_by_cut`), its holes (its own belt-grey veins) filled
   (:func:`fill_part_holes`). Area is the result's pixel count, equivalent radius
   sqrt(area/π); the centroid its pixel moments with the blurred edge's pixels up to
   ``membership_band_px`` outside it added at their membership, the fraction of the way from
   the local belt grey to the lump's (:func:`weigh_edges`, once for the frame's lumps);
   ``border`` if it comes within ``border_margin_px`` of the image edge (its centroid is then
   that of the visible part only).
5. Features for classification from the part's interior (away from the blurred edge) with the
   light taken out (grey divided by the belt model and times its median), see
   :data:`FEATURE_NAMES`.
"""
from __future__ import annotations

import logging

import numpy as np

from perception.background import BeltBackground, whole_cells
from perception.heap import retain_freed_memory
from perception.lumps.coarse import off_band_across_view, segment_coarse
from perception.lumps.measure import measure_parts
from perception.lumps.membership import weigh_edges
from perception.lumps.records import DetectorSettings, Group, Lump
from perception.lumps.refine import refine_group


log = logging.getLogger(__name__)
SMALL_REGION = 1 / 16    # of the least area: coarse regions this big but under it are counted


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
    image = whole_cells(image, s.scale)    # sides not multiples of the cell: the rest left out
    coarse, model = segment_coarse(image, s, background)
    contours, _ = cv2.findContours(coarse.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    min_cells = s.min_area_px / s.scale ** 2
    belt_median = float(np.median(coarse.belt[::4, ::4]))
    lumps: list[Lump] = []
    edges: list[tuple[Lump, Group]] = []       # each lump and the region it was cut from
    thin_cells = 0.5 * np.sqrt(s.min_area_px / np.pi) / s.scale   # half the least lump's radius
    below = 0                                  # regions of material under the least area
    for c in contours:
        area = cv2.contourArea(c)
        below += SMALL_REGION * min_cells <= area < min_cells
        if area < 0.5 * min_cells:
            continue
        on_band = off_band_across_view(c, coarse.mask.shape, thin_cells)
        if on_band is not None:
            x, y, w, h = (s.scale * b for b in cv2.boundingRect(c))
            log.warning("a band across the whole view (x %d–%d, y %d–%d px) is not the learned "
                        "belt's: the belt's edge moved, a streak or a seam? Left out (%d lumps "
                        "on it kept)", x, x + w, y, y + h, len(on_band))
        for part in [c] if on_band is None else on_band:
            found = refine_and_measure(image, coarse, part, s, belt_median)
            lumps.extend(lump for lump, _ in found)
            edges.extend(found)
    if below >= 2 and 2 * below > len(lumps):
        log.warning("%d regions of material smaller than the least area (%.0f px²) were not "
                    "reported, more than half the %d lumps that were: lumps smaller in this image "
                    "than the least area expects (another sensor or lens)? See --min-area",
                    below, s.min_area_px, len(lumps))
    if s.membership_band_px and edges:
        weigh_edges(image, edges, s)
    if background is not None and learn and s.belt_level is None:
        model.update(coarse.small if coarse.light is None else coarse.small / coarse.light,
                     coarse.mask)         # the model stays in its own light
    lumps.sort(key=lambda d: (d.v, d.u))
    if classifier is not None and lumps:
        labels, scores = classifier.classify(np.stack([d.features for d in lumps]))
        for lump, label, score in zip(lumps, labels, scores, strict=False):
            lump.cls, lump.score = str(label), float(score)
    return lumps


def refine_and_measure(image, coarse, contour, s: DetectorSettings, belt_median: float
                       ) -> list[tuple[Lump, Group]]:
    """The lumps of one coarse region, each with the region it was cut from."""
    group = refine_group(image, coarse, contour, s)
    if group is None:
        return []
    return [(lump, group) for lump in measure_parts(group, coarse, s, image.shape, belt_median)]
