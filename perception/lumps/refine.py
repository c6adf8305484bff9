"""One coarse region re-cut at full resolution (:func:`refine_group`): the half-height cut between
the local belt grey and each lump's own grey (:func:`part_levels`), re-cut where a single lump's
grey lies on the wrong side of the belt's, belt noise past the cut dropped; then veins, outline
bands and the split of touching lumps (the modules :mod:`.veins`, :mod:`.bands`, :mod:`.pairs`),
each lump of a pair with its holes filled (:func:`fill_part_holes`).
"""
from __future__ import annotations

import numpy as np

from perception.lumps.bands import group_halves, half_bands_past_blur, with_part_outline_veins
from perception.lumps.coarse import local_belt, split_region
from perception.lumps.glints import belt_glints, left_out
from perception.lumps.masks import _resize_u8_pair, _up, close_within, drop_specks, fill_holes
from perception.lumps.pairs import cut_at_neck, join_pieces
from perception.lumps.records import Coarse, DetectorSettings, Group
from perception.lumps.smooth_outline import fill_outline_notches, fill_pair_pockets
from perception.lumps.veins import (lump_windows, part_veins, vein_patches, veined_interior,
                                    with_outline_veins)


def part_levels(small: np.ndarray, strong: np.ndarray, region: np.ndarray,
                labels: np.ndarray, n: int, belt: np.ndarray, sigma_cells: float = 3.0,
                erode_cells: int = 2) -> np.ndarray:
    """Local grey of each lump's interior over a region's cells (float32): per lump (coarse
    ``labels`` 1…n), the box average (± ``sigma_cells``) of its interior cells
    (``strong`` eroded by ``erode_cells``), its mean where no interior is near. Per lump, so
    that a dark and a light lump touching each keep their own grey up to the split."""
    import cv2
    kk = 2 * erode_cells + 1
    interior = cv2.erode(strong, np.ones((kk, kk), np.uint8))      # (masks 0/255)
    box = (2 * int(round(sigma_cells)) + 1,) * 2
    out = belt.copy()
    for p in range(1, n + 1):
        own = cv2.compare(labels, p, cv2.CMP_EQ)
        cells = cv2.bitwise_and(interior, own)
        if not cv2.countNonZero(cells):
            cells = cv2.bitwise_and(strong, own)
            if not cv2.countNonZero(cells):
                cells = cv2.bitwise_and(own, region)
        if not cv2.countNonZero(cells):
            continue
        w = cv2.min(cells, 1).astype(np.float32)
        num = cv2.blur(cv2.multiply(small, w), box)
        den = cv2.blur(w, box)
        level = np.full(den.shape, float(small[cells > 0].mean()), np.float32)  # none near
        cv2.copyTo(cv2.divide(num, den), cv2.compare(den, 0.05, cv2.CMP_GT), level)
        cv2.copyTo(level, own, out)
    return out


def wrong_side_cells(lump: np.ndarray, small: np.ndarray, strong: np.ndarray,
                     region: np.ndarray, belt: np.ndarray):
    """The cells of a single lump (coarse ``region``) where its grey ``lump`` (float32
    cells, :func:`part_levels`) lies on the wrong side of the belt's grey, and half its own
    contrast there; None if there are none. A lump is darker or lighter than the belt as a
    whole (the side of most of its ``strong`` cells); near a coal lump's outline, glints and
    belt-grey veins can lift the local interior mean above the belt's grey, and the
    half-height cut there takes the lump's dark pixels for belt. Its own contrast: the local
    mean of its interior cells on its side (:func:`part_levels` of those), else their median.
    (Not for touching lumps: next to the contact the coarse split may give a cell the other
    lump's grey, which is right.) Returns (half the contrast (float32 cells: the largest of
    the 3 × 3 neighbours'), the wrong cells and their neighbours (uint8)) or None."""
    import cv2
    diff = lump - belt
    own = region > 0
    d = (small - belt)[own & (strong > 0)]
    side = 1.0 if d.size and np.count_nonzero(d > 0) * 2 > d.size else -1.0
    wrong = own & (side * diff <= 0)
    if not wrong.any():
        return None
    same = cv2.compare(side * (small - belt), 0, cv2.CMP_GT)
    labels = own.astype(np.uint8)
    out = part_levels(small, cv2.bitwise_and(strong, same), region, labels, 1, belt)
    good = own & (side * diff > 0)
    flat = wrong & (side * (out - belt) <= 0)
    out[flat] = belt[flat] + (np.median(diff[good]) if good.any() else side)
    k3 = np.ones((3, 3), np.uint8)    # and the cells next to them (the cut's bilinear spread
    half = np.where(wrong, 0.5 * np.abs(out - belt), 0).astype(np.float32)   # reaches a cell)
    return cv2.dilate(half, k3), cv2.dilate(wrong.astype(np.uint8) * 255, k3)


