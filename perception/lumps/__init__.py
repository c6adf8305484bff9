"""Lump detection on belt images: segmentation, splitting, sub-pixel centroid, size, features.

The front door: :func:`detect_lumps` (the pipeline is described in :mod:`.detector`),
:class:`DetectorSettings`, :class:`Lump`, :func:`region_measure` and :data:`FEATURE_NAMES`.
The modules, each with one job (a module imports only those below it in this list):

* :mod:`.detector` — :func:`detect_lumps`: one frame through the pipeline, lumps classified.
* :mod:`.measure` — centroid, area, border flag, outline and features of each refined lump;
  :func:`region_measure` of a region given as a mask.
* :mod:`.membership` — the frame's lumps' centroids with their blurred edges outside the
  cut added, each pixel at its membership.
* :mod:`.refine` — one coarse region re-cut at full resolution at half height between the
  local belt grey and each lump's own grey.
* :mod:`.pairs` — two touching lumps re-split at their neck (notches, contact path, cut,
  belt wedges, pieces); a lump fallen apart in pieces joined again.
* :mod:`.bands` — outline bands of touching lumps kept only past the edge's own blur.
* :mod:`.veins` — veins that reach a lump's outline, and a veined lump's belt-grey bands
  along it.
* :mod:`.smooth_outline` — a veined lump's wide vein pockets filled up to a robust smooth
  fit of its outline.
* :mod:`.coarse` — the coarse cut on the segmentation grid, the belt's pixel noise, the local
  belt, touching lumps split at the ridge of the distance map.
* :mod:`.masks` — mask and grid helpers: closing within the image, specks, holes, components,
  boxes, cells ↔ pixels resizes.
* :mod:`.medians` — exact quick medians and percentiles (the same figures as NumPy's and
  OpenCV's).
* :mod:`.records` — the settings, a detected lump, the frame on the grid, a refined region.
"""
from perception.lumps.detector import detect_lumps
from perception.lumps.measure import region_measure
from perception.lumps.records import FEATURE_NAMES, DetectorSettings, Lump

__all__ = ["FEATURE_NAMES", "DetectorSettings", "Lump", "detect_lumps", "region_measure"]
