"""Measurement: centroid (the cut's pixel moments; its blurred edge's added for the whole
frame by :mod:`.membership`), area, border flag, outline and features of each refined lump
(:func:`measure_parts`), the features of a region (:func:`region_features`), and of a region
given as a mask (:func:`region_measure`, for training data).
"""
from __future__ import annotations

import numpy as np

from perception.background import BeltBackground
from perception.lumps.records import Coarse, DetectorSettings, Group, Lump


def region_features(roi: np.ndarray, interior: np.ndarray, belt: float, light: float
                    ) -> np.ndarray:
    """:data:`FEATURE_NAMES` of the pixels of ``roi`` (h, w) uint8 where ``interior`` (h, w)
    uint8 is non-zero; ``belt`` = the belt's grey there, ``light`` = factor that takes the
    light out (median belt grey / ``belt``). float64 (6,)."""
    import cv2
    h = roi.shape[0]
    count = cv2.countNonZero(interior)
    n = max(count, 1)
    inside = cv2.copyTo(roi, interior)               # the interior's greys, 0 elsewhere
    mean, std = _mean_std(inside, count)
    # vertical neighbour differences on every other row pair (half the pairs, half the cost)
    diff = cv2.absdiff(roi[1::2][: h // 2], roi[0::2][: h // 2])
    fine = float(cv2.mean(diff, mask=interior[0::2][: h // 2])[0])
    spread = 3.0 * max(std, 1.0)
    bright = cv2.countNonZero(cv2.compare(inside, mean + spread, cv2.CMP_GT)) / n   # (> 0)
    low = mean - spread         # below it: the interior's darker pixels and, if > 0, the rest
    dark = (cv2.countNonZero(cv2.compare(inside, low, cv2.CMP_LT)) - (inside.size - count)
            if low > 0 else 0) / n
    contrast = max(abs(belt - mean) / max(belt, 1.0), 1e-3)
    return np.array([mean * light, np.log(contrast), std * light, fine * light, bright, dark])


def _mean_std(inside: np.ndarray, count: int) -> tuple[float, float]:
    """``cv2.meanStdDev(roi, mask=interior)`` from ``inside`` (uint8: the greys under the
    mask, 0 elsewhere) and ``count`` (its pixels): the same whole-number sums (OpenCV's sums
    come as floats within 1e-4 of them, so rounded), times 1 / count as OpenCV
    takes them, from two vectorised passes (OpenCV's masked statistics are ≈ 3× slower)."""
    import cv2
    scale = 1.0 / count if count else 0.0
    mean = float(round(cv2.sumElems(inside)[0])) * scale
    squares = float(round(cv2.norm(inside, cv2.NORM_L2SQR)))
    return mean, float(np.sqrt(max(squares * scale - mean * mean, 0.0)))


def measure_parts(group: Group, coarse: Coarse, s: DetectorSettings, image_shape,
                  belt_median: float) -> list[Lump]:
    """Centroid, area, border flag, outline and features of each lump of a refined group."""
    import cv2
    H, W = image_shape
    X0, Y0 = group.origin
    m = s.border_margin_px
    out = []
    for p in range(1, group.n_parts + 1):
        part = group.refined if group.parts is None else cv2.compare(group.parts, p, cv2.CMP_EQ)
        # (traced over the whole ROI: quicker than finding a pair's lump's box first)
        contours = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
        if not contours:
            continue
        x, y, w, h = cv2.boundingRect(np.concatenate(contours))   # = the part's pixels' box
        # the rest in that box, from an even row of the ROI on (and one row below it), so
        # that the row pairs of the features' fine texture stay those of the whole ROI
        top = y - y % 2
        box = np.s_[top:min(part.shape[0], y + h + 1), x:x + w]
        part = part[box]
        m00, m10, m01 = first_moments(part)   # of 0/255: 255 × the binary moments
        area = m00 / 255.0
        if area < s.min_area_px:
            continue
        u, v = m10 / m00 + X0 + x, m01 / m00 + Y0 + top
        outline = max(contours, key=len).reshape(-1, 2) + [X0, Y0]
        x, y = x + X0, y + Y0
        border = x <= m or y <= m or x + w - 1 >= W - 1 - m or y + h - 1 >= H - 1 - m
        interior = cv2.bitwise_and(group.core[box], part)
        if cv2.countNonZero(interior) < 16:
            interior = part
        i = min(coarse.belt.shape[0] - 1, int(v // s.scale))
        j = min(coarse.belt.shape[1] - 1, int(u // s.scale))
        belt = float(coarse.belt[i, j])
        feats = region_features(group.roi[box], interior, belt, belt_median / max(belt, 1.0))
        out.append(Lump(u, v, float(area), float(np.sqrt(area / np.pi)), bool(border),
                        (int(x), int(y), int(w), int(h)), feats, outline.astype(np.int32)))
    return out


def first_moments(image: np.ndarray) -> tuple[float, float, float]:
    """``cv2.moments(image)``'s m00, m10, m01 of a uint8 image, from its column and row sums
    (whole numbers, so the same figures; ≈ 3× quicker than all the moments)."""
    import cv2
    cols = cv2.reduce(image, 0, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel().astype(np.int64)
    rows = cv2.reduce(image, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel().astype(np.int64)
    return (float(cols.sum()), float(cols @ np.arange(cols.size)),
            float(rows @ np.arange(rows.size)))


def region_measure(image: np.ndarray, region: np.ndarray, origin: tuple[int, int],
                   background: BeltBackground, s: DetectorSettings | None = None
                   ) -> tuple[float, float, float, np.ndarray] | None:
    """Centroid, area and :data:`FEATURE_NAMES` of a region given as a mask (labelled training
    data, or any region offered to a classifier): ``region`` (h, w) uint8 is non-zero on the
    region, its top-left pixel at ``origin`` (x0, y0) of ``image``; ``background`` the belt
    model of the image. The same features as :func:`detect_lumps` gives (interior
    ``feature_inset_px`` inside the outline; the whole region if that leaves < 16 pixels).
    Returns (u, v, area_px, features) or None for an empty region."""
    import cv2
    s = s or DetectorSettings()
    x0, y0 = origin
    h, w = region.shape
    roi = image[y0:y0 + h, x0:x0 + w]
    mom = cv2.moments(region, binaryImage=True)
    if mom["m00"] <= 0:
        return None
    u, v = mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0
    k = 2 * s.feature_inset_px + 1
    interior = cv2.erode(region, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    if cv2.countNonZero(interior) < 16:
        interior = region
    i = min(background.mean.shape[0] - 1, int(v // background.scale))
    j = min(background.mean.shape[1] - 1, int(u // background.scale))
    belt = float(background.mean[i, j])
    belt_median = float(np.median(background.mean[::4, ::4]))
    feats = region_features(roi, interior, belt, belt_median / max(belt, 1.0))
    return u, v, float(mom["m00"]), feats
