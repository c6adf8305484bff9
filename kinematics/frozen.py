"""Read-only arrays for the immutable models (pinocchio's rule: the model is immutable, only its
workspace changes).

A model that keeps data derived from its arrays (the camera's lens coefficients and kernel
block, a session's touch groups, the runtime's scalar copies of a geometry) would go stale if
an array were edited in place; a read-only copy makes that edit raise ``ValueError:
assignment destination is read-only`` instead. A changed model is a new model
(``Camera.moved``, ``DeltaGeometry.replace``, ``dataclasses.replace``).
"""
from __future__ import annotations

import numpy as np


def frozen(*arrays: np.ndarray):
    """The arrays (just made by the caller, shared by nobody yet) made read-only in place:
    what a cache hands out (``functools.lru_cache`` of an array) must not be edited by the
    first caller under the next one. One array in, one out; several in, a tuple."""
    for array in arrays:
        array.setflags(write=False)
    return arrays[0] if len(arrays) == 1 else arrays


def readonly(value, dtype=float) -> np.ndarray:
    """A read-only copy of ``value`` as an array of ``dtype`` (never a view of the caller's
    array, so editing the caller's array leaves the model as it was)."""
    array = np.array(value, dtype=dtype)
    array.setflags(write=False)
    return array
