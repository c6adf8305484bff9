"""The lumps' centroids with their blurred edges weighted by membership
(:func:`weigh_edges`, all the lumps of a frame at once).

A blurred edge's pixels are partly lump and partly belt. The half-height cut counts each
pixel wholly in or out; where the blur, the curvature or the local greys change along the
outline, the cut lies off the true outline by a varying fraction of a pixel, and the
centroid moves with it. Here the cut's pixels weigh 1 and the pixels up to ``band_px``
outside it weigh their membership f = (I − belt) / (lump − belt), clipped to 0…1, the belt's
and the lump's grey taken locally: the means of rings just outside and just inside the
outline, on each profile across it. (Weighing the cut's own edge pixels by their membership as
well was worse: the lump's grain and glints there, clipped at 1, pull it in unevenly.)

Computed along the outlines, not over the lumps' boxes (a large lump's box is half a million
pixels): one grey profile across the outline every ``step`` outline pixels, at pixel steps
along its outward normal, sampled bilinearly (``cv2.remap``), the cut's mask sampled the
same way. A profile's membership minus its cut, summed over the band, is how far the weighted
edge lies outside the cut there (px); that strip along the outline changes the lump's area
and first moments. All the frame's outlines go through each step together (a step's cost is
mostly its call, not its size).
"""
from __future__ import annotations

import numpy as np

from perception.lumps.records import DetectorSettings, Group, Lump


def weigh_edges(image: np.ndarray, lumps: list[tuple[Lump, Group]], s: DetectorSettings
                ) -> None:
    """Each lump's centroid (``u``, ``v``, in place) with the pixels up to
    ``s.membership_band_px`` outside its cut added at their membership. ``lumps``: (lump, the
    refined group it was measured from) for the frame ``image``; a lump's outline is its
    ``contour`` (its longest outer one), its area ``area_px``.

    Each profile's belt grey: the mean of its samples ``s.membership_ring_px`` (from, to)
    outside the outline, the lump's the same inside (averaged along the outline as well
    was no better); where they differ by less than ``s.membership_min_contrast`` grey levels
    the cut stands. In a touching group a profile that meets another lump outside
    the outline leaves the cut (the contact is no edge against the belt), and the other
    lumps' pixels are no lump grey. Profiles that leave the image leave the cut too."""
    import cv2
    step = s.membership_step_px
    outlines = [(lump, group) for lump, group in lumps if len(lump.contour) >= 4 * step]
    if not outlines:
        return
    runs, (ex, ey), (nx, ny), length = _profiles([lump.contour for lump, _ in outlines], step)
    lo, hi = s.membership_ring_px
    offsets = np.concatenate([np.arange(-hi, -lo, 1.0), np.arange(0.0, hi, 1.0)]) + 0.5
    band = (offsets > 0) & (offsets < s.membership_band_px)
    off = offsets.astype(np.float32)[:, None]
    map_x, map_y = ex + off * nx, ey + off * ny    # (samples, profiles): quicker remaps
    h, w = image.shape
    usable = ((map_x.min(0) >= 0) & (map_x.max(0) <= w - 1) & (map_y.min(0) >= 0)
              & (map_y.max(0) <= h - 1))
    grey = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR).astype(np.float32)
    cut, valid = _cut_and_contacts(outlines, runs, map_x, map_y, offsets, band, usable)
    lump_grey, belt_grey = _means(_ring_sums(grey, valid, usable, offsets < 0, offsets > lo),
                                  runs)
    contrast = lump_grey - belt_grey
    strong = usable & (np.abs(contrast) >= s.membership_min_contrast)
    f = np.clip((grey[band] - belt_grey) / np.where(strong, contrast, 1.0), 0.0, 1.0)
    shift = np.where(strong, (f - cut / 255.0).sum(axis=0), 0.0)   # px outward, per profile
    da = shift * (0.5 * length)                    # times the outline length per profile
    half = 0.5 * shift                             # the strip's middle
    gains = np.add.reduceat(np.stack([da, da * (ex + half * nx), da * (ey + half * ny)]
                                     ).astype(np.float64), runs.starts, axis=1).T
    for (lump, _), (a, mx, my) in zip(outlines, gains, strict=True):
        area = lump.area_px + a
        lump.u = (lump.u * lump.area_px + mx) / area
        lump.v = (lump.v * lump.area_px + my) / area


