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
import logging
import os

import numpy as np

from calib.native import build_shared, jit_disabled
from runtime.tracks import LAST_R, NO_ROWS

log = logging.getLogger(__name__)

# index names shared with tracker_kernel.c (its enums)
P_T, P_GMIN, P_GMAX, P_K, P_SIG2, P_SREL, P_TOL_ABS_H, P_TOL_ABS_R, P_TOL_REL_H, P_TOL_REL_R, \
    P_MID, P_HALF, P_SUPPRESS, NP = range(14)
Q_N, Q_M, Q_FRAME, Q_ENCODER, Q_MIN_HITS, Q_NC, Q_GATE_CONST, Q_NEXT_ID, Q_PAIR_CAP, \
    Q_PREPARED, Q_NPAIRS, Q_AMBIGUOUS, Q_NEW, Q_NCONF, Q_SUPPRESSED, Q_MISSED, NQ = range(17)
MISSED = 2                      # the kernel's mark in SEEN of a track that counted a miss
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
    """The kernel, or None when compiled code is unavailable (the numpy path is used; the
    reason is logged once)."""
    try:
        with open(_SOURCE) as fh:
            lib = build_shared(fh.read(), "tracker_kernel")
    except OSError as exc:
        log.warning("tracker kernel not built (%s): the tracker runs its numpy path", exc)
        return None
    if lib is None:
        if jit_disabled():
            log.info("SORTCAL_NO_JIT is set: the tracker runs its numpy path")
        else:
            log.warning("tracker kernel not built (gcc missing or the build failed): the "
                        "tracker runs its numpy path")
        return None
    try:
        return Kernel(lib)
    except OSError as exc:
        log.warning("tracker kernel not loadable (%s): the tracker runs its numpy path", exc)
        return None


