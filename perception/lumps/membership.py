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
    pts = outline.reshape(-1, 2).astype(np.float64)
    n = len(pts)
    if n < 4 * step:
        return 0.0, 0.0, 0.0
    half = step                           # positions: the mean of ± step outline pixels
    c = np.cumsum(np.concatenate([pts[-half - 1:], pts, pts[:half]]), axis=0)
    centre = ((c[2 * half + 1:] - c[:-2 * half - 1]) / (2 * half + 1))[::step]
    chord = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    length = np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-9)
    # outward normal: OpenCV's outer outlines have a negative oriented area (y down)
    sign = 1.0 if cv2.contourArea(outline, oriented=True) <= 0 else -1.0
    normal = (sign / length)[:, None] * np.stack([-chord[:, 1], chord[:, 0]], axis=1)
    ds = 0.5 * length                     # outline length per profile
    edge = centre + 0.5 * normal          # the cut's edge: half a pixel out of the centres
    lo, hi = ring_px
    offsets = np.concatenate([np.arange(-hi, -lo, 1.0), np.arange(0.0, hi, 1.0)]) + 0.5
    ring_in, ring_out = offsets < 0, offsets > lo
    band = (offsets > 0) & (offsets < band_px)
    map_x = (edge[:, 0:1] + offsets * normal[:, 0:1]).astype(np.float32)
    map_y = (edge[:, 1:2] + offsets * normal[:, 1:2]).astype(np.float32)
    h, w = roi.shape
    usable = ((map_x.min(1) >= 0) & (map_x.max(1) <= w - 1) & (map_y.min(1) >= 0)
              & (map_y.max(1) <= h - 1))
    grey = cv2.remap(roi, map_x, map_y, cv2.INTER_LINEAR).astype(np.float32)
    valid = np.broadcast_to(usable[:, None], grey.shape)
    lump_ok, belt_ok = valid & ring_in, valid & ring_out
    if labels is not None:
        near = cv2.remap(labels, map_x, map_y, cv2.INTER_NEAREST)
        other = (near > 0) & (near != label)
        usable &= ~(other & (offsets > 0)).any(axis=1)
        lump_ok, belt_ok = lump_ok & ~other, belt_ok & ~other
    lump = _mean_along(grey, lump_ok, along_px / step)
    belt = _mean_along(grey, belt_ok, along_px / step)
    if lump is None or belt is None or not usable.any():
        return 0.0, 0.0, 0.0
    contrast = lump - belt
    strong = usable & (np.abs(contrast) >= min_contrast)
    if not strong.any():
        return 0.0, 0.0, 0.0
    sel = np.flatnonzero(strong)
    cols = np.flatnonzero(band)
    g = grey[sel][:, cols]
    cut = cv2.remap(part, map_x[sel][:, cols], map_y[sel][:, cols],
                    cv2.INTER_LINEAR).astype(np.float32) / 255.0
    f = np.clip((g - belt[sel, None]) / contrast[sel, None], 0.0, 1.0)
    shift = (f - cut).sum(axis=1)          # px outward, per profile
    da = shift * ds[sel]
    where = edge[sel] + (0.5 * shift)[:, None] * normal[sel]      # the strip's middle
    return float(da.sum()), float(da @ where[:, 0]), float(da @ where[:, 1])


def _mean_along(grey: np.ndarray, valid: np.ndarray, half: float) -> np.ndarray | None:
    """Per profile (row of ``grey``), the mean of its ``valid`` samples and those of the
    profiles within ± ``half`` along the closed outline; the mean of all where none is that
    near. None if no sample is valid."""
    count = valid.sum(axis=1).astype(np.float64)
    total = np.where(valid, grey, 0.0).sum(axis=1)
    if not count.any():
        return None
    n = len(count)
    r = min(max(0, int(round(half))), (n - 1) // 2)
    k = 2 * r + 1
    both = np.stack([total, count], axis=1)
    c = np.cumsum(np.concatenate([np.zeros((1, 2)), both[n - r:], both, both[:r]]), axis=0)
    num, den = (c[k:] - c[:-k]).T
    out = np.full(n, total.sum() / count.sum())
    near = den > 0.5
    out[near] = num[near] / den[near]
    return out