def past_either_cut(roi: np.ndarray, edge: np.ndarray, wrong, belt: np.ndarray, scale: int,
                    grown: np.ndarray) -> np.ndarray:
    """``edge`` (uint8, pixels past the half-height cut) re-cut on the cells of
    :func:`wrong_side_cells` (``wrong``: its result or None) and the cells next to them:
    there a pixel is past the cut if it lies further than half the lump's own contrast from
    the belt's grey, on either side. There the lump shows both its surface and the glints
    and veins that lifted the mean past the belt's grey; a cut between the belt and that
    mean would take belt noise for lump. In place; within ``grown``."""
    import cv2
    if wrong is None:
        return edge
    half, cells = wrong
    shape = edge.shape
    lo = _up(np.clip(np.rint(belt - half), 0, 255).astype(np.uint8), scale, shape)
    hi = _up(np.clip(np.rint(belt + half), 0, 255).astype(np.uint8), scale, shape)
    here = cv2.bitwise_and(_up(cells, scale, shape), grown)
    past = cv2.bitwise_or(cv2.compare(roi, lo, cv2.CMP_LT), cv2.compare(roi, hi, cv2.CMP_GT))
    cv2.bitwise_and(edge, cv2.bitwise_not(here), dst=edge)
    return cv2.bitwise_or(edge, cv2.bitwise_and(past, here), dst=edge)


def beyond(roi: np.ndarray, level: np.ndarray, darker: np.ndarray) -> np.ndarray:
    """Pixels (uint8 mask) past ``level`` (uint8) towards the lump: darker than it where the
    lump is darker than the belt (``darker``: uint8 mask, or True / False for all), lighter
    elsewhere."""
    import cv2
    if darker is True or darker is False:
        return cv2.compare(roi, level, cv2.CMP_LT if darker else cv2.CMP_GT)
    lighter = cv2.bitwise_not(darker)       # there 255 − x: a > b ⇔ 255 − a < 255 − b
    return cv2.compare(cv2.bitwise_xor(roi, lighter), cv2.bitwise_xor(level, lighter),
                       cv2.CMP_LT)


