"""Veins that reach a lump's outline: notches a closing takes in whose grey is off the belt's
(:func:`vein_patches`), per lump of a touching group (:func:`part_veins`), and a veined lump's
belt-grey bands along its outline at half resolution (:func:`outline_veins`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.lumps.masks import (_cells_box, _half, _up, _upsample_window, components,
                                    components_with_stats, mostly_set)
from perception.lumps.records import Coarse, DetectorSettings


VEIN_TEXTURE = 3.0   # a vein patch's grey variance over the belt's noise variance (0: off)
BAND_SHARE = 0.3     # an outline band's least mean fraction, of the lump's vein level v


def part_veins(parts: np.ndarray, n: int, veins, roi: np.ndarray, grown: np.ndarray,
               belt: np.ndarray, lump: np.ndarray, noise: float, s: DetectorSettings,
               within=None) -> list:
    """:func:`vein_patches` of each lump of a group (``parts`` uint8 labels 1…n, in place):
    a vein of lump p that lies on no lump becomes p's (the wedge between two lumps is no vein
    of either). ``veins``: vein_patches of a mask over the whole ROI, used where the lump's
    box (:func:`_vein_box`) is not whole cells. Returns each lump's box (y0, y1, x0, x1) px,
    or None where there is none: the lump, its veins and, as long as nothing but
    :func:`.pairs.join_pieces` adds to it, its pixels lie in it. ``within``: per lump a
    window (y0, y1, x0, x1) px on whole cells that holds all its pixels (:func:`lump_windows`),
    or None: the lump's box is found there, not over the whole ROI."""
    import cv2
    sc = s.scale
    boxes = []
    for p in range(1, n + 1):
        if within is None or within[p - 1] is None:
            own = cv2.compare(parts, p, cv2.CMP_EQ)
            box = _vein_box(own, sc, s.vein_close_px)
        else:
            y0, y1, x0, x1 = within[p - 1]
            box = _vein_box(parts, sc, s.vein_close_px,
                            (cv2.compare(parts[y0:y1, x0:x1], p, cv2.CMP_EQ), (y0, x0)))
        boxes.append(None if box is None else box[0])
        if box is None:
            own = cv2.compare(parts, p, cv2.CMP_EQ)
            gain = cv2.bitwise_and(veins(own), cv2.compare(parts, 0, cv2.CMP_EQ))
            cv2.bitwise_or(parts, p, dst=parts, mask=gain)
            continue
        (Y0b, Y1b, X0b, X1b), cells = box
        found = vein_patches(roi[Y0b:Y1b, X0b:X1b],
                             cv2.compare(parts[Y0b:Y1b, X0b:X1b], p, cv2.CMP_EQ),
                             grown[Y0b:Y1b, X0b:X1b], belt[cells], lump[cells], sc,
                             noise, s.vein_close_px, s.vein_z)
        if cv2.countNonZero(found):         # (found: 0/255) on no lump: p's
            window = parts[Y0b:Y1b, X0b:X1b]
            gain = cv2.bitwise_and(found, cv2.compare(window, 0, cv2.CMP_EQ))
            cv2.bitwise_or(window, p, dst=window, mask=gain)
    return boxes


def _vein_box(mask: np.ndarray, scale: int, radius_px: float, within=None):
    """The window of the ROI in which :func:`vein_patches` of ``mask`` (uint8, one lump of
    a group) gives all it gives over the whole ROI: the lump's box grown by twice the closing
    radius and two cells (the closing reaches one radius beyond the lump, its erosion one more;
    each patch's box one cell), on whole cells. Returns ((y0, y1, x0, x1) px, cells slices)
    or None (no pixels, or an ROI not made of whole cells: then the whole ROI is used).
    ``within``: as for :func:`.masks._cells_box`."""
    return _cells_box(mask, scale, radius_px, within)


