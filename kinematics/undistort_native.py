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


@functools.lru_cache(maxsize=1)
def load():
    """The kernel's ``und_newton`` function, or None when compiled code is unavailable
    (:func:`calib.native.build_shared` logs why once)."""
    from calib.native import build_shared
    try:
        with open(_SOURCE) as fh:
            lib = build_shared(fh.read(), "undistort_kernel")
        fn = None if lib is None else ctypes.CDLL(lib).und_newton
    except OSError:
        return None
    if fn is not None:
        i64, ptr = ctypes.c_int64, ctypes.c_void_p
        fn.argtypes = [i64, ptr, ptr, ptr, i64, ctypes.c_double, i64, i64, ctypes.c_double,
                       ptr, ptr, ptr]
        fn.restype = None
    return fn


def newton(fn, xd, yd, coefficients, rational: bool, tol: float, max_iter: int, halvings: int,
           max_residual: float):
    """(x, y, not inverted) of flat float arrays xd, yd: the kernel ``fn`` (:func:`load`) over
    ``coefficients`` [k1, k2, p1, p2, k3, k4, k5, k6]."""
    xd, yd = np.ascontiguousarray(xd, dtype=float), np.ascontiguousarray(yd, dtype=float)
    c = np.array(coefficients, dtype=float)
    x, y, bad = np.empty_like(xd), np.empty_like(xd), np.empty(xd.shape, dtype=np.uint8)
    fn(xd.size, xd.ctypes.data, yd.ctypes.data, c.ctypes.data, int(rational), tol, max_iter,
       halvings, max_residual, x.ctypes.data, y.ctypes.data, bad.ctypes.data)
    return x, y, bad.view(bool)