def refine_group(image: np.ndarray, coarse: Coarse, contour: np.ndarray,
                 s: DetectorSettings) -> Group | None:
    """Re-cut one coarse region at full resolution and split it into its lumps.

    The edge is cut at half height between the local belt and lump greys: a level cut of a
    blurred edge lies on the true outline only at half height (a cut nearer the belt dilates
    the region by an amount that depends on blur and contrast, and dilating an irregular
    outline moves its centroid). The cut is taken inside the coarse region grown by a cell;
    pixels ``feature_inset_px`` inside it count as lump whatever their grey (glints, veins).
    """
    import cv2
    sc = s.scale
    H, W = image.shape
    hs, ws = coarse.mask.shape
    x, y, w, h = cv2.boundingRect(contour)
    x0, y0, x1, y1 = max(0, x - 2), max(0, y - 2), min(ws, x + w + 2), min(hs, y + h + 2)
    region = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(region, [contour - [x0, y0]], 0, 255, thickness=-1)
    X0, Y0 = x0 * sc, y0 * sc
    X1, Y1 = W if x1 == ws else x1 * sc, H if y1 == hs else y1 * sc
    roi = image[Y0:Y1, X0:X1]
    shape = roi.shape
    small_c = coarse.small[y0:y1, x0:x1]
    belt_c = local_belt(small_c, coarse.belt[y0:y1, x0:x1], coarse.mask[y0:y1, x0:x1])
    strong = cv2.bitwise_and(coarse.strong[y0:y1, x0:x1], region)
    labels_c, n = split_region(region, s.split_saddle)
    lump_c = part_levels(small_c, strong, region, labels_c, n, belt_c)
    wrong = wrong_side_cells(lump_c, small_c, strong, region, belt_c) if n == 1 else None
    darker_c = cv2.compare(lump_c, belt_c, cv2.CMP_LT)         # per cell: both polarities
    n_dark = cv2.countNonZero(darker_c)
    darker = (True if n_dark == darker_c.size else False if n_dark == 0
              else _up(darker_c, sc, shape))
    cut, faint = _resize_u8_pair(0.5 * (belt_c + lump_c), sc, shape,
                                 belt_c + s.vein_level * (lump_c - belt_c) if s.vein_level else None)
    grown = _up(cv2.dilate(region, np.ones((3, 3), np.uint8)), sc, shape)
    k = 2 * int(np.ceil(s.feature_inset_px / sc)) + 1
    core = _up(cv2.erode(strong, np.ones((k, k), np.uint8)), sc, shape)
    edge = cv2.bitwise_and(beyond(roi, cut, darker), grown)
    edge = past_either_cut(roi, edge, wrong, belt_c, sc, grown)
    glints = belt_glints(roi, belt_c, lump_c, core, sc, s.glint_rim_px)   # the belt's
    edge, grown = left_out(edge, glints), left_out(grown, glints)   # and what mends it
    if s.edge_neighbours and s.speck_sigma:
        edge = drop_noise_past_cut(edge, region, belt_c, lump_c, sc,
                                   s.speck_sigma * coarse.pixel_noise, s.edge_neighbours)
    refined = cv2.bitwise_or(edge, core)
    if s.vein_level:    # veins: lighter than half height, but not belt, and away from it
        kv = np.ones((2 * s.vein_margin_px + 1,) * 2, np.uint8)
        veins = cv2.erode(cv2.bitwise_and(beyond(roi, faint, darker), grown), kv)
        veins = cv2.bitwise_and(veins, _up(strong, sc, shape))   # not a faint belt patch
        refined = cv2.bitwise_or(refined, veins)
    if s.close_px:      # narrow notches veins leave in the outline (the outline is smooth)
        kc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * s.close_px + 1,) * 2)
        refined = cv2.bitwise_and(close_within(refined, kc), grown)
    veins = None
    if s.vein_close_px:
        def veins(mask, veined=False):
            return vein_patches(roi, mask, grown, belt_c, lump_c, sc, coarse.pixel_noise,
                                s.vein_close_px, s.vein_z, veined=veined)
    interior = None       # (veined_interior,) of a single lump: its notches' and bands' test
    if n == 1 and (veins is not None or s.vein_band_px):
        interior = (veined_interior(core, edge, sc),)
    if veins is not None and n == 1:
        veined = s.veined_notches and interior[0] is not None
        refined = cv2.bitwise_or(refined, veins(refined, veined))
    outlines = None             # a pair's outer outlines, for its neck notches
    if n == 2:
        refined, outlines = fill_holes(refined, outlines=True)
    else:
        refined = fill_holes(refined)
    if n == 1:
        refined = _single_lump_outline(refined, roi, core, edge, grown, belt_c, lump_c, coarse, s,
                                       interior)
    parts = None
    if n > 1:
        parts = split_into_lumps(refined, labels_c, n, outlines, veins, roi, core, edge, grown,
                                 belt_c, lump_c, coarse, s)
        refined = cv2.compare(parts, 0, cv2.CMP_GT)
    return Group(roi, (X0, Y0), refined, core, parts, n)


def _single_lump_outline(refined, roi, core, edge, grown, belt_c, lump_c, coarse, s, interior):
    """A single lump's outline mended where veins leave it: wide vein pockets filled up to a
    smooth fit of the outline, and veins along the outline taken in as thin bands."""
    if s.notch_fit_order and interior is not None and interior[0] is not None:
        refined = fill_outline_notches(refined, grown, s.notch_fit_order, *s.notch_fit_px,
                                       s.notch_depth_px, s.notch_least_px,
                                       s.notch_fit_wave_px)                  # wide pockets
    if s.vein_band_px:              # veins along the outline as thin bands (veined lumps)
        refined = with_outline_veins(refined, roi, core, edge, grown, belt_c, lump_c, coarse, s,
                                     interior, half_bands_past_blur if s.bands_past_blur
                                     else None)
    return refined


def split_into_lumps(refined, labels_c, n, outlines, veins, roi, core, edge, grown, belt_c, lump_c,
                     coarse: Coarse, s: DetectorSettings) -> np.ndarray:
    """The lumps of a touching group (``refined`` its 0/255 mask, ``labels_c`` the coarse split's
    cells 1…n) as uint8 labels 1…n: the cells brought to full resolution, a pair cut at its
    neck, each lump's veins, stray pieces joined, each lump's outline bands (never across the
    contact) and its holes filled."""
    import cv2
    sc, shape = s.scale, roi.shape
    cells = labels_c.astype(np.uint8)
    parts = cv2.min(_up(cells, sc, shape), refined)   # refined: 0/255
    touched = []               # where the neck's cut changed the lumps' cells
    if n == 2:
        parts = cut_at_neck(refined, parts, 6 * sc, roi, belt_c, sc, cells=cells,
                            outlines=outlines, touched=touched)
    boxes = None               # each lump's window, once its veins are in
    if veins is not None:      # per lump: the wedge between two lumps is no vein of one
        boxes = part_veins(parts, n, veins, roi, grown, belt_c, lump_c, coarse.pixel_noise,
                           s, lump_windows(cells, n, sc, shape, touched))
    join_pieces(parts, n, grown, boxes=boxes)
    pockets = bool(s.notch_fit_order and s.pair_pockets)
    halves = group_halves(core, edge) if pockets or s.vein_band_px else None
    if pockets:                # wide vein pockets, not the wedges
        fill_pair_pockets(parts, n, halves, grown, s, boxes)
    if s.vein_band_px:         # per lump, never across the contact
        with_part_outline_veins(parts, n, roi, core, edge, grown, belt_c, lump_c, coarse, s,
                                boxes=boxes, halves=halves)
    fill_part_holes(parts)
    return parts


