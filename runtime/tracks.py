"""The tracker's track table: one row per live track, named columns, three numpy arrays.

The arrays are what the compiled kernel (:mod:`runtime.native`, ``tracker_kernel.c``) works on,
so their layout is fixed: ``floats`` (capacity, 9) float64, ``ints`` (capacity, 7) int64 and
``votes`` (capacity, n_classes + 1) int32, row-major; rows ``0 … size − 1`` are live, in order
of creation (ids ascending). Positions are *material* coordinates: ξ = x_belt − T with T the
tracker's cumulative belt travel, so they do not change while the belt moves.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLOAT_COLUMNS = ("sum_xi", "sum_y", "sum_h", "sum_r",       # sums over the sightings (fusion)
                 "last_xi", "last_y", "last_h", "last_r",   # the last sighting
                 "last_travel")                             # T at the last sighting
INT_COLUMNS = ("id", "hits", "confirmed", "first_frame", "misses", "last_frame", "last_encoder")

# column indices (the same order as the enums of tracker_kernel.c)
SUM_XI, SUM_Y, SUM_H, SUM_R, LAST_XI, LAST_Y, LAST_H, LAST_R, LAST_TRAVEL = range(len(FLOAT_COLUMNS))
ID, HITS, CONFIRMED, FIRST_FRAME, MISSES, LAST_FRAME, LAST_ENCODER = range(len(INT_COLUMNS))


class TrackTable:
    """Live tracks. ``floats[:, SUM_XI]`` etc. by index in the hot paths; :meth:`column` by
    name elsewhere. The last column of ``votes`` counts sightings of unknown class."""

    def __init__(self, n_classes: int, capacity: int = 64):
        self.n_classes = int(n_classes)
        self.floats = np.zeros((capacity, len(FLOAT_COLUMNS)))
        self.ints = np.zeros((capacity, len(INT_COLUMNS)), dtype=np.int64)
        self.votes = np.zeros((capacity, self.n_classes + 1), dtype=np.int32)
        self.size = 0

    @property
    def capacity(self) -> int:
        return len(self.floats)

    def column(self, name: str) -> np.ndarray:
        """The live rows of a named column (a view)."""
        if name in FLOAT_COLUMNS:
            return self.floats[:self.size, FLOAT_COLUMNS.index(name)]
        return self.ints[:self.size, INT_COLUMNS.index(name)]

    def grow(self) -> None:
        """Double the capacity (the arrays are replaced: rebind the kernel afterwards)."""
        cap = 2 * self.capacity
        for name in ("floats", "ints", "votes"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
            new[:len(old)] = old
            setattr(self, name, new)

    def classes(self, rows) -> np.ndarray:
        """Majority class code of ``rows`` (−1 when only unknown codes were seen)."""
        votes = self.votes[rows, :-1]
        return np.where(votes.any(1), votes.argmax(1), -1)

    def keep(self, drop: np.ndarray) -> None:
        """Remove the live rows flagged in ``drop`` (n,), keeping the others in order."""
        n = self.size
        rows = drop.nonzero()[0]
        k = n - len(rows)
        if len(rows) and rows[-1] == len(rows) - 1:   # the oldest rows (usual case): shift down
            j = len(rows)
            self.floats[:k] = self.floats[j:n]        # numpy copies overlapping ranges correctly
            self.ints[:k] = self.ints[j:n]
            self.votes[:k] = self.votes[j:n]
        elif len(rows):
            keep = ~drop
            self.floats[:k] = self.floats[:n][keep]
            self.ints[:k] = self.ints[:n][keep]
            self.votes[:k] = self.votes[:n][keep]
        self.size = k

    def take(self, rows):
        """Copies of ``rows`` (floats, ints, votes), e.g. to park them."""
        return self.floats[rows].copy(), self.ints[rows].copy(), self.votes[rows].copy()

    def insert(self, floats, ints, votes) -> bool:
        """Put rows back at their id-order place (ids ascending stays true); True when the
        arrays were reallocated."""
        grew = False
        k = len(ints)
        while self.size + k > self.capacity:
            self.grow()
            grew = True
        n = self.size
        F = np.concatenate([self.floats[:n], floats])
        Iv = np.concatenate([self.ints[:n], ints])
        V = np.concatenate([self.votes[:n], votes])
        order = np.argsort(Iv[:, ID], kind="stable")
        self.floats[:n + k], self.ints[:n + k], self.votes[:n + k] = F[order], Iv[order], V[order]
        self.size = n + k
        return grew


class RetiredBatch:
    """Lumps that left the field in one frame, as arrays; iterating yields :class:`Retired`."""

    __slots__ = ("ids", "frame", "encoder", "x", "y", "h", "r", "hits", "votes", "travel")

    def __init__(self, ids, frame, encoder, x, y, h, r, hits, votes, travel):
        self.ids, self.frame, self.encoder, self.x, self.y, self.h = ids, frame, encoder, x, y, h
        self.r, self.hits, self.votes, self.travel = r, hits, votes, travel

    def __len__(self):
        return len(self.ids)

    def __iter__(self):
        if not len(self.ids):
            return iter(())
        votes = self.votes[:, :-1]                    # the last column counts unknown classes
        cls = np.where(votes.any(1), votes.argmax(1), -1)
        cols = (self.ids, self.frame, self.encoder, self.x, self.y, self.h, self.r, self.hits, cls)
        return iter([Retired(*vals, True, t) for vals, t in
                     zip(zip(*(c.tolist() for c in cols), strict=False), self.travel.tolist(), strict=False)])


@dataclass(slots=True)
class Retired:
    """A lump that left the field: fused belt position (mm) at ``encoder`` (its last sighting)."""

    id: int
    frame: int
    encoder: int
    x_belt_mm: float
    y_belt_mm: float
    height_mm: float
    radius_mm: float
    sightings: int
    cls: int
    confirmed: bool
    travel_mm: float = 0.0      # the tracker's cumulative travel at ``encoder``


EMPTY_BATCH = RetiredBatch(*(np.empty(0),) * 8, np.empty((0, 1)), np.empty(0))
NO_ROWS = np.empty(0, dtype=np.int64)       # no table rows (read only)
NO_ROWS.flags.writeable = False
