"""The slip watch's compiled travel error (``slip_kernel.c``), loaded through ctypes.

:func:`runtime.slip.travel_error` of a dense frame (90 lumps × 60 detections, ~130 pairs) is
~25 numpy operations whose fixed cost dominates; the kernel does the same arithmetic in one call
on one block of numbers (the parameters, the lumps, the detections in; the result out), kept by
the module and grown as needed, its address taken once per growth. Built once per machine by gcc
(:func:`calib.native.load_built`, cached); without gcc, or with ``SORTCAL_NO_JIT`` set,
:func:`load` returns None and the numpy path is used, which gives the same results bit for bit
(tests compare both on random and recorded frames).
"""
from __future__ import annotations

import ctypes
import functools
import os

import numpy as np

from calib.native import load_built

_SOURCE = os.path.join(os.path.dirname(__file__), "slip_kernel.c")
NP = 12                          # the parameters at the block's head (slip_kernel.c's enum)


class TravelErrorKernel:
    """``kernel(pred_xy, moved, pred_hr, det_xy, det_hr, params)`` → (error, rows, samples),
    None (no measurement) or ``NotImplemented`` (an error not finite: the numpy path)."""

    def __init__(self, lib_path: str):
        self.fn = ctypes.CDLL(lib_path).slip_travel_error
        self.fn.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_long]
        self.fn.restype = ctypes.c_int
        self._block = np.empty(0)
        self._address = 0

    def _room(self, size: int) -> np.ndarray:
        if len(self._block) < size:
            self._block = np.empty(max(size, 2 * len(self._block)))
            self._address = self._block.ctypes.data
        return self._block

    def __call__(self, pred_xy, moved, pred_hr, det_xy, det_hr, params):
        n, m = len(pred_xy), len(det_xy)
        out = NP + 5 * n + 4 * m
        b = self._room(out + 3 + n + n * m)
        b[:NP] = params
        b[NP:NP + 2 * n] = pred_xy.reshape(-1)
        b[NP + 2 * n:NP + 3 * n] = moved
        b[NP + 3 * n:NP + 5 * n] = pred_hr.reshape(-1)
        b[NP + 5 * n:NP + 5 * n + 2 * m] = det_xy.reshape(-1)
        b[NP + 5 * n + 2 * m:out] = det_hr.reshape(-1)
        status = self.fn(self._address, n, m)
        if status < 0:
            return NotImplemented
        if status == 0:
            return None
        agree, s = int(b[out + 1]), int(b[out + 2])
        rows = b[out + 3:out + 3 + agree].astype(np.int64)
        return float(b[out]), rows, b[out + 3 + n:out + 3 + n + s].copy()


@functools.lru_cache(maxsize=1)
def load() -> TravelErrorKernel | None:
    """The kernel, or None when compiled code is unavailable (the numpy path is used)."""
    return load_built(_SOURCE, "slip_kernel", TravelErrorKernel)
