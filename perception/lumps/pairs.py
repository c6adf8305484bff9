"""Two touching lumps re-split at their neck: the neck notches (:func:`neck_notches`), the grey
boundary between them (:func:`contact_path`), the cut along it (:func:`cut_at_neck`), the belt
wedges either side (:func:`wedges`), the pieces the cut leaves (:func:`pieces_by_cut`), and a
lump that fell apart in pieces joined again (:func:`join_pieces`).
"""
from __future__ import annotations

import numpy as np

from perception.lumps.masks import _upsample_window
from perception.lumps.medians import _median_of_whole_numbers, _percentile_linear, median_5x5
from perception.lumps.path_search import best_path


def join_pieces(parts: np.ndarray, n: int, grown: np.ndarray, gap_px: int = 4,
                least_px: int = 40, boxes=None) -> None:
    """Each lump of a group (``parts`` uint8 labels 1…n, in place) whose mask falls apart in
    pieces (one whose outline holds at least ``least_px`` cut off by a belt-grey vein that
    runs round it to the outline: neither a hole nor a notch) joined again across the gap:
    the pixels on no lump (within ``grown``) that a closing of the lump with a disc of radius
    ``gap_px`` takes in, where they touch both its largest piece and another. Only the largest
    piece is traced, so a piece left apart is lost from the outline. ``boxes``: per lump
    (y0, y1, x0, x1) px holding all its pixels with ``3 × gap_px`` to spare where it does not
    reach the array's edge, or None (:func:`.veins.part_veins`' boxes): traced there only."""
    import cv2
    for p in range(1, n + 1):
        box = boxes[p - 1] if boxes is not None else None
        y0, y1, x0, x1 = box if box is not None else (0, parts.shape[0], 0, parts.shape[1])
        own = cv2.compare(parts[y0:y1, x0:x1], p, cv2.CMP_EQ)
        outlines = cv2.findContours(own, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                    offset=(x0, y0))[0]
        if len(outlines) < 2:       # (cheap: a labelling of the ROI costs ≈ 10 × more)
            continue
        areas = [cv2.contourArea(c) for c in outlines]
        main = int(np.argmax(areas))
        others = [outlines[i] for i in range(len(outlines))
                  if i != main and areas[i] >= least_px]
        if others:
            _join_in_box(parts, p, outlines[main], others, grown, gap_px)


def _join_in_box(parts, p, main, others, grown, gap_px):
    """:func:`join_pieces` for lump ``p`` (outlines ``main`` and ``others`` of its pieces) in
    the box of ``others`` grown by three closing radii (the closing is exact two radii in)."""
    import cv2
    H, W = parts.shape
    x, y, w, h = cv2.boundingRect(np.concatenate(others))
    x0, y0 = max(0, x - 3 * gap_px), max(0, y - 3 * gap_px)
    x1, y1 = min(W, x + w + 3 * gap_px), min(H, y + h + 3 * gap_px)
    box = np.s_[y0:y1, x0:x1]
    own = cv2.compare(parts[box], p, cv2.CMP_EQ)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gap_px + 1,) * 2)
    free = cv2.bitwise_and(cv2.compare(parts[box], 0, cv2.CMP_EQ), grown[box])
    gain = cv2.bitwise_and(cv2.morphologyEx(own, cv2.MORPH_CLOSE, disc), free)
    g, glab = cv2.connectedComponents(gain, connectivity=8)
    if g <= 1:
        return
    k3 = np.ones((3, 3), np.uint8)
    near = []
    for outlines in ([main], others):
        drawn = np.zeros_like(own)
        cv2.drawContours(drawn, outlines, -1, 255, -1, offset=(-x0, -y0))
        near.append(cv2.dilate(drawn, k3) > 0)
    both = np.intersect1d(np.unique(glab[near[0]]), np.unique(glab[near[1]]))
    both = both[both > 0]
    if both.size:
        parts[box][np.isin(glab, both)] = p