class TrackerKernel:
    """The C binding of one :class:`runtime.tracker.BeltTracker`: the kernel's parameter
    arrays, its scratch buffers and the pointer table over the tracker's :class:`TrackTable`
    (rebuilt by :meth:`bind` whenever the table's arrays are reallocated)."""

    def __init__(self, kernel: Kernel, tracker):
        self.kernel, self.tracker = kernel, tracker
        c = tracker.cfg
        self.P = np.zeros(NP)
        self.P[[P_GMIN, P_GMAX, P_K, P_SIG2, P_SREL, P_TOL_ABS_H, P_TOL_ABS_R, P_TOL_REL_H,
                P_TOL_REL_R, P_MID, P_HALF, P_SUPPRESS]] = (
            c.gate_min_mm, c.gate_max_mm, c.k_sigma, tracker._sig2_const, c.scale_rel_sigma,
            c.height_abs_tol_mm, c.radius_abs_tol_mm, c.height_rel_tol, c.radius_rel_tol,
            tracker._mid, tracker._half, c.suppress_frac)
        self.Q = np.zeros(NQ, dtype=np.int64)
        self.Q[Q_MIN_HITS], self.Q[Q_NC] = c.min_hits, c.n_classes
        self.Q[Q_GATE_CONST] = int(tracker._gate_const)
        self._det_cap = self._pair_cap = 0
        self._zt = None
        self.bind()

    @classmethod
    def for_tracker(cls, tracker):
        """The binding, or None when the kernel cannot be built."""
        kernel = load()
        return None if kernel is None else cls(kernel, tracker)

    def set_min_hits(self, k: int) -> None:
        self.Q[Q_MIN_HITS] = k

    def bind(self, m: int = 64, pairs: int = 256):
        """(Re)allocate the buffers for ``m`` detections and ``pairs`` pairs and rebuild the
        pointer table (again after the track table grows)."""
        if m > self._det_cap:
            self._det_cap = max(m, 2 * self._det_cap)
            k = self._det_cap
            self.D = np.zeros((k, 4))
            self._cls, self.ccol, self._dcount, self._det = (np.zeros(k, dtype=np.int64)
                                                             for _ in range(4))
            self._assigned = np.zeros(k, dtype=np.uint8)
        if pairs > self._pair_cap:
            self._pair_cap = max(pairs, 2 * self._pair_cap)
            k = self._pair_cap
            self.ti, self.di = np.zeros(k, dtype=np.int64), np.zeros(k, dtype=np.int64)
            self.dp, self.g = np.zeros(k), np.zeros(k)
            self.Q[Q_PAIR_CAP] = k
        tb = self.tracker.tracks
        cap = tb.capacity
        if self._zt is None or len(self._seen) < cap:
            self._zt, self._seen = np.zeros(2 * cap), np.zeros(cap, dtype=np.uint8)
            self._conf_ids, self.B = np.zeros(cap, dtype=np.int64), np.zeros((cap, 6))
        self._table, self._ptr = self.kernel.pointer_table({
            "F": tb.floats, "I": tb.ints, "V": tb.votes, "P": self.P, "Q": self.Q, "D": self.D,
            "CLS": self._cls, "CCOL": self.ccol, "TI": self.ti, "DI": self.di,
            "DP": self.dp, "G": self.g, "DCOUNT": self._dcount, "DET": self._det,
            "CONF": self._conf_ids, "B": self.B, "ZT": self._zt, "SEEN": self._seen,
            "ASSIGNED": self._assigned})

    def update(self, xy_belt, height_mm, radius_mm, cls, T, encoder, frame):
        """One frame in C (the same stages as the tracker's numpy path); returns (det_track,
        confirmed ids, rows that counted a miss) and updates the tracker's table, counters and
        ``last_confirmed``."""
        tr = self.tracker
        tb = tr.tracks
        m, n = len(xy_belt), tb.size
        while tb.size + m > tb.capacity:        # room for every detection as a new track
            tr._grow()
        if m > self._det_cap:
            self.bind(m)
        D = self.D[:m]
        # copies into the kernel's buffers (any strides, scalars broadcast; the kernel turns
        # belt x into ξ)
        np.copyto(D[:, :2], xy_belt[:, :2])
        np.copyto(D[:, 2], height_mm)
        np.copyto(D[:, 3], radius_mm)
        np.copyto(self._cls[:m], cls)
        P, Q = self.P, self.Q
        P[P_T] = T
        Q[Q_N], Q[Q_M], Q[Q_FRAME], Q[Q_ENCODER] = n, m, frame, encoder
        Q[Q_NEXT_ID] = tr.next_id
        Q[Q_PREPARED] = 0
        self.kernel.gate(self._ptr)
        if Q[Q_NPAIRS] > self._pair_cap:        # more gated pairs than room: grow, gate again
            self.bind(m, int(Q[Q_NPAIRS]))
            self.kernel.gate(self._ptr)
        if Q[Q_AMBIGUOUS]:
            self._resolve(m)
        self.kernel.apply(self._ptr)
        new, nconf, suppressed, missed = Q[Q_NEW:].tolist()
        tb.size += new
        tr.next_id += new
        if suppressed:
            tr.stats["suppressed"] += suppressed
        confirmed = []
        if nconf:
            confirmed = self._conf_ids[:nconf].tolist()
            tr.last_confirmed = self.B[:nconf].copy()
        rows = np.flatnonzero(self._seen[:n] == MISSED) if missed else NO_ROWS
        return self._det[:m].copy(), confirmed, rows

    def _resolve(self, m):
        """An ambiguous frame: the tracker's own assignment over the kernel's gated pairs."""
        npairs = int(self.Q[Q_NPAIRS])
        ti, di = self.ti[:npairs].copy(), self.di[:npairs].copy()
        ti, di = self.tracker._resolve(ti, di, self.dp[:npairs], self.g[:npairs],
                                       self.tracker.tracks.floats[ti, LAST_R], self.D[di, 3],
                                       self.ccol[:m])
        self.ti[:len(ti)], self.di[:len(di)] = ti, di
        self.Q[Q_NPAIRS] = len(ti)