def fill_part_holes(parts: np.ndarray) -> None:
    """Each lump of a touching group (``parts`` uint8 labels 1…n, in place) with its holes
    filled: the pixels on no lump inside its own outline become its own. The group's mask had
    its holes filled before the split, but the split's cut, its wedges and the per-lump veins
    leave a lump's belt-grey veins inside it on no lump (as holes, the lump's centroid moves
    away from them), and a lump's outline is what is measured. The holes of the group's mask
    whose rim is all one lump's are that lump's; one the two lumps enclose together (a gap
    along the contact) is nobody's. One contour trace of the ROI; the rest in each hole's
    box."""
    import cv2
    occupied = cv2.compare(parts, 0, cv2.CMP_GT)
    contours, hierarchy = cv2.findContours(occupied, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return
    holes = [c for c, (_, _, _, parent) in zip(contours, hierarchy[0], strict=True)
             if parent >= 0]                        # (the rest: outer outlines)
    if not holes:
        return
    # every hole's rim at once (its pixels are on a lump: the fills below never change them)
    rim_xy = np.concatenate(holes)[:, 0]
    rim = parts[rim_xy[:, 1], rim_xy[:, 0]]
    starts = np.cumsum([0] + [len(c) for c in holes[:-1]])
    lowest, highest = np.minimum.reduceat(rim, starts), np.maximum.reduceat(rim, starts)
    for c, label, top in zip(holes, lowest, highest, strict=True):
        if label != top:                            # enclosed by both lumps together
            continue
        x, y, w, h = cv2.boundingRect(c)
        inside = np.zeros((h, w), np.uint8)
        cv2.drawContours(inside, [c], 0, 255, thickness=-1, offset=(-x, -y))
        window = parts[y:y + h, x:x + w]
        window[(inside > 0) & (window == 0)] = label


def drop_noise_past_cut(edge: np.ndarray, region: np.ndarray, belt: np.ndarray,
                        lump: np.ndarray, scale: int, noise_px: float, neighbours: int
                        ) -> np.ndarray:
    """``edge`` (uint8, pixels past the half-height cut) with :func:`drop_specks` applied on
    the cells (near the coarse ``region``) where the cut lies within ``noise_px`` grey levels
    of the belt's grey (``belt``, ``lump``: greys on the grid; the cut is half way between):
    there belt noise crosses the cut as isolated pixels, which the outline's closing would
    bridge to it. Elsewhere unchanged. Done in the box of those cells only (in place)."""
    import cv2
    noisy = cv2.compare(cv2.absdiff(lump, belt), 2.0 * noise_px, cv2.CMP_LT)
    noisy = cv2.bitwise_and(noisy, cv2.dilate(region, np.ones((3, 3), np.uint8)))
    if not cv2.countNonZero(noisy):
        return edge
    sc, shape = scale, edge.shape
    bx, by, bw, bh = cv2.boundingRect(noisy)
    y0, x0 = max(0, by * sc - 1), max(0, bx * sc - 1)       # one pixel more for the 3 × 3
    y1, x1 = min(shape[0], (by + bh) * sc + 1), min(shape[1], (bx + bw) * sc + 1)
    here = _up(noisy[by:by + bh, bx:bx + bw], sc, (bh * sc, bw * sc))
    here = cv2.copyMakeBorder(here, by * sc - y0, 1, bx * sc - x0, 1, cv2.BORDER_CONSTANT,
                              value=0)[:y1 - y0, :x1 - x0]
    sub = edge[y0:y1, x0:x1]
    kept = cv2.bitwise_and(drop_specks(sub, neighbours), here)
    edge[y0:y1, x0:x1] = cv2.bitwise_or(cv2.bitwise_and(sub, cv2.bitwise_not(here)), kept)
    return edge
