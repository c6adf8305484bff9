"""The dynamic programme of :func:`.pairs.contact_path`: the least-cost path down the rows of a
cost table, one column per row, moving at most ``k`` columns a row at ``bend`` per column.

Its rows are sequential (each needs the one before), so numpy runs a few ufunc calls per row
(≈ 85 rows a pair): the compiled kernel (``path_kernel.c``, built once per machine by gcc,
:func:`calib.native.build_shared`) does the same double arithmetic in the same order in one
call. Without gcc, or with ``SORTCAL_NO_JIT`` set, the numpy path is used: the same columns,
bit for bit (the tests run both).
"""
from __future__ import annotations

import ctypes
import functools
import os

import numpy as np

_SOURCE = os.path.join(os.path.dirname(__file__), "path_kernel.c")


def best_path(cost: np.ndarray, start: np.ndarray, k: int, bend: float) -> np.ndarray:
    """Columns (int64, one per row of ``cost`` (t, m) float64) of the path of least summed
    cost plus ``bend`` × |shift| per row, shifts of at most ``k`` columns, starting and ending
    on the ``start`` columns (bool (m,)); ties go to the first column, the first shift."""
    kernel = _kernel()
    if kernel is not None:
        path = kernel(cost, start, k, bend)
        if path is not None:
            return path
    return best_path_numpy(cost, start, k, bend)


def best_path_numpy(cost: np.ndarray, start: np.ndarray, k: int, bend: float) -> np.ndarray:
    """:func:`best_path` by numpy (three ufunc calls a row)."""
    t, m = cost.shape
    shifts = np.arange(-k, k + 1)
    pen = (bend * np.abs(shifts))[:, None]
    acc = np.full((t, m + 2 * k), np.inf)     # best cost up to each sample, padded
    acc[0, k:k + m] = np.where(start, cost[0], np.inf)
    # moved[i, s] = row i of acc shifted by shifts[s]: a view, so the loop is 3 ufunc calls
    # (sliding_window_view's view, built by strides: its checks cost a tenth of the loop)
    step_row, step_col = acc.strides
    moved = np.lib.stride_tricks.as_strided(acc, (t, 2 * k + 1, m),
                                            (step_row, step_col, step_col), writeable=False)
    cand = np.empty((2 * k + 1, m))
    rows = acc[:, k:k + m]
    for before, row, here in zip(moved[:-1], rows[1:], cost[1:], strict=True):
        np.add(before, pen, out=cand)
        np.minimum.reduce(cand, axis=0, out=row)
        row += here
    last = acc[-1, k:k + m]
    last[~start] = np.inf
    j = int(np.argmin(last))
    # the best predecessor of every sample, from the same sums the loop took the minimum of
    back = np.arange(m) + shifts[(moved[:-1] + pen).argmin(axis=1)]
    path = np.empty(t, np.int64)
    for i in range(t - 1, 0, -1):
        path[i] = j
        j = back[i - 1, j]
    path[0] = j
    return path


class _Kernel:
    """``kernel(cost, start, k, bend)`` → the path's columns, or None (the numpy path then)."""

    def __init__(self, lib_path: str):
        self.fn = ctypes.CDLL(lib_path).contact_dp
        i64, ptr = ctypes.c_int64, ctypes.c_void_p
        self.fn.argtypes = [ptr, ptr, i64, i64, i64, ptr, ptr, ptr, ptr]
        self.fn.restype = i64

    def __call__(self, cost, start, k, bend):
        cost = np.ascontiguousarray(cost, dtype=np.float64)
        t, m = cost.shape
        start = np.ascontiguousarray(start, dtype=np.uint8)
        pen = np.ascontiguousarray(bend * np.abs(np.arange(-k, k + 1)), dtype=np.float64)
        acc = np.empty(t * (m + 2 * k))
        back = np.empty(max(t - 1, 1) * m, np.int64)
        path = np.empty(t, np.int64)
        if self.fn(cost.ctypes.data, start.ctypes.data, t, m, k, pen.ctypes.data,
                   acc.ctypes.data, back.ctypes.data, path.ctypes.data):
            return None
        return path


@functools.lru_cache(maxsize=1)
def _kernel() -> _Kernel | None:
    """The kernel, or None when compiled code is unavailable (:func:`calib.native.load_built`;
    :func:`calib.native.build_shared` logs why once)."""
    from calib.native import load_built
    return load_built(_SOURCE, "path_kernel", _Kernel)
