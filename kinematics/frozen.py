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


def readonly(value, dtype=float) -> np.ndarray:
    """A read-only copy of ``value`` as an array of ``dtype`` (never a view of the caller's
    array, so editing the caller's array leaves the model as it was)."""
    array = np.array(value, dtype=dtype)
    array.setflags(write=False)
    return array
