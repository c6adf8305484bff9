"""The lens's compiled Newton inverse (``undistort_kernel.c``), loaded through ctypes.

:func:`kinematics.camera.undistort` of a few dozen points is numpy's per-call overhead (≈ 35
ufunc calls per evaluation of the distortion, 4 evaluations); the kernel runs the same damped
Newton (:func:`kinematics.camera._newton`) point by point for lenses without thin prism or tilt,
and, from pixels (:meth:`kinematics.camera.Camera.normalized`), K's inverse and the valid-radius
test before it. It is built once per machine by gcc (:func:`calib.native.build_shared`, cached)
on first use; without gcc, or with ``SORTCAL_NO_JIT`` set, :func:`load` returns None and the
numpy path is used. Points the kernel marks not inverted go to the numpy path too (its radial
restart).

A call costs what ctypes costs: one block of numbers in and out (:meth:`Newton.__call__`), the
lens's parameters gathered once into a :class:`LensBlock` (the camera keeps it), its address
taken once.
"""
from __future__ import annotations

import ctypes
import functools
import os

import numpy as np

_SOURCE = os.path.join(os.path.dirname(__file__), "undistort_kernel.c")

# slots of the parameter block (undistort_kernel.c's enum: the same order)
P_PIXELS, P_FX, P_SKEW, P_CX, P_FY, P_CY, P_HAS_RADIUS, P_RADIUS, P_DISTORTED, P_RATIONAL, \
    P_HALVINGS, P_MAX_RESIDUAL, P_C = range(13)
NP = P_C + 8                      # + [k1, k2, p1, p2, k3, k4, k5, k6]
F_OK, F_NOT_INVERTED, F_OUTSIDE = 0.0, 1.0, 2.0     # the kernel's flag per point

_address = ctypes.addressof
_char_view = ctypes.c_char.from_buffer   # a writable array's first byte (≈ 1 µs; .ctypes ≈ 2–4)


class LensBlock:
    """The kernel's parameter block of one lens: [k1, k2, p1, p2, k3, k4, k5, k6] (plain
    numbers), the Newton's step halvings and residual limit, and for pixels K (rows of
    ``K_rows``) and the valid radius (None: none). Immutable once built; its address is taken
    once."""

    __slots__ = ("values", "address")

    def __init__(self, coefficients, rational: bool, distorted: bool, halvings: int,
                 max_residual: float, K_rows=None, valid_radius_px=None):
        p = np.zeros(NP)
        p[P_C:] = coefficients
        p[P_RATIONAL], p[P_DISTORTED] = bool(rational), bool(distorted)
        p[P_HALVINGS], p[P_MAX_RESIDUAL] = halvings, max_residual
        if K_rows is not None:
            p[P_PIXELS] = 1.0
            (p[P_FX], p[P_SKEW], p[P_CX]), (_, p[P_FY], p[P_CY]) = K_rows[0], K_rows[1]
            if valid_radius_px is not None:
                p[P_HAS_RADIUS], p[P_RADIUS] = 1.0, valid_radius_px
        self._hold(p)

    def _hold(self, p):
        p = np.array(p, dtype=float)            # its own read-only copy, whose address it keeps
        p.flags.writeable = False
        self.values = p
        self.address = p.ctypes.data

    @classmethod
    def _of_values(cls, values):
        block = cls.__new__(cls)
        block._hold(values)
        return block

    def __reduce__(self):
        """A copy or an unpickled block (a camera sent to another process) holds its own array
        and takes its own address: an address is never copied."""
        return LensBlock._of_values, (self.values.tolist(),)


class Newton:
    """``newton(a, b, lens, tol, max_iter)`` → (x, y, not inverted or None, xd, yd) of flat
    float arrays a, b: the distorted normalised points, or pixels when ``lens`` has K."""

    def __init__(self, lib_path: str):
        self.fn = ctypes.CDLL(lib_path).und_invert
        i64 = ctypes.c_int64
        self.fn.argtypes = [i64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, i64]
        self.fn.restype = i64

    def __call__(self, a, b, lens: LensBlock, tol: float, max_iter: int):
        n = a.size
        block = np.empty(5 * n)       # [a | b | x | y | flag], one buffer for the kernel
        block[:n] = a
        block[n:2 * n] = b
        n_bad = self.fn(n, _address(_char_view(block)), lens.address, tol, max_iter)
        bad = block[4 * n:] == F_NOT_INVERTED if n_bad else None
        return block[2 * n:3 * n], block[3 * n:4 * n], bad, block[:n], block[n:2 * n]


@functools.lru_cache(maxsize=1)
def load() -> Newton | None:
    """The kernel, or None when compiled code is unavailable (:func:`calib.native.load_built`;
    :func:`calib.native.build_shared` logs why once)."""
    from calib.native import load_built
    return load_built(_SOURCE, "undistort_kernel", Newton)
