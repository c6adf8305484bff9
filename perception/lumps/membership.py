"""What a lump's area and first moments gain from the blurred edge just outside its cut
(:func:`membership_moments`): the centroid weighted by each edge pixel's membership.

A blurred edge's pixels are partly lump and partly belt. The half-height cut counts each
pixel wholly in or out; where the blur, the curvature or the local greys change along the
outline, the cut lies off the true outline by a varying fraction of a pixel, and the
centroid moves with it. Here the cut's pixels weigh 1 and the pixels up to ``band_px``
outside it weigh their membership f = (I − belt) / (lump − belt), clipped to 0…1, the belt's
and the lump's grey taken locally: the means of rings just outside and just inside the
outline, over a stretch of it. (Weighing the cut's own edge pixels by their membership as
well was worse: the lump's grain and glints there, clipped at 1, pull it in unevenly.)

Computed along the outline, not over the lump's box (a large lump's box is half a million
pixels): one grey profile across the outline every ``step`` outline pixels, at pixel steps
along its outward normal, sampled bilinearly (``cv2.remap``), the cut's mask sampled the
same way. A profile's membership minus its cut, summed over the band, is how far the weighted
edge lies outside the cut there (px); that strip along the outline is the gain.
"""
from __future__ import annotations

import numpy as np


def membership_moments(roi: np.ndarray, part: np.ndarray, labels: np.ndarray | None,
                       label: int, outline: np.ndarray, band_px: float,
                       ring_px: tuple[float, float], along_px: float, min_contrast: float,
                       step: int) -> tuple[float, float, float]:
    """(ΔA, ΔMx, ΔMy): what a lump's area and first moments (px², px³; in the ROI's pixels)
    gain when the pixels up to ``band_px`` outside its cut weigh by their membership.

    ``roi`` (uint8) the image, ``part`` (uint8 0/255) the lump's cut, ``outline`` (M, 2) int
    one of its outer outlines (``cv2.findContours``, every pixel). Each profile's belt grey:
    the mean of its samples ``ring_px`` (from, to) outside the outline, the lump's the same
    inside, both averaged along the outline over ± ``along_px``; where they differ by less
    than ``min_contrast`` grey levels the cut stands. ``labels`` (uint8 or None): the lumps
    of a touching group (this one ``label``): a profile that meets another lump outside the
    outline leaves the cut (the contact is no edge against the belt), and other lumps' pixels
    are no lump grey. Profiles that leave the ROI leave the cut too."""
    import cv2
    n = len(outline)
    if n < 4 * step:
        return 0.0, 0.0, 0.0
    # every step-th outline pixel, the mean of ± step of them (one more either side: closed)
    c = np.cumsum(outline.reshape(-1, 2).take(np.arange(-2 * step - 1, n + 2 * step),
                                              axis=0, mode="wrap"), axis=0)
    k = 2 * step + 1
    ring = ((c[k:] - c[:-k])[::step] / float(k)).astype(np.float32)
    centre, chord = ring[1:-1], ring[2:] - ring[:-2]
    length = np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-6)
    # outward normal: OpenCV's outer outlines have a negative oriented area (y down)
    sign = 1.0 if cv2.contourArea(outline, oriented=True) <= 0 else -1.0
    nx, ny = -sign * chord[:, 1] / length, sign * chord[:, 0] / length
    ex, ey = centre[:, 0] + 0.5 * nx, centre[:, 1] + 0.5 * ny   # the cut's edge: half a
    lo, hi = ring_px                                          # pixel out of the centres
    # samples at pixel steps across the outline: rows inner ring, then band and outer ring
    offsets = np.concatenate([np.arange(-hi, -lo, 1.0), np.arange(0.0, hi, 1.0)]) + 0.5
    inner, outer = offsets < 0, offsets > lo
    band = np.flatnonzero((offsets > 0) & (offsets < band_px))
    off = offsets.astype(np.float32)[:, None]
    map_x, map_y = ex + off * nx, ey + off * ny      # (samples, profiles): quicker remaps
    h, w = roi.shape
    usable = None                     # all profiles (none leaves the ROI)
    if map_x.min() < 0 or map_y.min() < 0 or map_x.max() > w - 1 or map_y.max() > h - 1:
        usable = ((map_x.min(0) >= 0) & (map_x.max(0) <= w - 1) & (map_y.min(0) >= 0)
                  & (map_y.max(0) <= h - 1))
    grey = cv2.remap(roi, map_x, map_y, cv2.INTER_LINEAR).astype(np.float32)
    valid = None
    if labels is not None:
        near = cv2.remap(labels, map_x, map_y, cv2.INTER_NEAREST)
        other = (near > 0) & (near != label)
        meets = other[offsets > 0].any(axis=0)
        usable = ~meets if usable is None else usable & ~meets
        valid = ~other
    if usable is not None:
        valid = usable if valid is None else valid & usable
    if valid is None:
        sums = np.stack([grey[inner].sum(0), np.full(grey.shape[1], inner.sum(), np.float32),
                         grey[outer].sum(0), np.full(grey.shape[1], outer.sum(), np.float32)])
    else:
        valid = np.broadcast_to(valid, grey.shape).astype(np.float32)
        masked = grey * valid
        sums = np.stack([masked[inner].sum(0), valid[inner].sum(0), masked[outer].sum(0),
                         valid[outer].sum(0)])
    levels = _mean_along(sums, along_px / step)
    if levels is None:
        return 0.0, 0.0, 0.0
    lump, belt = levels
    contrast = lump - belt
    strong = np.abs(contrast) >= min_contrast
    if usable is not None:
        strong &= usable
    cut = cv2.remap(part, map_x[band], map_y[band], cv2.INTER_LINEAR).astype(np.float32)
    f = np.clip((grey[band] - belt) / np.where(strong, contrast, 1.0), 0.0, 1.0)
    shift = np.where(strong, (f - cut / 255.0).sum(axis=0), 0.0)   # px outward, per profile
    da = shift * (0.5 * length)                    # times the outline length per profile
    half = 0.5 * shift                             # the strip's middle
    return (float(da.sum()), float(da @ (ex + half * nx)), float(da @ (ey + half * ny)))


def _mean_along(sums: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The lump's and the belt's grey per profile from ``sums`` (4, m) float32: per profile
    the sum and the count of its inner ring's samples, then of its outer ring's; each the
    mean over the profiles within ± ``half`` along the closed outline, the mean of all where
    none is that near. None if either ring has no sample."""
    total = sums.sum(axis=1)
    if total[1] <= 0 or total[3] <= 0:
        return None
    m = sums.shape[1]
    r = min(max(0, int(round(half))), (m - 1) // 2)
    c = np.cumsum(sums.take(np.arange(-r - 1, m + r), axis=1, mode="wrap"), axis=1)
    window = c[:, 2 * r + 1:] - c[:, :-2 * r - 1]         # the 2r + 1 profiles about each
    num, den = window[0::2], window[1::2]
    means = np.where(den > 0.5, num / np.maximum(den, 0.5), (total[0::2] / total[1::2])[:, None])
    return means[0], means[1]