def lump_windows(cells: np.ndarray, n: int, scale: int, shape: tuple[int, int],
                 touched: list) -> list:
    """Per lump of a group split on the grid (``cells``: labels 1…n of ``scale`` px cells, the
    ROI ``shape`` px), a window (y0, y1, x0, x1) px on whole cells that holds all its pixels
    when they are its cells' masked by the outline except in the ``touched`` windows (px)
    where :func:`.pairs.cut_at_neck` changed them: its cells' box and those windows (None
    for a lump with neither)."""
    import cv2
    H, W = shape
    out = []
    for p in range(1, n + 1):
        x, y, w, h = cv2.boundingRect(cv2.compare(cells, p, cv2.CMP_EQ))
        boxes = [(y * scale, (y + h) * scale, x * scale, (x + w) * scale)] if w else []
        boxes += [(y0 // scale * scale, -(-y1 // scale) * scale, x0 // scale * scale,
                   -(-x1 // scale) * scale) for y0, y1, x0, x1 in touched]
        if not boxes:              # no cells of its own, no cut: none (the whole ROI)
            out.append(None)
            continue
        y0, y1, x0, x1 = (min(b[0] for b in boxes), max(b[1] for b in boxes),
                          min(b[2] for b in boxes), max(b[3] for b in boxes))
        out.append((y0, min(H, y1), x0, min(W, x1)))
    return out


def vein_patches(roi: np.ndarray, refined: np.ndarray, grown: np.ndarray, belt: np.ndarray,
                 lump: np.ndarray, scale: int, noise: float, radius_px: float, z: float,
                 min_share: float = 0.04, enclosed: float = 0.75,
                 texture: float | None = None, veined: bool = False) -> np.ndarray:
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
    0: off). ``veined``: the lump's interior holds veins (:func:`veined_interior` not None); then
    every such patch is taken for one of them, whatever its grey: a vein that reaches the
    outline comes within a few grey levels of the belt's, which its mean cannot tell."""
    import cv2
    texture = VEIN_TEXTURE if texture is None else texture
    hc, wc = belt.shape
    cells = mostly_set(refined, (hc, wc))
    r = max(1, int(round(radius_px / scale)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
    closed = cv2.morphologyEx(cells, cv2.MORPH_CLOSE, disc, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    out = np.zeros_like(refined)
    n, lab, stats, _ = components_with_stats(cv2.subtract(closed, cells))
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
            found = cand if veined else _vein_test(roi[box], refined[box], cand, (X0, Y0),
                                                   belt, lump, scale, noise, z, min_share,
                                                   enclosed, texture)
            out[box] = cv2.bitwise_or(out[box], found)
    return out


def _vein_test(roi, refined, cand, origin, belt, lump, scale, noise, z, min_share, enclosed,
               texture=0.0):
    """The tests of :func:`vein_patches` on its candidate patches ``cand`` (uint8) in a box
    of the ROI at ``origin``; the accepted patches as uint8."""
    import cv2
    hc, wc = belt.shape
    n, lab, stats, centres = components_with_stats(cand)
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
                       coarse: Coarse, s: DetectorSettings, interior=None,
                       past_blur=None) -> np.ndarray:
    """``refined`` (uint8 ∈ {0, 255}, one lump in its ROI ``roi``) with its
    :func:`outline_veins` (up to ``s.vein_band_px`` outside it) added, if its interior
    ``core`` holds veins (:func:`has_veins`; ``edge``: the pixels past the half-height cut);
    the same array otherwise. ``belt``, ``lump``: greys on the grid of ``coarse``. Works at
    half resolution (a quarter of the pixels) on the ROI cropped to whole pixel pairs (it
    starts on a cell, so half-resolution pixels tile the cells). ``interior``: the caller's
    ``(veined_interior(core, edge, scale),)`` when it has it already (not computed twice).
    ``past_blur``: :func:`outline_veins`' test of the bands against the edge's own blur, or
    None."""
    import cv2
    scale, noise, reach_px = coarse.scale, coarse.pixel_noise, s.vein_band_px
    core2 = veined_interior(core, edge, scale) if interior is None else interior[0]
    if core2 is None:
        return refined
    h, w = core2.shape
    crop = np.s_[:2 * h, :2 * w]
    most, near = _half(refined[crop], 128, 1)
    halves = HalfRes(most, core2, _half(grown[crop], 128), near,
                     cv2.resize(roi[crop], (w, h), interpolation=cv2.INTER_AREA))
    keep = outline_veins(halves, belt, lump, scale, noise, max(1, reach_px // 2),
                         past_blur=past_blur)
    if keep is None:
        return refined
    x, y, bw, bh = cv2.boundingRect(keep)           # only where bands were kept
    box = np.s_[2 * y:2 * (y + bh), 2 * x:2 * (x + bw)]
    add = cv2.bitwise_and(_up(keep[y:y + bh, x:x + bw], 2, (2 * bh, 2 * bw)), grown[box])
    refined[box] = cv2.bitwise_or(refined[box], add)      # in place: the caller's own array
    return refined


def veined_interior(core: np.ndarray, edge: np.ndarray, scale: int) -> np.ndarray | None:
    """A lump's interior ``core`` at half resolution (uint8 ∈ {0, 255}: 255 where all 4 pixels
    are interior; the ROI cropped to whole pixel pairs) if :func:`with_outline_veins` looks for
    bands along its outline: the grid's cells are an even number of pixels, the ROI at least
    16 × 16 px and the interior holds veins (:func:`has_veins`: its pixels on the belt's side
    of the cut, ``edge`` the pixels past it). None otherwise: the lump gets no bands."""
    import cv2
    H, W = core.shape
    h, w = H // 2, W // 2
    if scale % 2 or h < 8 or w < 8:
        return None
    crop = np.s_[:2 * h, :2 * w]
    core2 = _half(core[crop], 255)
    return core2 if has_veins(cv2.subtract(core2, _half(edge[crop], 1))) else None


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
                  noise: float, reach: int = 3, half: float = 0.5, z: float = 3.0,
                  past_blur=None) -> np.ndarray | None:
    """Belt-grey veins of a veined lump that run along its outline as bands a few pixels
    wide (too thin for :func:`vein_patches`' closing on the grid: a 1 px band along 100 px
    of a 30,000 px² lump's outline moves its centroid by ≈ 0.3 px), on half-resolution
    ``halves``. Measured against the lump's own veins: ``v`` is a low quantile (15 %) of the
    fraction from belt to lump grey (``belt``, ``lump`` on the ``scale`` grid) of its
    interior pixels that lie between the belt and half height. In the ring up to ``reach``
    pixels outside the lump (within ``grown``), a pixel is vein where the mean fraction of
    the ring's pixels around it (3 × 3) that lie 2 px or more from the outline (the blurred
    edge left out) exceeds ``half`` × v; a connected band is kept if its mean is more than
    ``z`` standard errors of the belt's pixel ``noise`` off the belt and above 0.3 v
    (``BAND_SHARE``).
    ``past_blur``: None, or a test of the kept bands against the lump's own edge blur
    (:func:`.bands.half_bands_past_blur`: called with the bands, the lump, where bands may
    lie, the fraction, the pixel noise as a fraction and the least excess, the same 0.3 v
    (``BAND_SHARE``); returns the bands it keeps or None). Returns the kept bands (uint8,
    half resolution) or None."""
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
    keep = (mean > z * stderr) & (mean > BAND_SHARE * v) & (count >= 2)
    keep[0] = False
    if not keep.any():
        return None
    out = np.zeros_like(found)
    out.ravel()[at[keep[label]]] = 255
    if past_blur is not None:
        return past_blur(out, halves.refined, halves.grown, frac, noise / contrast,
                         BAND_SHARE * v)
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
