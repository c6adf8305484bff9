"""The lens's compiled Newton inverse (``undistort_kernel.c``), loaded through ctypes.

:func:`kinematics.camera.undistort` of a few dozen points is numpy's per-call overhead (≈ 35
ufunc calls per evaluation of the distortion, 4 evaluations); the kernel runs the same damped
Newton (:func:`kinematics.camera._newton`) point by point for lenses without thin prism or tilt.
It is built once per machine by gcc (:func:`calib.native.build_shared`, cached) on first use;
without gcc, or with ``SORTCAL_NO_JIT`` set, :func:`load` returns None and the numpy path is
used. Points the kernel marks not inverted go to the numpy path too (its radial restart).
"""
from __future__ import annotations

import ctypes
import functools
import os

import numpy as np

_SOURCE = os.path.join(os.path.dirname(__file__), "undistort_kernel.c")


class Newton:
    """``newton(xd, yd, coefficients, rational, tol, max_iter, halvings, max_residual)`` →
    (x, y, not inverted) of flat float arrays, over [k1, k2, p1, p2, k3, k4, k5, k6]."""

    def __init__(self, lib_path: str):
        self.fn = ctypes.CDLL(lib_path).und_newton
        i64, ptr = ctypes.c_int64, ctypes.c_void_p
        self.fn.argtypes = [i64, ptr, ptr, i64, ctypes.c_double, i64, i64, ctypes.c_double,
                            ptr, ptr]
        self.fn.restype = None

    def __call__(self, xd, yd, coefficients, rational: bool, tol: float, max_iter: int,
                 halvings: int, max_residual: float):
        n = xd.size
        # one input block [xd | yd | coefficients], one output block [x | y]
        block = np.empty(2 * n + 8)
        block[:n], block[n:2 * n], block[2 * n:] = xd, yd, coefficients
        out, bad = np.empty(2 * n), np.empty(n, dtype=np.uint8)
        self.fn(n, block.ctypes.data, block.ctypes.data + 16 * n, rational, tol, max_iter,
                halvings, max_residual, out.ctypes.data, bad.ctypes.data)
        return out[:n], out[n:], bad.view(bool)


@functools.lru_cache(maxsize=1)
def load() -> Newton | None:
    """The kernel, or None when compiled code is unavailable (:func:`calib.native.build_shared`
    logs why once)."""
    from calib.native import build_shared
    try:
        with open(_SOURCE) as fh:
            lib = build_shared(fh.read(), "undistort_kernel")
        return None if lib is None else Newton(lib)
    except OSError:
        return None
