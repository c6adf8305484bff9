"""Figures of a lump's ROI evaluated at listed pixels only, not over its box: the fraction from
the belt's grey to the lump's (:class:`FractionAt`; one computed already:
:class:`FractionGiven`) and a separable blur of a mask
(:func:`blur_at`). For tests that need them at a few thousand pixels of a 0.1–0.7 Mpx box.
"""
from __future__ import annotations

import numpy as np


def _cell_weights(x: np.ndarray, n: int, scale: int):
    """For pixel coordinates ``x`` (int) along one axis of a grid of ``n`` cells of ``scale``
    px: the two cells either side of the pixel's centre and the second one's weight (float32),
    as OpenCV's bilinear upsampling has them (cell centres at (i + 0.5) × scale − 0.5 px; the
    edge cells' value beyond the first and last centre)."""
    src = (x + 0.5) / scale - 0.5
    i = np.floor(src).astype(np.int64)
    f = (src - i).astype(np.float32)
    f[(i < 0) | (i >= n - 1)] = 0.0
    i = np.clip(i, 0, n - 1)
    return i, np.minimum(i + 1, n - 1), f


class FractionAt:
    """The fraction (grey − belt) / (lump − belt) of the way from the belt's grey to the
    lump's of a full-resolution window ``grey`` (uint8) of an ROI that starts on a cell, the
    window from pixel ``origin`` (row, column) of it on — :func:`.veins._fraction_half`'s
    figure — at the pixels asked for only (:meth:`at`). ``belt``, ``lump``: greys on the grid
    of ``scale`` px cells; ``contrast``: the typical |lump − belt| (the mean over the cells
    where it is at least 1)."""

    def __init__(self, grey: np.ndarray, belt: np.ndarray, lump: np.ndarray, scale: int,
                 origin: tuple[int, int] = (0, 0)):
        import cv2
        self.grey, self.belt, self.lump = grey, belt, lump
        typical = cv2.absdiff(lump, belt)
        lump_cells = cv2.compare(typical, 1.0, cv2.CMP_GE)
        self.contrast = max(cv2.mean(typical, mask=lump_cells)[0], 1.0)
        h, w = grey.shape               # the cells and weights of each row and column, once
        self._rows = _cell_weights(np.arange(h) + origin[0], belt.shape[0], scale)
        self._cols = _cell_weights(np.arange(w) + origin[1], belt.shape[1], scale)

    def at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """The fraction (float32) at the window's pixels (``rows``, ``cols``)."""
        r0, r1, fy = (a[rows] for a in self._rows)
        c0, c1, fx = (a[cols] for a in self._cols)
        gx, gy = np.float32(1) - fx, np.float32(1) - fy
        b, lump = ((g[r0, c0] * gx + g[r0, c1] * fx) * gy + (g[r1, c0] * gx + g[r1, c1] * fx) * fy
                   for g in (self.belt, self.lump))
        contrast = lump - b
        return ((self.grey[rows, cols] - b) * contrast
                / np.maximum(contrast * contrast, np.float32(1.0)))


class FractionGiven:
    """A fraction already computed over a window (float32), with :class:`FractionAt`'s
    :meth:`at`."""

    def __init__(self, frac: np.ndarray):
        self.frac = frac

    def at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return self.frac[rows, cols]


def blur_at(mask01: np.ndarray, rows: np.ndarray, cols: np.ndarray, gu: np.ndarray,
            gv: np.ndarray) -> np.ndarray:
    """``mask01`` (uint8 0/1; 0 beyond the array) filtered with ``gu`` along u and ``gv``
    along v (float32 kernels of odd length, centred) at the pixels (``rows``, ``cols``) only:
    OpenCV's ``sepFilter2D`` with a constant 0 border there, to float32 rounding."""
    h, w = mask01.shape
    ru, rv = gu.size // 2, gv.size // 2
    y = rows[:, None] + np.arange(-rv, rv + 1)
    x = cols[:, None] + np.arange(-ru, ru + 1)
    yi, xi = np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)
    patch = mask01[yi[:, :, None], xi[:, None, :]]                 # (pixels, rows, columns)
    patch = patch * ((yi == y)[:, :, None] & (xi == x)[:, None, :])
    return (patch.astype(np.float32) @ gu) @ gv
