"""Sieving (paper §4.1): drop lumps cut by the image edge.

Two rules, both vectorised over a frame's detections (pixel columns ``u, v, radius_px``, (N,)):

* :func:`sieve_paper` — the paper's rule: keep a detection whose centroid lies in
  ``[r, L − r]`` along the belt direction, with ``r`` the *largest* lump radius the line is sized
  for (paper: lumps 60–200 mm, so r = 100 mm) and ``L`` the field along the belt. The extracted
  text prints the interval as "P[r, r + N]"; Figure 11's description ("r is the maximum radius
  … L is the field distance") gives ``[r, L − r]``, used here.
* :func:`sieve_bbox` — ours (the default): drop a detection whose bounding box touches the image
  border (within ``margin_px``) at the ends of the field along the belt. ``radius_px`` is the
  blob's *extent* radius (the largest distance from the centroid to a blob pixel, see the STREAM
  format), so ``centroid ± radius_px`` contains the blob and a blob touching the border always
  fails. A blob touching the image's *side* edges (across the belt) is kept and flagged
  (:func:`side_cut`): it stays cut for its whole pass, so dropping it would lose the lump (in the
  docs/spec.md §7 cell the image covers 553 mm of a 500 mm belt at the belt surface but less at the top
  of a tall lump near the belt edge); its centroid is biased inwards and is the best there is.

Why the bounding-box rule is the default: (1) it tests the lump's own extent, so a small lump is
kept over a longer stretch of the field (more sightings to fuse, fewer misses at a given frame
rate) while a lump larger than the design maximum — which the paper's rule lets through cut —
is still dropped; (2) it flags lumps cut by the side edges, which the paper's one-axis rule passes
silently; (3) a cut blob's centroid is
pulled inwards, so a centroid rule with a too small ``r`` accepts cut blobs with biased positions.
The paper's rule needs no per-blob size and keeps every lump for the same window ``L − 2r``,
which is what its frame-rate formula (Eq. 17) assumes.
"""
from __future__ import annotations

import numpy as np


def sieve_bbox(u, v, radius_px, image_size, margin_px: float = 1.0, belt_axis: int = 0,
               sides: bool = False) -> np.ndarray:
    """Keep-mask (N,) bool: the blob's box ``centroid ± radius_px`` stays ``margin_px`` inside
    the image (width, height) px at both ends along the belt (image axis ``belt_axis``, 0 = u);
    with ``sides`` also across the belt."""
    w, h = image_size
    along, across = (u, v) if belt_axis == 0 else (v, u)
    length, width = (w, h) if belt_axis == 0 else (h, w)
    # comparisons with NaN are False and do not warn: NaN rows are dropped
    keep = (along - radius_px >= margin_px) & (along + radius_px <= length - 1 - margin_px)
    if sides:
        keep &= (across - radius_px >= margin_px) & (across + radius_px <= width - 1 - margin_px)
    return keep


def side_cut(u, v, radius_px, image_size, margin_px: float = 1.0, belt_axis: int = 0) -> np.ndarray:
    """Mask (N,) of blobs whose box touches the image's side edges (across the belt)."""
    w, h = image_size
    across, width = (v, h) if belt_axis == 0 else (u, w)
    return (across - radius_px < margin_px) | (across + radius_px > width - 1 - margin_px)


def sieve_paper(u, v, r_max_px: float, image_size, belt_axis: int = 0) -> np.ndarray:
    """Keep-mask (N,) bool of the paper's rule: centroid in ``[r, L − r]`` along the image axis
    the belt moves along (``belt_axis`` 0 = u, 1 = v); ``r_max_px`` = largest lump radius in px.
    The centroid must also be inside the image across the belt."""
    w, h = image_size
    along, across = (u, v) if belt_axis == 0 else (v, u)
    length, width = (w, h) if belt_axis == 0 else (h, w)
    return ((along >= r_max_px) & (along <= length - 1 - r_max_px)
            & (across >= 0) & (across <= width - 1))


def r_max_px_for(r_max_mm: float, transform, height_mm: float = 0.0) -> float:
    """Largest lump radius in px at the image centre on the plane at ``height_mm`` (for
    :func:`sieve_paper`)."""
    w, h = transform.image_size
    _, depth = transform.pixels_to_belt(np.array([0.5 * (w - 1)]), np.array([0.5 * (h - 1)]),
                                        height_mm)
    return float(r_max_mm * transform.f_mean_px / depth[0])
