"""Specular glints on the belt beside a light lump (:func:`belt_glints`).

A wet or polished belt throws small specular glints: spots near the sensor's white, a few pixels
across, some smeared into streaks. On a dark belt a light lump (gangue) is lighter than the belt
too, so a glint beside it passes the half-height cut as the lump's, and the steps that mend a
lump's outline (the closing, the vein notches, the pocket fill) then bridge the belt between the
glint and the lump. A lump's own surface is diffuse: it lies near the lump's grey, its grain and
shading a fraction of its contrast. A glint lies far beyond it — further from the lump's grey
than the lump is from the belt's, and more than half the way from the lump's grey to white.
Such pixels (and their blurred rim) outside the lump's interior are no evidence of the lump:
they are left out of its cut and of the region the outline's mending may take in (the vein
notches, the pocket fill and the outline bands took the glint's rim, or the belt next to it,
otherwise). A glint's centre lies on the belt, so at most a part of it covers the lump; that
part is lost, a smaller error than the glint and the belt it bridged.
"""
from __future__ import annotations

import numpy as np

from perception.lumps.masks import _up

WHITE = 255.0


def glint_level(belt: np.ndarray, lump: np.ndarray) -> np.ndarray:
    """Per cell (float32), the grey above which a pixel beside a light lump is a glint, not the
    lump: the lump's grey plus the larger of its contrast against the belt and half its distance
    to white; above white (never) where the lump is not lighter than the belt (a glint is then
    of the belt's polarity, not the lump's: the half-height cut does not take it)."""
    lighter = lump > belt
    level = lump + np.maximum(lump - belt, 0.5 * (WHITE - lump))
    return np.where(lighter, level, WHITE + 1.0).astype(np.float32)


def belt_glints(roi: np.ndarray, belt: np.ndarray, lump: np.ndarray, core: np.ndarray,
                scale: int, rim_px: int) -> np.ndarray | None:
    """The glints of a region (uint8 0/255 mask of ``roi``'s shape) beside its light lumps:
    pixels above :func:`glint_level` (``belt``, ``lump``: greys per cell) outside ``core`` (the
    lumps' interior: a lump's own bright spots there are its surface), grown by ``rim_px`` (the
    blurred rim of the spot, between its white and the belt's grey), ``core`` left out. None
    when there are none (the common case: one pass over the ROI for its maximum) or
    ``rim_px`` < 0 (off)."""
    import cv2
    if rim_px < 0:
        return None
    level = glint_level(belt, lump)
    least = float(level.min())
    if least >= WHITE or float(roi.max()) <= least:
        return None
    cut = _up(np.clip(np.floor(level), 0, WHITE).astype(np.uint8), scale, roi.shape)
    spots = cv2.bitwise_and(cv2.compare(roi, cut, cv2.CMP_GT), cv2.bitwise_not(core))
    if not cv2.countNonZero(spots):
        return None
    if rim_px:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rim_px + 1,) * 2)
        spots = cv2.bitwise_and(cv2.dilate(spots, k), cv2.bitwise_not(core))
    return spots


def left_out(mask: np.ndarray, glints: np.ndarray | None) -> np.ndarray:
    """``mask`` (uint8) less the ``glints`` of :func:`belt_glints` (None: ``mask`` itself)."""
    import cv2
    return mask if glints is None else cv2.bitwise_and(mask, cv2.bitwise_not(glints))
