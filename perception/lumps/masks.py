"""Mask and grid helpers: the closing within the image (:func:`close_within`), specks, holes and
components, a mask's box (grown, on whole cells), and cells ↔ pixels resizes.
"""
from __future__ import annotations

import numpy as np



def close_within(mask: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Morphological closing of ``mask`` (uint8) that treats the outside of the image as
    background, plus ``mask`` itself: it bridges gaps inside the image but never grows a
    region towards the image edge (OpenCV's default border takes the outside as material for
    the erosion, so a closing there fills the belt between a lump and the edge and makes a
    complete lump look cut). Near where a region already reaches the edge it is closed as if
    it went on beyond it."""
    import cv2
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    out = cv2.bitwise_or(closed, mask)
    for side in _EDGES:     # where a region already reaches the edge (a cut lump), it goes
        if side(mask)[0].any():     # on beyond it: the outside counts as the region there
            _close_at_edge(side(mask), side(kernel), side(out))
    return out


# each edge of an array as the first row of a view (flipped / transposed), so that one
# function handles all four; applied to a kernel too, it gives the kernel of that view
_EDGES = (lambda a: a, lambda a: a[::-1], lambda a: a.T, lambda a: a.T[::-1])


def _close_at_edge(mask: np.ndarray, kernel: np.ndarray, out: np.ndarray) -> None:
    """``out`` |= the closing of ``mask`` with the outside left out (OpenCV's default border)
    where it lies within two ``kernel`` reaches (its dilation twice; odd kernel) of
    ``mask``'s pixels on the first row, in place. Computed in a strip of four reaches along
    that row: closing a pixel two reaches deep looks two reaches further, no more."""
    import cv2
    reach = 2 * (kernel.shape[0] // 2)
    depth = min(mask.shape[0], 2 * reach + 1)
    strip = np.ascontiguousarray(mask[:depth])
    kernel = np.ascontiguousarray(kernel)
    rim = np.zeros_like(strip)
    rim[0] = strip[0]
    near = cv2.dilate(rim, kernel, iterations=2)
    extra = cv2.bitwise_and(cv2.morphologyEx(strip, cv2.MORPH_CLOSE, kernel), near)
    band = min(depth, reach + 1)
    out[:band] |= extra[:band]


def _up(cells: np.ndarray, scale: int, shape: tuple[int, int]) -> np.ndarray:
    """Cells → pixels (nearest), cropped to ``shape`` (the image edge may cut the last cell)."""
    import cv2
    h, w = cells.shape
    if scale == 4 and cells.dtype == np.uint8:    # each byte 4× across (one uint32), rows 4×
        wide = (cells.astype(np.uint32) * np.uint32(0x01010101)).view(np.uint8)
        big = np.empty((h, 4, 4 * w), np.uint8)
        big[:] = wide[:, None, :]                 # = INTER_NEAREST, ≈ 7× faster
        return big.reshape(4 * h, 4 * w)[:shape[0], :shape[1]]
    big = cv2.resize(cells, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    return big[:shape[0], :shape[1]]


def _upsample(cells: np.ndarray, scale: int, shape: tuple[int, int]) -> np.ndarray:
    """Cells (float32) → pixels, bilinear between cell centres, cropped to ``shape``."""
    import cv2
    h, w = cells.shape
    return cv2.resize(cells, (w * scale, h * scale),
                      interpolation=cv2.INTER_LINEAR)[:shape[0], :shape[1]]


def _upsample_window(cells: np.ndarray, scale: int, shape: tuple[int, int],
                     window: tuple[int, int, int, int]) -> np.ndarray:
    """``_upsample(cells, scale, shape)[y0:y1, x0:x1]`` for ``window`` (y0, y1, x0, x1),
    from the cells under the window and one more on each side only (bilinear between cell
    centres needs no further)."""
    y0, y1, x0, x1 = window
    h, w = cells.shape
    r0, r1 = max(0, y0 // scale - 1), min(h, (y1 - 1) // scale + 2)
    c0, c1 = max(0, x0 // scale - 1), min(w, (x1 - 1) // scale + 2)
    big = _upsample(cells[r0:r1, c0:c1], scale, ((r1 - r0) * scale, (c1 - c0) * scale))
    return big[y0 - r0 * scale:y1 - r0 * scale, x0 - c0 * scale:x1 - c0 * scale]


def _grown_box(mask: np.ndarray, margin: int):
    """Slices of ``mask``'s box (uint8) grown by ``margin`` px (within the array), or None
    if it is empty."""
    import cv2
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0:
        return None
    H, W = mask.shape
    return np.s_[max(0, y - margin):min(H, y + h + margin), max(0, x - margin):min(W, x + w + margin)]


def components(mask: np.ndarray) -> tuple[int, np.ndarray]:
    """``cv2.connectedComponents(mask, connectivity=8)``, labelled in 16 bits where fewer
    than 65535 pixels are set (so fewer components; ≈ 30 % quicker on a lump's box, the
    same components)."""
    import cv2
    small = cv2.countNonZero(mask) < 65535
    return cv2.connectedComponents(mask, connectivity=8,
                                   ltype=cv2.CV_16U if small else cv2.CV_32S)


def components_with_stats(mask: np.ndarray, connectivity: int = 8):
    """``cv2.connectedComponentsWithStats(mask, connectivity=connectivity)``: (n, labels
    int32, stats (n, 5) int32, centroids (n, 2) float64), the same figures; the labels by
    ``cv2.connectedComponents`` (the same labels) and the statistics from the set pixels
    alone — on sparse masks (a grid's patches) ≈ 5–10× quicker than OpenCV's statistics."""
    import cv2
    n, lab = cv2.connectedComponents(mask, connectivity=connectivity)
    h, w = mask.shape
    stats = np.zeros((n, 5), np.int32)
    centroids = np.zeros((n, 2), np.float64)
    on = cv2.findNonZero(mask)
    count = 0 if on is None else len(on)
    free = h * w - count                            # the background (label 0)
    if not free:                                    # none: OpenCV's own figures for that
        return cv2.connectedComponentsWithStats(mask, connectivity=connectivity)
    stats[0] = (*cv2.boundingRect(cv2.compare(mask, 0, cv2.CMP_EQ)), free)
    sums = np.zeros((n, 2), np.float64)
    if on is not None:
        xy = on.reshape(-1, 2)
        x, y = xy[:, 0].astype(np.int64), xy[:, 1].astype(np.int64)
        label = lab[y, x]
        area = np.bincount(label, minlength=n)
        left, top = np.full(n, w, np.int64), np.full(n, h, np.int64)
        right, bottom = np.full(n, -1, np.int64), np.full(n, -1, np.int64)
        np.minimum.at(left, label, x)
        np.minimum.at(top, label, y)
        np.maximum.at(right, label, x)
        np.maximum.at(bottom, label, y)
        # column by column (np.stack of the columns took a fifth of the function's time)
        stats[1:, 0], stats[1:, 1] = left[1:], top[1:]
        stats[1:, 2], stats[1:, 3] = (right - left + 1)[1:], (bottom - top + 1)[1:]
        stats[1:, 4] = area[1:]
        sums[:, 0] = np.bincount(label, x, minlength=n)     # (label 0 holds no set pixel)
        sums[:, 1] = np.bincount(label, y, minlength=n)
        centroids[1:] = sums[1:] / area[1:, None]
    # the background's sums: those of the whole image less the set pixels' (whole numbers)
    whole = np.array([h * w * (w - 1) // 2, w * h * (h - 1) // 2], np.int64)
    rest = whole - sums[1:].sum(axis=0).astype(np.int64)
    centroids[0] = rest / free
    return n, lab, stats, centroids


def drop_specks(mask: np.ndarray, neighbours: int) -> np.ndarray:
    """``mask`` (uint8 ∈ {0, 255}) without the pixels that have fewer than ``neighbours`` set
    pixels in their 3 × 3 (themselves included). The half-height cut of a blurred outline is
    spatially coherent — a pixel on a straight edge has 5–6 such pixels, one on a line a
    pixel wide 3 — while belt noise past a cut that lies within a few noise σ of the belt's
    grey (a dark lump on a dark belt, in a dark corner of the light) comes as isolated pixels
    or pairs; the closing of the outline would otherwise bridge them to it and grow a rim of
    belt along the edge."""
    import cv2
    # the 3 × 3 mean of 0/255 is 255·k/9 rounded: k pixels set ⇔ mean > 255·(k − 1)/9 + 0.5
    mean = cv2.boxFilter(mask, -1, (3, 3), normalize=True, borderType=cv2.BORDER_CONSTANT)
    level = int(np.floor(255.0 * (neighbours - 1) / 9.0 + 0.5))
    return cv2.bitwise_and(mask, cv2.compare(mean, level, cv2.CMP_GT))


def _cells_box(mask: np.ndarray, scale: int, radius_px: float, within=None):
    """``mask``'s box (uint8 ∈ {0, 255}) grown by twice ``radius_px`` (in cells, at least 1)
    and two cells, on whole cells: ((y0, y1, x0, x1) px, cells slices), or None (see
    :func:`_vein_box`). ``within``: (mask, (y0, x0) px) — ``mask`` is then only the shape of
    the array, and all its set pixels lie in that window of it (on whole cells), which
    alone is looked at; the same box."""
    import cv2
    h, w = mask.shape
    if h % scale or w % scale:
        return None
    part, (oy, ox) = within if within is not None else (mask, (0, 0))
    x, y, bw, bh = cv2.boundingRect(any_set(part, scale))     # the cells with any pixel set
    if bw == 0 or bh == 0:
        return None
    x, y = x + ox // scale, y + oy // scale
    reach = 2 * max(1, int(round(radius_px / scale))) + 2
    r0, r1 = max(0, y - reach), min(h // scale, y + bh + reach)
    c0, c1 = max(0, x - reach), min(w // scale, x + bw + reach)
    return (r0 * scale, r1 * scale, c0 * scale, c1 * scale), np.s_[r0:r1, c0:c1]


def any_set(mask: np.ndarray, scale: int) -> np.ndarray:
    """The cells of ``scale`` × ``scale`` pixels (``mask`` uint8 ∈ {0, 255}, its sides whole
    cells) with any pixel set, non-zero (uint8): for 4 × 4 cells two area halvings (OpenCV's fast path;
    one set pixel of a 2 × 2 block averages to at least 64, of the next to at least 16), else
    one area reduction (one pixel in s² averages to 255 / s², more than a half for s ≤ 22).
    A box on the cells from a sixteenth of the pixels: several times quicker than the pixels'
    box (``cv2.boundingRect`` of a mask is not vectorised)."""
    import cv2
    h, w = mask.shape
    if scale == 4:
        half = cv2.resize(mask, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        return cv2.resize(half, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    if scale > 22:
        raise ValueError(f"cells of {scale} px: a single set pixel would average to 0")
    return cv2.resize(mask, (w // scale, h // scale), interpolation=cv2.INTER_AREA)


def _resize_u8(cells: np.ndarray, scale: int, shape: tuple[int, int]) -> np.ndarray:
    """Cells (float) → uint8 pixels, bilinear between cell centres, cropped to ``shape``."""
    import cv2
    c = np.clip(np.rint(cells), 0, 255).astype(np.uint8)
    h, w = c.shape
    return cv2.resize(c, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)[:shape[0],
                                                                                 :shape[1]]


def _resize_u8_pair(cells: np.ndarray, scale: int, shape: tuple[int, int],
                    more: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`_resize_u8` of ``cells`` and of ``more`` (or None). (Two resizes: one of the
    two as channels of one image takes ≈ 20 % longer, its split included.)"""
    return _resize_u8(cells, scale, shape), None if more is None else _resize_u8(more, scale,
                                                                                 shape)


def mostly_set(mask: np.ndarray, cells: tuple[int, int]) -> np.ndarray:
    """``cv2.compare(cv2.resize(mask, cells[::-1], interpolation=INTER_AREA), 127, CMP_GT)``
    for a mask ∈ {0, 255}: 255 on the (h, w) ``cells`` at least half of whose pixels are
    set. For cells of 4 × 4 pixels as two area halvings (OpenCV's fast path, ≈ 3× quicker):
    a cell with k of its 16 pixels set sums to 255 k / 4 ± 1 after the first, so the second
    gives more than 127 exactly when k ≥ 8, as one area reduction does."""
    import cv2
    hc, wc = cells
    if mask.shape == (4 * hc, 4 * wc):
        half = cv2.resize(mask, (2 * wc, 2 * hc), interpolation=cv2.INTER_AREA)
        return cv2.compare(cv2.resize(half, (wc, hc), interpolation=cv2.INTER_AREA), 127,
                           cv2.CMP_GT)
    return cv2.compare(cv2.resize(mask, (wc, hc), interpolation=cv2.INTER_AREA), 127,
                       cv2.CMP_GT)


def _half(mask: np.ndarray, least: int, *more: int):
    """A uint8 mask ∈ {0, 255} (even shape) at half resolution: 255 where the mean of its 4
    pixels is at least ``least`` (255: all set, 128: most, 1: any). With ``more`` levels, a
    tuple of the masks for ``least`` and each of them, from one reduction."""
    import cv2
    h, w = mask.shape
    small = cv2.resize(mask, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    if more:
        return tuple(cv2.compare(small, q, cv2.CMP_GE) for q in (least, *more))
    return cv2.compare(small, least, cv2.CMP_GE)


def fill_holes(mask: np.ndarray, outlines: bool = False):
    """``mask`` (uint8) with every hole inside its outer outlines filled; with ``outlines``
    also those outlines, every pixel of them (``CHAIN_APPROX_NONE``): they are the filled
    mask's own (holes are not 4-connected to the outside, which the trace alone visits), and
    the fill is the same as from their corners."""
    import cv2
    chain = cv2.CHAIN_APPROX_NONE if outlines else cv2.CHAIN_APPROX_SIMPLE
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, chain)
    out = np.zeros_like(mask)
    cv2.drawContours(out, contours, -1, 255, thickness=-1)
    return (out, contours) if outlines else out
