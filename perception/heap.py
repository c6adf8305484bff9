"""Keep freed memory in the process for reuse, instead of handing it back to the OS each frame.

The detector allocates and frees arrays of 0.1–5 MB (the coarse grid, each lump's ROI) many
times per frame. With glibc's default settings, freed memory at the top of the heap is given
back to the kernel and the next frame's arrays fault their pages in again, zero-filled: on a
2592×2048 frame that cost 10–20 ms of CPU time (about a third of the frame; more when other
processes compete for memory bandwidth), for no change in any result.

:func:`retain_freed_memory` raises glibc's thresholds once per process: blocks below
``MMAP_BYTES`` come from the heap (not a fresh mapping each time) and up to ``TRIM_BYTES`` of
free heap stay mapped. The process then keeps at most that much memory it no longer uses. A
no-op on other C libraries (macOS, Windows, musl).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3      # glibc's mallopt parameters (malloc.h)
MMAP_BYTES = 32 << 20        # glibc's largest allowed mmap threshold on 64-bit systems
TRIM_BYTES = 256 << 20

_done: bool | None = None


def retain_freed_memory() -> bool:
    """Apply the thresholds (once per process); True if glibc accepted them."""
    global _done
    if _done is None:
        _done = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            return False
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(
            mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
        log.debug("glibc heap thresholds %s", "set" if _done else "refused")
    return _done