def _profiles(outlines: list[np.ndarray], step: int):
    """Where the profiles across closed ``outlines`` ((n, 2) int, every pixel) start: every
    ``step``-th outline pixel, the mean of ± ``step`` of them. Returns (:class:`_Runs`, the
    cut's edge (x, y) there (half a pixel out of the pixels' centres), the outward normal
    (nx, ny), the chord between its neighbouring profiles: twice the outline length per
    profile), each (m,) float32."""
    import cv2
    sizes = np.array([len(c) for c in outlines])
    counts = (sizes + step - 1) // step                 # profiles per outline
    runs = _Runs(counts)
    pixels = runs.wrapped(np.cumsum(sizes) - sizes, sizes, step, np.arange(-step, step + 1))
    centre = (np.concatenate(outlines)[pixels].sum(axis=0).T / np.float32(2 * step + 1)
              ).astype(np.float32)                      # (2, m) x, y
    before, after = runs.wrapped(runs.starts, counts, 1, np.array([-1, 1]))
    chord = centre[:, after] - centre[:, before]
    length = np.maximum(np.hypot(chord[0], chord[1]), 1e-6)
    # outward normal: OpenCV's outer outlines have a negative oriented area (y down)
    sign = np.repeat([1.0 if cv2.contourArea(c, oriented=True) <= 0 else -1.0
                      for c in outlines], counts).astype(np.float32)
    nx, ny = -sign * chord[1] / length, sign * chord[0] / length
    return runs, (centre[0] + 0.5 * nx, centre[1] + 0.5 * ny), (nx, ny), length


def _cut_and_contacts(outlines, runs, map_x, map_y, offsets, band, usable):
    """The cut sampled on the ``band`` rows of the sample positions ``map_x``, ``map_y``
    ((samples, profiles), image px; bilinear, 0…255, float32), from each lump's group's mask;
    and which samples count for the levels (bool, (samples, profiles); a read-only view
    while none is left out). In a touching group the other lumps' samples do not count, and
    a profile that meets another lump outside the outline (``offsets`` > 0) is no longer
    ``usable`` (in place)."""
    import cv2
    cut = np.empty((int(band.sum()), map_x.shape[1]), np.float32)
    valid = np.broadcast_to(usable, map_x.shape)
    origin = np.repeat(np.array([g.origin for _, g in outlines], np.float32), runs.counts,
                       axis=0)
    roi_x, roi_y = map_x - origin[:, 0], map_y - origin[:, 1]        # in each group's ROI
    band_x, band_y = roi_x[band], roi_y[band]
    for (lump, group), a, b in zip(outlines, runs.starts, runs.ends, strict=True):
        cut[:, a:b] = cv2.remap(group.refined, band_x[:, a:b], band_y[:, a:b],
                                cv2.INTER_LINEAR)
        if group.parts is None:
            continue
        x0, y0 = group.origin
        px, py = lump.contour[0]
        label = group.parts[py - y0, px - x0]
        near = cv2.remap(group.parts, roi_x[:, a:b], roi_y[:, a:b], cv2.INTER_NEAREST)
        other = (near > 0) & (near != label)
        if other.any():
            valid = valid if valid.flags.writeable else valid.copy()
            usable[a:b] &= ~other[offsets > 0].any(axis=0)
            valid[:, a:b] &= ~other
            valid[:, a:b] &= usable[a:b]
    return cut, valid


def _ring_sums(grey, valid, usable, inner, outer) -> np.ndarray:
    """(4, m): per profile the sum and the count of its ``valid`` samples on the ``inner``
    rows, then on the ``outer`` rows."""
    if not valid.flags.writeable and usable.all():       # every sample counts
        m = grey.shape[1]
        return np.stack([grey[inner].sum(0), np.full(m, inner.sum(), np.float32),
                         grey[outer].sum(0), np.full(m, outer.sum(), np.float32)])
    weights = valid.astype(np.float32)
    masked = grey * weights
    return np.stack([masked[inner].sum(0), weights[inner].sum(0), masked[outer].sum(0),
                     weights[outer].sum(0)])


class _Runs:
    """The profiles of several closed outlines, concatenated: ``counts`` per outline."""

    def __init__(self, counts: np.ndarray):
        self.ends = np.cumsum(counts)
        self.starts = self.ends - counts
        self.position = np.arange(int(self.ends[-1])) - np.repeat(self.starts, counts)
        self.counts = counts

    def wrapped(self, first: np.ndarray, size: np.ndarray, spacing: int, taps: np.ndarray
                ) -> np.ndarray:
        """(taps, m) indices: for each profile j of outline k, first[k] + (spacing · j +
        tap) modulo size[k] (an outline's elements from first[k] on, size[k] of them, a
        profile every ``spacing``)."""
        local = spacing * self.position + taps[:, None]
        return np.repeat(first, self.counts) + local % np.repeat(size, self.counts)


def _means(rings: np.ndarray, runs: _Runs) -> tuple[np.ndarray, np.ndarray]:
    """The lump's and the belt's grey per profile from its rings' sums and counts
    (``rings`` (4, m): sum and count inside, sum and count outside); where a ring holds no
    sample, the mean of its outline's ring (of the frame's rings if the outline has none)."""
    per = np.add.reduceat(rings, runs.starts, axis=1)          # (4, outlines)
    total = rings.sum(axis=1)
    out = []
    for j in (0, 2):
        fallback = np.where(per[j + 1] > 0, per[j] / np.maximum(per[j + 1], 1.0),
                            total[j] / max(total[j + 1], 1.0))
        count = rings[j + 1]
        out.append(np.where(count > 0, rings[j] / np.maximum(count, 1.0),
                            np.repeat(fallback, runs.counts)))
    return out[0], out[1]
