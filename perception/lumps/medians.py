"""Exact quick replacements for NumPy's median, percentile and median of absolute deviations,
and OpenCV's 5 × 5 median filter, on the small samples the detector takes (the same figures).
"""
from __future__ import annotations

import numpy as np



def _mad_of_whole_numbers(values: np.ndarray) -> np.float32:
    """``np.median(np.abs(x - np.median(x)))`` of ``x = values.astype(np.float32)`` for
    whole numbers in −255…255 (grey differences), exactly, from two histograms instead of two
    sorts: a median is the middle value or the mean of the two middle ones, so doubled it is
    a whole number."""
    v = values.astype(np.int32).ravel() + 255
    middle = ((v.size - 1) // 2, v.size // 2)
    lo, hi = _ranked(np.bincount(v, minlength=511), middle)
    lo2, hi2 = _ranked(np.bincount(np.abs(2 * v - (lo + hi))), middle)  # 2 |x − median|
    return np.float32((lo2 + hi2) / 4.0)


def _ranked(counts: np.ndarray, ranks: tuple[int, int]) -> tuple[int, int]:
    """The values of the given ranks (0 = smallest) of a sample given by its ``counts``
    per whole value 0, 1, …"""
    cum = np.cumsum(counts)
    return tuple(int(np.searchsorted(cum, r, side="right")) for r in ranks)


def median_5x5(image: np.ndarray, least_width: int = 80) -> np.ndarray:
    """``cv2.medianBlur(image, 5)`` of a uint8 image, with the longer side along the rows
    and at least ``least_width`` columns (the border replicated): OpenCV's 5 × 5 median of
    uint8 takes ≈ 20× longer per pixel on images less than about 70 px wide. The same
    figures: the window is square and the filter replicates the border itself."""
    import cv2
    if image.shape[0] > image.shape[1]:
        return median_5x5(np.ascontiguousarray(image.T), least_width).T
    w = image.shape[1]
    if w >= least_width:
        return cv2.medianBlur(image, 5)
    wide = cv2.copyMakeBorder(image, 0, 0, 0, least_width - w, cv2.BORDER_REPLICATE)
    return cv2.medianBlur(wide, 5)[:, :w]


def _percentile_linear(values: np.ndarray, q: float) -> float:
    """``float(np.percentile(values, q))`` (linear interpolation, float32 ``values``), the
    same arithmetic from one partial sort without np.percentile's general machinery."""
    flat = values.ravel()
    at = (flat.size - 1) * (q / 100)
    if at >= flat.size - 1:
        return float(flat.max())
    lo = int(np.floor(at))
    part = np.partition(flat, (lo, lo + 1))
    a, b, t = part[lo], part[lo + 1], float(at - lo)
    return float(b - (b - a) * (1 - t)) if t >= 0.5 else float(a + (b - a) * t)


def _median_of_whole_numbers(values: np.ndarray) -> float:
    """``float(np.median(values))`` for whole-numbered values (greys as floats): the middle
    one, or the two middle ones' mean (exact for whole numbers), from one partial sort and
    without np.median's general machinery (a third of the contact path's time)."""
    flat = values.ravel()
    k = flat.size // 2
    if flat.size % 2:
        return float(np.partition(flat, k)[k])
    part = np.partition(flat, (k - 1, k))
    return (float(part[k - 1]) + float(part[k])) / 2.0


def median_of_columns(values: np.ndarray) -> np.ndarray:
    """``np.median(values, axis=0)`` of a 2-D float array without NaNs (one per column), the
    same figures: the middle value, or the two middle ones' mean in the array's own type (as
    NumPy's mean of them), from one partial sort along the contiguous rows of the transpose
    (NumPy's median along axis 0 of a tall, narrow array takes several times longer)."""
    rows = np.ascontiguousarray(values.T)
    k = rows.shape[1] // 2
    if rows.shape[1] % 2:
        return np.partition(rows, k, axis=1)[:, k]
    part = np.partition(rows, (k - 1, k), axis=1)
    return (part[:, k - 1] + part[:, k]) / values.dtype.type(2)
