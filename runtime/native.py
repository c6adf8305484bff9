"""The belt tracker's compiled kernel (``tracker_kernel.c``), loaded through ctypes.

A frame of the tracker is ~70 small numpy operations whose fixed cost (not the arithmetic)
dominates; the kernel does the gate, fusion, miss counting, confirmation, suppression and
new tracks in two C calls on the tracker's own numpy tables. It is built once per machine by
gcc (:func:`calib.native.build_shared`, cached) on first use; without gcc, or with
``SORTCAL_NO_JIT`` set, :func:`load` returns None and the tracker keeps its numpy path, which
gives the same results bit for bit (tests run whole streams through both).
"""
from __future__ import annotations

import ctypes
import functools
import os

from calib.native import build_shared

# index names shared with tracker_kernel.c (its enums)
P_T, P_GMIN, P_GMAX, P_K, P_SIG2, P_SREL, P_TOL_ABS_H, P_TOL_ABS_R, P_TOL_REL_H, P_TOL_REL_R, \
    P_MID, P_HALF, P_SUPPRESS, NP = range(14)
Q_N, Q_M, Q_FRAME, Q_ENCODER, Q_MIN_HITS, Q_NC, Q_GATE_CONST, Q_NEXT_ID, Q_PAIR_CAP, \
    Q_PREPARED, Q_NPAIRS, Q_AMBIGUOUS, Q_NEW, Q_NCONF, Q_SUPPRESSED, NQ = range(16)
# the pointer table both entry points take, in slot order
SLOTS = ("F", "I", "V", "P", "Q", "D", "CLS", "CCOL", "TI", "DI", "DP", "G", "DCOUNT", "DET",
         "CONF", "B", "ZT", "SEEN", "ASSIGNED")

_SOURCE = os.path.join(os.path.dirname(__file__), "tracker_kernel.c")


class Kernel:
    """The two entry points; each takes one argument, a table of pointers (:data:`SLOTS`)."""

    def __init__(self, lib_path: str):
        self.lib = ctypes.CDLL(lib_path)
        self.gate, self.apply = self.lib.trk_gate, self.lib.trk_apply
        for fn in (self.gate, self.apply):
            fn.argtypes = [ctypes.c_void_p]
            fn.restype = None

    @staticmethod
    def pointer_table(arrays: dict):
        """A ctypes array of the arrays' data pointers in :data:`SLOTS` order (the arrays must
        stay alive and unmoved while the table is used)."""
        table = (ctypes.c_void_p * len(SLOTS))(*(arrays[k].ctypes.data for k in SLOTS))
        return table, ctypes.addressof(table)


@functools.lru_cache(maxsize=1)
def load() -> Kernel | None:
    """The kernel, or None when compiled code is unavailable (the numpy path is used)."""
    try:
        with open(_SOURCE) as fh:
            lib = build_shared(fh.read(), "tracker_kernel")
        return None if lib is None else Kernel(lib)
    except OSError:
        return None