def neck_notches(refined: np.ndarray, parts: np.ndarray, near_px: float, within=None,
                 outlines=None) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """The two deepest notches (x, y) of the joint outline of two touching lumps (``parts``
    uint8 ∈ {0, 1, 2}, split to a cell) that lie within ``near_px`` of their dividing line
    (within 4 × ``near_px`` if fewer than two are that near): where two outlines meet, the
    joint outline turns inwards on both sides of the contact. ``within``: slices of
    ``parts`` that hold the whole dividing line (:func:`contact_box`), or None (all of it).
    ``outlines``: ``refined``'s outer outlines (every pixel), if traced already.
    None if two such notches are not found."""
    import cv2
    contours = outlines if outlines is not None else cv2.findContours(
        refined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
    outline = max(contours, key=len)
    hull = cv2.convexHull(outline, returnPoints=False)
    try:
        defects = cv2.convexityDefects(outline, hull)
    except cv2.error:
        return None
    if defects is None or len(defects) < 2:
        return None
    on_divide = _divide(parts, within)
    if on_divide is None:
        return None
    du, dv = on_divide
    defects = defects.reshape(-1, 4)
    far = outline.reshape(-1, 2)[defects[:, 2]].astype(np.int64)
    d2 = ((far[:, :1] - du) ** 2 + (far[:, 1:] - dv) ** 2).min(axis=1)   # to the divide
    take = d2 <= near_px ** 2
    if take.sum() < 2:          # a long curved contact: the coarse split may lie far off it
        take |= d2 <= (4 * near_px) ** 2
    if take.sum() < 2:
        return None
    depth, x, y = defects[take, 3], far[take, 0], far[take, 1]
    first, second = np.lexsort((-y, -x, -depth))[:2]      # deepest first (then x, y: largest)
    return (int(x[first]), int(y[first])), (int(x[second]), int(y[second]))


def _divide(parts: np.ndarray, within=None) -> tuple[np.ndarray, np.ndarray] | None:
    """Pixels (u, v) int64 of lump 1 next to lump 2 (8-neighbours) in ``parts`` (uint8 ∈
    {0, 1, 2}), or None if there are none; searched in the slices ``within`` of ``parts``
    only if given (they must hold every such pixel and its neighbours: :func:`contact_box`)."""
    import cv2
    rows, cols = within if within is not None else np.s_[:, :]
    y0, x0 = rows.start or 0, cols.start or 0
    parts = parts[rows, cols]
    one, two = cv2.compare(parts, 1, cv2.CMP_EQ), cv2.compare(parts, 2, cv2.CMP_EQ)
    on = cv2.findNonZero(cv2.bitwise_and(one, cv2.dilate(two, np.ones((3, 3), np.uint8))))
    if on is None:
        return None
    du, dv = on.reshape(-1, 2).T.astype(np.int64)
    return du + x0, dv + y0


def contact_box(cells: np.ndarray, scale: int, shape: tuple[int, int]):
    """Slices of a pair's ROI (``shape`` px) that hold every pixel of lump 1 next to lump 2
    and those neighbours, when the lumps' pixels are their cells' (``cells``: labels 1, 2 on
    the grid of ``scale`` px, cropped to ``shape`` where the image edge cuts the last cell)
    masked by the outline, as before :func:`cut_at_neck`: the cells of lump 1 next to one of
    lump 2 (8-neighbours), grown by a pixel. None if there are none. On the grid, so a
    fraction of the pixels of the ROI is searched (the divide is a line)."""
    import cv2
    one = cv2.compare(cells, 1, cv2.CMP_EQ)
    two = cv2.compare(cells, 2, cv2.CMP_EQ)
    x, y, w, h = cv2.boundingRect(cv2.bitwise_and(one, cv2.dilate(two, np.ones((3, 3), np.uint8))))
    if w == 0:
        return None
    H, W = shape
    return np.s_[max(0, y * scale - 1):min(H, (y + h) * scale + 1),
                 max(0, x * scale - 1):min(W, (x + w) * scale + 1)]


def contact_path(roi: np.ndarray, a, b, belt_grey: float | None = None, half_px: float = 12.0,
                 step: float = 0.5, level_px: float = 6.0, bend: float = 0.3,
                 bow: float = 1 / 6, half_max_px: float = 20.0):
    """Where the boundary between two touching lumps runs, as offsets (px) from the segment
    a → b (the two neck notches), one per px along it: the smooth path between the notches
    along which the grey is furthest from both lumps' greys — the belt showing through a gap
    (a valley between two lumps on the same side of the belt) or the middle of the step from
    one lump's grey to the other's — by dynamic programming (slope ≤ 1, each ``step`` of
    sideways shift costs ``bend`` (in units of a strong boundary sample), so texture next to
    the boundary does not pull the path off it; a weak pull towards the straight line where
    the image says nothing: two lumps of one grey in full contact).
    The lumps' greys are the medians of the samples ≥ ``level_px`` either side of the line;
    samples (median-filtered) beyond both them and ``belt_grey`` are no boundary (glints).
    The path is searched up to ``half_px`` either side of the segment, or ``bow`` × its length
    up to ``half_max_px`` if more (0: ``half_px`` always): a long contact bows off the chord
    between its notches (an arc's sagitta grows with its chord), and a strip that does not
    hold it sends the path along whatever lies inside, its sides' levels missing the farther
    lump's grey (frame 102 of the dark belt: a belt-grey
    vein of the lighter lump, the contact more than 12 px off a 117 px chord; 1.11 → 0.55 px).
    Returns (offsets, (grey on the right, grey on the left))."""
    import cv2
    (xa, ya), (xb, yb) = a, b
    d = np.array([xb - xa, yb - ya], float)
    length = float(np.hypot(*d))
    if length < 2:
        return np.zeros(max(1, int(length) + 1)), None
    d /= length
    half_px = max(half_px, step * round(min(bow * length, half_max_px) / step))   # on the grid
    nrm = np.array([-d[1], d[0]])
    t = np.arange(0.0, length + 1e-9, 1.0)
    n = np.arange(-half_px, half_px + 1e-9, step)
    map_x = (xa + t[:, None] * d[0] + n[None, :] * nrm[0]).astype(np.float32)
    map_y = (ya + t[:, None] * d[1] + n[None, :] * nrm[1]).astype(np.float32)
    strip = cv2.remap(roi, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grey = median_5x5(strip).astype(np.float32)   # glints and grain out, a gap stays
    lo, hi = grey[:, n <= -level_px], grey[:, n >= level_px]
    level_lo, level_hi = _median_of_whole_numbers(lo), _median_of_whole_numbers(hi)
    score = np.minimum(np.abs(grey - level_lo), np.abs(grey - level_hi))
    ends = sorted((level_lo, level_hi, belt_grey)) if belt_grey is not None else None
    if ends is not None:        # a boundary pixel mixes belt and lumps: not beyond them
        score[(grey < ends[0]) | (grey > ends[2])] = 0.0
    scale = max(_percentile_linear(score, 95), 1.0)
    cost = -score / scale + 0.05 * (n[None, :] / half_px) ** 2
    k = max(1, int(round(1.0 / step)))          # slope ≤ 1 px per px
    start = np.abs(n) <= 2.0                    # the path starts and ends at the notches
    path = n[best_path(cost, start, k, bend)]
    return path, (level_lo, level_hi)


def cut_at_neck(refined: np.ndarray, parts: np.ndarray, near_px: float, roi=None,
                belt=None, scale: int = 4, band: float = 2.0, cells=None,
                outlines=None, touched: list | None = None) -> np.ndarray:
    """Two touching lumps (``parts`` uint8 ∈ {0, 1, 2}, split to a cell) re-split between
    the two neck notches (:func:`neck_notches`): along the boundary :func:`contact_path`
    finds in ``roi`` (the image), or along the straight line between the notches without
    one. Pixels within ``band`` × ``near_px`` of the segment between the notches go to the
    lump on their side of it; each side is the lump most of its pixels already belong to.
    There, the wedges of belt either side of the contact (:func:`wedges`; pixels nearer the
    belt's grey than half way to either lump's; ``belt`` (float32) on the grid of ``scale``
    px cells), which the closing and the coarse interior take in, are left out. Unchanged if
    two notches are not found. ``cells``: the lumps' labels on that grid, if ``parts`` are
    their cells masked by the outline (the divide is then searched in :func:`contact_box`);
    ``outlines``: ``refined``'s outer outlines, every pixel (as :func:`neck_notches`).
    ``touched``: a list, given the window (y0, y1, x0, x1) px outside which nothing changed."""
    within = None if cells is None else contact_box(cells, scale, parts.shape)
    notches = neck_notches(refined, parts, near_px, within, outlines)
    if notches is None:
        return parts
    (xa, ya), (xb, yb) = notches
    h, w = parts.shape
    reach = band * near_px
    x0, x1 = max(0, min(xa, xb) - int(reach)), min(w, max(xa, xb) + int(reach) + 1)
    y0, y1 = max(0, min(ya, yb) - int(reach)), min(h, max(ya, yb) + int(reach) + 1)
    if touched is not None:
        touched.append((y0, y1, x0, x1))
    b = None if belt is None else _upsample_window(belt, scale, (h, w), (y0, y1, x0, x1))
    path, levels = np.zeros(2), None
    if roi is not None:
        mid = b[(ya + yb) // 2 - y0, (xa + xb) // 2 - x0] if b is not None else None
        path, levels = contact_path(roi, (xa, ya), (xb, yb), mid)
    du = np.arange(x0 - xa, x1 - xa)[None, :]      # u − xa along a row, v − ya down a column
    dv = np.arange(y0 - ya, y1 - ya)[:, None]
    dx, dy = float(xb - xa), float(yb - ya)
    length = max(float(np.hypot(dx, dy)), 1.0)
    along = (du * dx + dv * dy) / length
    t = np.clip(along / length, 0.0, 1.0)
    near = (du - t * dx) ** 2 + (dv - t * dy) ** 2 <= reach ** 2
    window = parts[y0:y1, x0:x1]
    near &= window > 0
    offset = (dx * dv - dy * du) / length          # + to the left of a → b
    boundary = np.interp(along, np.arange(path.size, dtype=float), path)
    side = offset > boundary
    out = parts.copy()
    for s_ in (True, False):
        sel = near & (side == s_)
        if sel.any():
            votes = np.bincount(window[sel], minlength=3)[1:]
            out[y0:y1, x0:x1][sel] = 1 + int(np.argmax(votes))
    if b is not None and levels is not None:        # the belt wedges next to the boundary
        half = 0.5 * np.minimum(np.abs(levels[0] - b), np.abs(levels[1] - b))
        belt_like = near & (np.abs(roi[y0:y1, x0:x1].astype(np.float32) - b) < half)
        out[y0:y1, x0:x1][wedges(belt_like, out[y0:y1, x0:x1], refined[y0:y1, x0:x1])] = 0
        ts = np.arange(path.size, dtype=float)
        line = np.stack([xa + ts * dx / length - path * dy / length,
                         ya + ts * dy / length + path * dx / length], axis=1)
        out[y0:y1, x0:x1] = pieces_by_cut(out[y0:y1, x0:x1], line - [x0, y0])
    return out


def pieces_by_cut(parts: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Two touching lumps (``parts`` uint8 ∈ {0, 1, 2}) relabelled as the two pieces their
    boundary ``line`` ((M, 2) px, between the neck notches) cuts their joint outline into,
    once the belt wedges are out: beyond the notches a straight split goes astray (along the
    wedge a lump's edge may lie on the other's side of the line), connectivity does not. Each
    piece becomes the lump most of its pixels belong to; the line's own pixels keep their
    labels. Unchanged unless the cut leaves exactly two large pieces."""
    import cv2
    body = cv2.compare(parts, 0, cv2.CMP_GT)         # the lumps less the line's pixels
    cv2.polylines(body, [np.rint(line).astype(np.int32).reshape(-1, 1, 2)], False, 0, 1)
    # the labels alone and their areas by counting: ≈ 3× quicker than OpenCV's statistics
    # with 4-connectivity, the same labels; areas int32 as OpenCV's (the same sort order)
    n, lab = cv2.connectedComponents(body, connectivity=4)
    if n < 3:
        return parts
    area = np.bincount(lab.ravel(), minlength=n).astype(np.int32)
    order = np.argsort(-area[1:]) + 1
    if area[order[1]] < 0.1 * area[order[0]]:
        return parts
    votes = np.bincount((lab * 3 + parts).ravel(), minlength=3 * n).reshape(n, 3)  # per piece
    new = [1 + int(np.argmax(votes[comp, 1:])) for comp in order[:2]]
    if new[0] == new[1]:
        return parts
    out = parts.copy()
    for comp, label in zip(order[:2], new, strict=True):
        out[lab == comp] = label
    return out


def wedges(belt_like: np.ndarray, parts: np.ndarray, refined: np.ndarray) -> np.ndarray:
    """Of the belt-grey pixels ``belt_like`` (bool) inside two touching lumps' joint outline
    (``refined`` uint8, ``parts`` ∈ {0, 1, 2}), the patches that border both lumps and the
    belt outside (bool): a notch between two lumps is belt; a notch in one lump, which borders
    that lump only, is a vein. Worked out in the patches' box grown by a pixel."""
    import cv2
    belt = belt_like.astype(np.uint8)
    out = np.zeros(belt_like.shape, bool)
    x, y, w, h = cv2.boundingRect(belt)
    if w == 0:
        return out
    H, W = belt.shape
    box = np.s_[max(0, y - 1):min(H, y + h + 1), max(0, x - 1):min(W, x + w + 1)]
    belt, parts, refined = belt[box], parts[box], refined[box]
    n, lab = cv2.connectedComponents(belt, connectivity=8)
    at = cv2.findNonZero(belt).reshape(-1, 2)       # the patches' pixels only (sparse)
    rows, cols = at[:, 1], at[:, 0]
    label = lab[rows, cols]
    ok = np.ones(n, bool)
    ok[0] = False
    not_belt = cv2.compare(belt, 0, cv2.CMP_EQ)
    k = np.ones((3, 3), np.uint8)
    for region in (cv2.bitwise_and(cv2.compare(parts, 1, cv2.CMP_EQ), not_belt),
                   cv2.bitwise_and(cv2.compare(parts, 2, cv2.CMP_EQ), not_belt),
                   cv2.compare(refined, 0, cv2.CMP_EQ)):
        grown = cv2.dilate(region, k)
        ok &= np.bincount(label[grown[rows, cols] > 0], minlength=n) > 0
    out[box] = ok[lab]
    return out
