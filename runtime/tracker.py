"""Our belt tracker: one target per physical lump across frames.

Works on detections already in belt coordinates (mm, on the plane at each lump's height) at the
frame's encoder reading. Each known lump is predicted along the calibrated belt direction X_C
by the encoder travel since its last sighting (with wrap, stops and reversals, because the
prediction is the travel itself, not a speed). Detections are gated by position (a gate from
the calibration's uncertainty, the encoder jitter and the travel since the last sighting, never
below ``gate_min_mm``) and by radius and height, then assigned one-to-one by minimum cost
(Hungarian, scipy's ``linear_sum_assignment``, imported when the tracker is built; a greedy
fallback without scipy) when a frame is ambiguous. Repeated sightings are fused: the fused
position is the mean of the sightings in material coordinates ξ = x_belt − T (T = cumulative
travel), which do not change as the belt moves. A lump becomes a target after ``min_hits``
sightings; an unassigned detection closer than ``suppress_frac`` × radius to a confirmed lump's
centre is dropped (two lumps cannot share that space) instead of starting a second track.

State is bounded: tracks retire when they leave the field (downstream or far upstream),
tentative tracks die after ``tentative_max_misses`` frames in which they should have been seen,
and ``max_tracks`` caps the table. Confirmed tracks retired downstream are *parked* for
``park_mm`` more of belt travel: when the belt runs backwards and brings one back, it returns
to the table under its own id (reversals of any length up to ``park_mm`` make no duplicates).

The per-frame work runs in C (:mod:`runtime.native`) when it can be built, else in numpy
(:meth:`BeltTracker._update_numpy`, the reference); both give the same tables bit for bit.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from runtime import native as nv
from runtime.tracker_config import TrackerConfig
from runtime.tracks import (CONFIRMED, EMPTY_BATCH, FIRST_FRAME, HITS, ID, LAST_ENCODER,
                            LAST_FRAME, LAST_H, LAST_R,
                            LAST_TRAVEL, LAST_XI, LAST_Y, MISSES, NO_ROWS, SUM_H, SUM_R, SUM_XI, SUM_Y,
                            RetiredBatch, TrackTable)

log = logging.getLogger(__name__)

PARK_BATCH_MM = 500.0      # parked tracks are forgotten in batches of this much belt travel


class BeltTracker:
    """One track per physical lump; ``update(...)`` once per frame (in encoder order or not).

    ``field_x_mm``: (x_lo, x_hi) of the image's footprint on the belt (mm, belt frame, its outer
    extent). A track not seen in a frame counts a miss when it should have been seen: when
    ``x_lo + r + m ≤ x ≤ x_hi − r − m`` (``m`` = ``edge_margin_mm``, for the prediction's error)
    and, with ``in_view``, when ``in_view(x, y, h, r + m)`` (arrays of the tracks concerned, belt
    mm at this frame, last height and radius) says it would have been wholly in view — e.g.
    :meth:`runtime.pipeline.Sorter.wholly_in_view`, the sorter's own sieve on the predicted
    pixel: a tall lump, or one where a tilted camera's trapezoid footprint is shorter, is cut by
    the image's edge inside the outer extent. Without ``in_view`` (no camera) the extent alone
    decides. ``backend``: "c" (the compiled
    kernel of :mod:`runtime.native`; RuntimeError when it cannot be built), "numpy", or "auto"
    (C when available); both give the same results bit for bit, C ≈ 2× faster per frame.
    The kernel copies the settings of ``config`` at construction (:meth:`set_min_hits` changes
    the one setting that may change live).
    """

    def __init__(self, f_mm_per_count: float, field_x_mm, config: TrackerConfig | None = None,
                 bits: int = 32, signed: bool = False, record: bool = False,
                 backend: str = "auto", in_view=None):
        if backend not in ("auto", "c", "numpy"):
            raise ValueError("backend must be 'auto', 'c' or 'numpy'")
        self.cfg = config or TrackerConfig()
        self.f, self.bits, self.signed = float(f_mm_per_count), int(bits), bool(signed)
        self.x_lo, self.x_hi = (float(v) for v in field_x_mm)
        self.tracks = TrackTable(self.cfg.n_classes)
        self.next_id = 0
        self.T = 0.0                 # cumulative belt travel (mm) since the first frame
        self._modulus = 1 << self.bits
        self._enc_half = self._modulus >> 1
        self.last_encoder = None
        self._jump_mm = 0.0          # a counter jump the next frame's travel leaves out
        self.record = record
        self.in_view = in_view
        self.last_retired = (np.empty(0),) * 4
        self.last_confirmed = np.empty((0, 6))   # block of the last frame's confirmations
        self.members: dict[int, list] = {}   # track id → detection keys (only with record)
        self._derived_constants()
        self.stats = {"suppressed": 0, "ambiguous_frames": 0, "capped": 0, "tentative_dropped": 0,
                      "retracted": 0, "parked": 0, "returned": 0, "out_of_view": 0}
        self.last_retracted: list = []
        self.last_missed = 0                     # tracks that counted a miss in the last frame
        self.last_returned: list = []            # ids brought back by a reversal this frame
        self._parked = None                      # (floats, ints, votes) of parked tracks
        self._assign = _assignment_solver()
        self.kernel = None
        if backend != "numpy":
            self.kernel = nv.TrackerKernel.for_tracker(self)
            if self.kernel is None and backend == "c":
                raise RuntimeError("the tracker kernel could not be built (gcc missing or "
                                   "SORTCAL_NO_JIT set)")
        self.backend = "numpy" if self.kernel is None else "c"

    def _derived_constants(self):
        c = self.cfg
        self._sig2_const = 2 * c.sigma_det_mm ** 2 + 2 * c.jitter_mm ** 2
        # travel since a track's last sighting is bounded by the retirement window (it is
        # travel, not time: a stopped belt does not grow it), so the gate may be constant
        window = (self.x_hi + c.retire_downstream_mm) - (self.x_lo - c.retire_upstream_mm)
        self._gate_const = (c.k_sigma * math.sqrt(self._sig2_const + (c.scale_rel_sigma * window) ** 2)
                            <= c.gate_min_mm)
        self._mid = 0.5 * (self.x_lo + self.x_hi)
        self._half = 0.5 * (self.x_hi - self.x_lo) - c.edge_margin_mm
        self._tol_abs = np.array([c.height_abs_tol_mm, c.radius_abs_tol_mm])
        self._tol_rel = np.array([c.height_rel_tol, c.radius_rel_tol])

    @property
    def size(self) -> int:
        """Number of live tracks."""
        return self.tracks.size

    def set_min_hits(self, k: int) -> None:
        """Sightings needed to confirm a lump from now on (the frame-rate check lowers it on a
        belt too fast for the configured number)."""
        self.cfg.min_hits = int(k)
        if self.kernel is not None:
            self.kernel.set_min_hits(int(k))

    # --- state ----------------------------------------------------------------------------
    def _advance(self, encoder) -> float:
        """Add the belt travel since the previous frame (signed shortest difference modulo
        2**bits, as :func:`kinematics.belt.encoder_delta`, in Python ints: one frame, one call)."""
        encoder = int(encoder)
        if self.last_encoder is not None:
            d = (encoder - self.last_encoder + self._enc_half) % self._modulus - self._enc_half
            self.T += self.f * d - self._jump_mm
            self._jump_mm = 0.0
        self.last_encoder = encoder
        return self.T

    def counter_jumped(self, jump_mm: float) -> None:
        """The counter jumped by ``jump_mm`` (a reset, a jump of its count: the belt did not):
        the next frame's travel leaves it out, so the tracks stay where the lumps are."""
        self.correct_travel(-float(jump_mm))

    def correct_travel(self, mm: float) -> None:
        """The belt moved ``mm`` more than the counter says by the next frame (a slipping
        wheel, measured by the camera: :mod:`runtime.slip`): the next frame's travel adds it."""
        self._jump_mm -= float(mm)

    def predicted_travel(self, encoder) -> float:
        """T the next frame at reading ``encoder`` would have from the counter alone (with a
        correction already told)."""
        if self.last_encoder is None:
            return self.T
        d = (int(encoder) - self.last_encoder + self._enc_half) % self._modulus - self._enc_half
        return self.T + self.f * d - self._jump_mm

    def last_sightings(self):
        """(ξ, y, height, radius) of the live tracks' last sightings, (n, 4)."""
        return self.tracks.floats[:self.tracks.size, LAST_XI:LAST_R + 1]

    def _grow(self):
        self.tracks.grow()
        if self.kernel is not None:
            self.kernel.bind()                  # the kernel's pointers follow the tables

    def _confirm_block(self, rows):
        """(k, 6) block [id, ξ, y, height, class, 0] of newly confirmed rows, for the queue."""
        tb = self.tracks
        Ir = tb.ints[rows]                    # one gather for both columns
        hits = Ir[:, HITS]
        B = np.empty((len(rows), 6))
        B[:, 0] = Ir[:, ID]
        B[:, 1:4] = tb.floats[rows, :3] / hits[:, None]
        B[:, 4] = tb.classes(rows)            # votes ≥ 0: none = unknown
        B[:, 5] = 0.0                         # as documented (the queue fills it)
        self.last_confirmed = B

    def fused_of(self, ids=None):
        """(ids, ξ, y, height, class) of live tracks ``ids`` (sorted list; None = all live),
        fused estimates in material coordinates (ξ = x_belt − T). Unknown ids are skipped."""
        tb = self.tracks
        n = tb.size
        live = tb.ints[:n, ID]
        if ids is None:
            rows = slice(0, n)
        else:
            pos = np.searchsorted(live, ids)
            pos = pos[pos < n]
            rows = pos[live[pos] == np.asarray(ids)[:len(pos)]] if len(pos) else pos
        F = tb.floats[rows]
        hits = tb.ints[rows, HITS]
        cls = tb.classes(rows).astype(float)
        return (tb.ints[rows, ID].astype(float), F[:, SUM_XI] / hits, F[:, SUM_Y] / hits,
                F[:, SUM_H] / hits, cls)

    # --- the frame -------------------------------------------------------------------------
    def update(self, xy_belt, height_mm, radius_mm, cls, encoder, frame: int = 0, keys=None):
        """Fold one frame's detections in.

        xy_belt (N,2) mm at reading ``encoder``; height_mm, radius_mm (N,) mm; cls (N,) int
        (−1 unknown). ``keys`` (N,) optional labels kept per track when ``record``.
        Returns (det_track (N,) track id per detection or −1 if dropped, confirmed_ids list,
        retired :class:`RetiredBatch`).
        """
        T = self._advance(encoder)
        if self._parked is not None:
            self._unpark(T)
        if self.kernel is not None:
            det_track, confirmed, missed = self.kernel.update(xy_belt, height_mm, radius_mm, cls,
                                                              T, int(encoder), int(frame))
        else:
            det_track, confirmed, missed = self._update_numpy(xy_belt, height_mm, radius_mm, cls,
                                                              T, encoder, frame)
        self.last_missed = len(missed)
        if len(missed) and self.in_view is not None:     # rare: a track unseen in the field
            self.last_missed -= self._undo_misses_out_of_view(missed, T)
        if self.record and keys is not None:
            for j in np.nonzero(det_track >= 0)[0]:
                self.members.setdefault(int(det_track[j]), []).append(keys[j])
        return det_track, confirmed, self._retire(T)

    def _update_numpy(self, xy_belt, height_mm, radius_mm, cls, T, encoder, frame):
        """The frame in numpy (the reference; :class:`runtime.native.TrackerKernel` does the
        same in C): detections → gated pairs → one-to-one → fused; misses, confirmations,
        suppression, new tracks. Returns (det_track, confirmed ids, rows that counted a miss)."""
        m, n = len(xy_belt), self.tracks.size
        det_track = np.empty(m, dtype=np.int64)
        det_track.fill(-1)
        D, c_col = self._detection_block(xy_belt, height_mm, radius_mm, cls, T)
        ti, zt, assigned = None, None, None
        if n and m:
            zt, ti, di, dpair, gate = self._gate(D, T)
            ti, di, dpair = self._consistent(ti, di, dpair, D)
            if len(ti):
                if (ti[1:] == ti[:-1]).any() or np.bincount(di).max() > 1:
                    # nonzero gives ti sorted: a repeated track shows as equal neighbours
                    g = self.cfg.gate_min_mm if gate is None else gate[ti]
                    ti, di = self._resolve(ti, di, dpair, g, self.tracks.floats[ti, LAST_R],
                                           D[di, 3], c_col)
                self._fuse(ti, di, D, c_col, T, encoder, frame)
                det_track[di] = self.tracks.ints[ti, ID]
                assigned = np.zeros(m, dtype=bool)
                assigned[di] = True
            else:
                ti = None
        confirmed, missed = self._misses_and_confirmations(ti, T) if n else ([], NO_ROWS)
        idx = np.arange(m) if assigned is None else (~assigned).nonzero()[0]
        if len(idx) and n:
            idx = self._suppress(idx, D, zt)
        if len(idx):
            self._new_tracks(idx, D, c_col, T, encoder, frame, det_track, confirmed)
        return det_track, confirmed, missed

    def _detection_block(self, xy_belt, height_mm, radius_mm, cls, T):
        """(m, 4) detections in track-column order ξ, y, height, radius (material coordinates)
        and the class codes as vote columns (−1 and out-of-range codes → the unknown column)."""
        nc = self.cfg.n_classes
        m = len(xy_belt)
        D = np.empty((m, 4))
        D[:, 0] = xy_belt[:, 0] - T
        D[:, 1] = xy_belt[:, 1]
        D[:, 2] = height_mm
        D[:, 3] = radius_mm
        if cls.dtype == np.int64:               # one pass: negative codes are huge as uint64
            bad_cls = m and cls.view(np.uint64).max() >= nc
        else:
            bad_cls = m and (cls.min() < 0 or cls.max() >= nc)
        c_col = np.where((cls >= 0) & (cls < nc), cls, nc) if bad_cls else cls
        return D, c_col

    def _gate(self, D, T):
        """Candidate (track row, detection) pairs within the position gate. Returns the tracks'
        last sightings as complex positions (before this frame), ti, di, the pairs' distances
        and the per-track gate (None when constant)."""
        cfg, n, m = self.cfg, self.tracks.size, len(D)
        Fn = self.tracks.floats[:n]
        # (LAST_XI, LAST_Y) and (ξ, y) are adjacent columns: complex views (the tracks' a copy:
        # the suppression wants the sightings from before this frame's assignment)
        zt = Fn[:, LAST_XI:LAST_Y + 1].copy().view(np.complex128)[:, 0]
        zd = D[:, :2].view(np.complex128)[:, 0]
        if self._gate_const:                                  # the usual case
            # candidates by belt x first (|Δξ| ≤ |Δ|, with a 1 mm margin), the exact distance
            # on those only; row-major flat indices give the pairs in the order of
            # ``nonzero()`` on the full matrix (ti ascending, then di)
            ax = np.subtract(D[:, 0], Fn[:, LAST_XI, None])
            np.abs(ax, out=ax)
            ti, di = np.divmod(np.flatnonzero(ax <= cfg.gate_min_mm + 1.0), m)
            dpair = np.abs(zd[di] - zt[ti])
            near = dpair <= cfg.gate_min_mm
            if not near.all():
                ti, di, dpair = ti[near], di[near], dpair[near]
            return zt, ti, di, dpair, None
        dist = np.abs(zd - zt[:, None])      # (n, m) mm
        drift = cfg.scale_rel_sigma * (T - Fn[:, LAST_TRAVEL])
        gate = np.clip(cfg.k_sigma * np.sqrt(self._sig2_const + drift ** 2),
                       cfg.gate_min_mm, cfg.gate_max_mm)
        ti, di = (dist <= gate[:, None]).nonzero()
        return zt, ti, di, dist[ti, di], gate

    def _consistent(self, ti, di, dpair, D):
        """Height and radius consistency on the gated pairs only (touching lumps of different
        sizes, spurious blobs)."""
        if not len(ti):
            return ti, di, dpair
        Ft = self.tracks.floats[ti, LAST_H:LAST_R + 1]           # last height, last radius
        ok = (np.abs(D[di, 2:4] - Ft) <= np.maximum(self._tol_abs, self._tol_rel * Ft)).all(1)
        if not ok.all():
            ti, di, dpair = ti[ok], di[ok], dpair[ok]
        return ti, di, dpair

    def _fuse(self, ti, di, D, c_col, T, encoder, frame):
        """Fold the one-to-one pairs into their tracks: sums, last sighting, counters, votes."""
        tb = self.tracks
        Dd = D[di]
        tb.floats[ti, :4] += Dd                # sums for the fused estimate
        tb.floats[ti, 4:8] = Dd                # last sighting
        tb.floats[ti, LAST_TRAVEL] = T
        tb.ints[ti, HITS] += 1
        tb.ints[ti, MISSES:] = (0, frame, encoder)   # MISSES, LAST_FRAME, LAST_ENCODER
        tb.votes[ti, c_col[di]] += 1

    def _misses_and_confirmations(self, ti, T):
        """Count a miss for every track not seen though wholly inside the field's outer
        extent; confirm the tentative tracks seen ``min_hits`` times. Returns (the confirmed
        ids, the rows that counted a miss)."""
        tb = self.tracks
        n = tb.size
        In = tb.ints[:n]
        tent = In[:, CONFIRMED] == 0
        unseen = np.ones(n, dtype=bool)
        if ti is not None:
            unseen[ti] = False
        missed = NO_ROWS
        if unseen.any():
            # expected = wholly inside the field: |x − mid| + r ≤ half-length
            unseen &= np.abs(tb.floats[:n, LAST_XI] + (T - self._mid)) + tb.floats[:n, LAST_R] <= self._half
            In[:, MISSES] += unseen
            if unseen.any():
                missed = unseen.nonzero()[0]
        if ti is None:
            return [], missed
        newly = tent[ti] & (In[ti, HITS] >= self.cfg.min_hits)
        if not newly.any():
            return [], missed
        rows = ti[newly]
        In[rows, CONFIRMED] = 1
        self._confirm_block(rows)
        return In[rows, ID].tolist(), missed

    def _undo_misses_out_of_view(self, rows, T):
        """The miss test of both backends is the field's outer extent at height 0; undo this
        frame's miss of the rows ``rows`` whose lump would not have been wholly in view
        (``in_view`` at the predicted position, last height and radius + ``edge_margin_mm``)."""
        F = self.tracks.floats[rows]
        seen = self.in_view(F[:, LAST_XI] + T, F[:, LAST_Y], F[:, LAST_H],
                            F[:, LAST_R] + self.cfg.edge_margin_mm)
        out = rows[~seen]
        if len(out):
            self.tracks.ints[out, MISSES] -= 1
            self.stats["out_of_view"] += len(out)
        return len(out)

    def _suppress(self, idx, D, zt):
        """Drop the unassigned detections ``idx`` lying inside a confirmed lump (distances to
        the tracks' last sightings from before this frame): that lump, not a new one."""
        tb = self.tracks
        n = len(zt)
        conf = tb.ints[:n, CONFIRMED] == 1
        if not conf.any():
            return idx
        zd = D[idx, :2].view(np.complex128)[:, 0]   # a gathered (contiguous) copy
        dist = np.abs(zd - zt[:, None])
        lim = self.cfg.suppress_frac * np.maximum(tb.floats[:n, LAST_R, None], D[idx, 3])
        close = ((dist < lim) & conf[:, None]).any(0)
        if close.any():
            self.stats["suppressed"] += int(close.sum())
            idx = idx[~close]
        return idx

    def _new_tracks(self, idx, D, c_col, T, encoder, frame, det_track, confirmed):
        """New tracks from the detections ``idx`` (confirmed at once when ``min_hits`` ≤ 1)."""
        k = len(idx)
        if not k:
            return
        tb = self.tracks
        while tb.size + k > tb.capacity:
            self._grow()
        F, Iv = tb.floats, tb.ints
        s = slice(tb.size, tb.size + k)
        Dk = D[idx]
        F[s, :4] = Dk
        F[s, 4:8] = Dk
        F[s, LAST_TRAVEL] = T
        ids = np.arange(self.next_id, self.next_id + k)
        Iv[s] = 0
        Iv[s, ID] = ids
        Iv[s, HITS] = 1
        Iv[s, LAST_FRAME] = frame
        Iv[s, FIRST_FRAME] = frame
        Iv[s, LAST_ENCODER] = encoder
        tb.votes[s] = 0
        tb.votes[np.arange(tb.size, tb.size + k), c_col[idx]] = 1
        self.next_id += k
        tb.size += k
        det_track[idx] = ids
        if self.cfg.min_hits <= 1:
            Iv[s, CONFIRMED] = 1
            confirmed.extend(ids.tolist())
            new_rows = np.arange(tb.size - k, tb.size)
            old = self.last_confirmed if len(confirmed) > k else np.empty((0, 6))
            self._confirm_block(new_rows)
            self.last_confirmed = np.vstack([old, self.last_confirmed])

    def _resolve(self, ti, di, dpair, gate, r_track, r_det, c_col):
        """An ambiguous frame: cost of each gated pair (position in gate units, radius in its
        tolerance, σ²) and the one-to-one assignment; returns the kept (ti, di)."""
        cfg = self.cfg
        self.stats["ambiguous_frames"] += 1
        cost = ((dpair * cfg.k_sigma / gate) ** 2
                + ((r_det - r_track) / np.maximum(cfg.radius_rel_tol * r_track, 1.0)) ** 2)
        return self._assign_pairs(ti, di, cost, c_col)

    def _assign_pairs(self, ti, di, cost, cls):
        """One-to-one assignment over gated pairs (track rows ``ti``, detections ``di``, cost in
        σ² units); returns the kept (ti, di)."""
        rows, r_inv = np.unique(ti, return_inverse=True)
        cols, c_inv = np.unique(di, return_inverse=True)
        if self.cfg.class_penalty:
            nc = self.cfg.n_classes
            votes = self.tracks.votes[ti, :nc]
            t_cls = np.where(votes.any(1), votes.argmax(1), nc)
            d_cls = cls[di]                  # vote columns; nc = unknown
            cost = cost + self.cfg.class_penalty * ((t_cls < nc) & (d_cls < nc) & (t_cls != d_cls))
        # prefer a confirmed lump over a tentative track (often a spurious blob) at equal fit
        cost = cost + self.cfg.tentative_penalty * (self.tracks.ints[ti, CONFIRMED] == 0)
        M = np.full((len(rows), len(cols)), 1e6)
        M[r_inv, c_inv] = cost
        r, c = self._assign(M)
        keep = M[r, c] < 1e6
        return rows[r[keep]], cols[c[keep]]

    # --- leaving the field ------------------------------------------------------------------
    def _retire(self, T):
        """Retire the tracks that left the retention window, missed too often or overflow the
        table; returns the confirmed ones as a :class:`RetiredBatch`."""
        if self.last_retracted:
            self.last_retracted = []
        tb = self.tracks
        n = tb.size
        if not n:
            return EMPTY_BATCH
        drop, down_rows = self._retire_mask(T)
        if drop is None:
            return EMPTY_BATCH                      # the common frame: nothing to retire
        rows = drop.nonzero()[0]
        if not len(rows):
            return EMPTY_BATCH
        out_rows = self._retract_weak(rows)
        out = self._retired_rows(out_rows)
        if down_rows is not None and self.cfg.park_mm > 0 and len(out_rows):
            park = out_rows[down_rows[out_rows]]
            if len(park):
                self._park(park)
        tb.keep(drop)
        return out

    def _retire_mask(self, T):
        """(drop (n,) or None when nothing retires, mask of the rows past the downstream end
        or None)."""
        cfg, tb = self.cfg, self.tracks
        n = tb.size
        lx = tb.floats[:n, LAST_XI]
        miss = tb.ints[:n, MISSES]
        x_hi = self.x_hi + cfg.retire_downstream_mm
        x_lo = self.x_lo - cfg.retire_upstream_mm
        down = lx.max() + T > x_hi               # rounding is monotonic: max + T ≤ x_hi ⇒ all are
        up = lx.min() + T < x_lo
        miss_max = miss.max()
        if not down and not up and miss_max <= cfg.tentative_max_misses and n <= cfg.max_tracks:
            return None, None
        down_rows = None
        if down or up:
            px = lx + T
            if not up:
                drop = px > x_hi
            elif not down:
                drop = px < x_lo
            else:
                drop = (px > x_hi) | (px < x_lo)
            if down:
                down_rows = px > x_hi               # (n,) mask
        else:
            drop = np.zeros(n, dtype=bool)
        if miss_max > cfg.tentative_max_misses:
            # tentatives die quickly; a confirmed lump that should have been seen for
            # ``confirmed_max_misses`` frames in a row is gone (removed, or a spurious pair)
            limit = np.where(tb.ints[:n, CONFIRMED] == 1, cfg.confirmed_max_misses,
                             cfg.tentative_max_misses)
            drop |= miss > limit
        if n > cfg.max_tracks:                  # table full: retire the oldest
            order = np.argsort(tb.ints[:n, FIRST_FRAME], kind="stable")
            over = order[: n - cfg.max_tracks]
            drop[over] = True
            self.stats["capped"] += len(over)
        return drop, down_rows

    def _retract_weak(self, rows):
        """The confirmed rows among ``rows`` that are lumps; a "lump" confirmed by two
        sightings and then not seen again where it should have been is almost always a pair
        of spurious blobs that happened to line up: it is retracted (``last_retracted``)."""
        cfg = self.cfg
        sub = self.tracks.ints[rows]
        conf = sub[:, CONFIRMED] == 1
        all_conf = bool(conf.all())
        if all_conf and sub[:, HITS].min() >= cfg.weak_hits:
            out_rows = rows                     # the usual case: none weak, none tentative
        else:
            weak = conf & (sub[:, HITS] < cfg.weak_hits) & (sub[:, MISSES] >= cfg.weak_misses)
            out_rows = rows[conf & ~weak]
            if weak.any():
                self.last_retracted = sub[weak, ID].tolist()
                self.stats["retracted"] += len(self.last_retracted)
        if not all_conf:
            self.stats["tentative_dropped"] += int(len(conf) - conf.sum())
        return out_rows

    def _retired_rows(self, rows):
        """:class:`RetiredBatch` of table rows (arrays; objects are made only when iterated)."""
        if not len(rows):
            return EMPTY_BATCH
        tb = self.tracks
        F, Iv, V = tb.floats[rows], tb.ints[rows], tb.votes[rows]
        hits = Iv[:, HITS]
        M = F[:, SUM_XI:SUM_R + 1] / hits[:, None]   # fused ξ, y, height, radius in one division
        xi, y, h = M[:, 0], M[:, 1], M[:, 2]
        ids = Iv[:, ID]
        # (ids, ξ, y, height) sorted by id, for the target queue's final refresh
        self.last_retired = (ids.astype(float), xi, y, h)
        return RetiredBatch(ids, Iv[:, LAST_FRAME], Iv[:, LAST_ENCODER], xi + F[:, LAST_TRAVEL], y, h,
                            M[:, 3], hits, V, F[:, LAST_TRAVEL])

    # --- reversals: parked tracks ------------------------------------------------------------
    def _park(self, rows):
        """Keep confirmed tracks that left downstream, in case the belt brings them back
        (chunks, joined only when one may come back or be forgotten)."""
        chunk = self.tracks.take(rows)
        xi = chunk[0][:, LAST_XI]
        if self._parked is None:
            self._parked, self._park_lo, self._park_hi = [], math.inf, -math.inf
        self._parked.append(chunk)
        self._park_lo = min(self._park_lo, float(xi.min()))
        self._park_hi = max(self._park_hi, float(xi.max()))
        self.stats["parked"] += len(rows)

    def _unpark(self, T):
        """Bring parked tracks back into the table once the belt carried them back inside the
        retention window (less a hysteresis); forget those carried ``park_mm`` beyond it."""
        cfg = self.cfg
        limit = self.x_hi + cfg.retire_downstream_mm
        if self.last_returned:
            self.last_returned = []
        # the usual frame: nothing comes back, nothing to forget yet (forgetting is batched:
        # parked tracks may linger up to PARK_BATCH_MM beyond ``park_mm``)
        if (self._park_lo + T >= limit - cfg.park_hysteresis_mm
                and self._park_hi + T <= limit + cfg.park_mm + PARK_BATCH_MM):
            return
        F, Iv, V = (np.concatenate(c) for c in zip(*self._parked, strict=True))
        x = F[:, LAST_XI] + T
        back = x < limit - cfg.park_hysteresis_mm
        gone = x > limit + cfg.park_mm
        if back.any():
            if self.tracks.insert(F[back], Iv[back], V[back]) and self.kernel is not None:
                self.kernel.bind()
            self.last_returned = Iv[back, ID].tolist()
            self.stats["returned"] += int(back.sum())
        stay = ~(back | gone)
        self._parked = None
        if stay.any():
            self._parked = [(F[stay], Iv[stay], V[stay])]
            self._park_lo, self._park_hi = float(x[stay].min() - T), float(x[stay].max() - T)

    def flush(self):
        """Retire every confirmed live track (end of a stream); returns :class:`Retired` list."""
        tb = self.tracks
        n = tb.size
        out = list(self._retired_rows(np.nonzero(tb.ints[:n, CONFIRMED] == 1)[0]))
        tb.size = 0
        self._parked = None
        return out


def _assignment_solver():
    """Minimum-cost one-to-one assignment ``(cost) → (rows, cols)``: scipy's
    ``linear_sum_assignment`` (imported here, once per tracker, not inside a frame), else a
    greedy fallback."""
    try:
        from scipy.optimize import linear_sum_assignment
    except ImportError:                                   # pragma: no cover
        log.warning("scipy is not installed: ambiguous frames use a greedy assignment")
        return greedy_assignment
    return linear_sum_assignment


def greedy_assignment(cost):
    """Cheapest pairs first, each row and column once."""
    order = np.argsort(cost, axis=None)
    used_r, used_c, rows, cols = set(), set(), [], []
    for flat in order:
        r, c = divmod(int(flat), cost.shape[1])
        if r in used_r or c in used_c:
            continue
        used_r.add(r)
        used_c.add(c)
        rows.append(r)
        cols.append(c)
    return np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64)
