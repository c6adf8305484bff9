"""De-duplication across frames: the paper's Eq. 18 rule and our belt tracker.

Both work on detections already in belt coordinates (mm, on the plane at each lump's height)
at the frame's encoder reading.

**Paper (Eq. 18).** A new detection P = (x0, y0, z0, E0) is discarded as already known when,
for some detection (xi, yi, zi) of the *previous picture* taken at Ei,
``| ‖(xi, yi, zi) − (x0, y0, z0)‖ − |(Ei − E0)·Factor_c| | < Δ``. (The extracted text lost the
minus sign between the two magnitudes; this is the reading that makes sense.) It compares only
distances (docs/spec.md §9): any lump lying at about one belt step from a lump of the previous frame —
in any direction, e.g. a touching neighbour — passes as the same lump (a *merge*, the second lump
is never sent), and a lump missed in one frame comes back as a new one (a *duplicate*).

**Ours (:class:`BeltTracker`).** Each known lump is predicted along the calibrated belt direction
X_C by the encoder travel since its last sighting (with wrap, stops and reversals, because the
prediction is the travel itself, not a speed). Detections are gated by position (a gate from
the calibration's uncertainty, the encoder jitter and the travel since the last sighting, never
below ``gate_min_mm``) and by radius, then assigned one-to-one by minimum cost (Hungarian,
scipy's ``linear_sum_assignment`` imported lazily, only for ambiguous frames). Repeated sightings
are fused: the fused position is the mean of the sightings carried to a common encoder (in
"material" coordinates ξ = x_belt − travel, which do not change as the belt moves). A lump
becomes a target after ``min_hits`` sightings; an unassigned detection closer than
``suppress_frac`` × radius to a confirmed lump's centre is dropped (two lumps cannot share that
space) instead of starting a second track. State is bounded: tracks retire when they leave the
field (downstream or far upstream), tentative tracks die after ``tentative_max_misses`` frames in
which they should have been seen, and ``max_tracks`` caps the table.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinematics.belt import encoder_delta
from runtime import native as nv


# ----------------------------------------------------------------------------------------
# the paper's rule
# ----------------------------------------------------------------------------------------
class PaperDedup:
    """Eq. 18 against the previous picture only. ``delta_mm`` is the paper's Δ (not given in
    the paper; configurable). ``update`` returns, per detection, the target label it is
    attributed to and whether it started a new target."""

    def __init__(self, f_mm_per_count: float, delta_mm: float = 10.0, bits: int = 32,
                 signed: bool = False):
        self.f, self.delta, self.bits, self.signed = float(f_mm_per_count), float(delta_mm), bits, signed
        self.prev_pts = np.empty((0, 3))
        self.prev_labels = np.empty(0, dtype=np.int64)
        self.prev_encoder = None
        self.next_label = 0

    def update(self, points_belt, encoder):
        """points_belt (N,3) mm at reading ``encoder``. Returns (labels (N,), is_new (N,))."""
        pts = np.asarray(points_belt, dtype=float).reshape(-1, 3)
        n = len(pts)
        labels = np.empty(n, dtype=np.int64)
        is_new = np.ones(n, dtype=bool)
        if n and len(self.prev_pts) and self.prev_encoder is not None:
            travel = abs(self.f * encoder_delta(encoder, self.prev_encoder, self.bits, self.signed))
            d = np.sqrt(((pts[:, None, :] - self.prev_pts[None, :, :]) ** 2).sum(-1))
            score = np.abs(d - travel)                      # (N, M)
            best = np.argmin(score, axis=1)
            dup = score[np.arange(n), best] < self.delta
            is_new = ~dup
            labels[dup] = self.prev_labels[best[dup]]
        k = int(is_new.sum())
        labels[is_new] = np.arange(self.next_label, self.next_label + k)
        self.next_label += k
        self.prev_pts, self.prev_labels, self.prev_encoder = pts, labels, encoder
        return labels, is_new


# ----------------------------------------------------------------------------------------
# our tracker
# ----------------------------------------------------------------------------------------
@dataclass
class TrackerConfig:
    """Tracker settings (mm unless named otherwise)."""

    sigma_det_mm: float = 1.5          # one sighting's position σ (centroid + parallax)
    jitter_mm: float = 0.5             # σ of the belt position implied by one encoder latch
    scale_rel_sigma: float = 1e-3      # relative σ of the encoder scale (prediction drift)
    k_sigma: float = 4.0
    gate_min_mm: float = 20.0          # < half the smallest lump's diameter (60 mm lumps)
    gate_max_mm: float = 28.0          # never gate wider than this (touching 60 mm lumps)
    radius_abs_tol_mm: float = 15.0
    radius_rel_tol: float = 0.3
    height_abs_tol_mm: float = 15.0
    height_rel_tol: float = 0.3
    class_penalty: float = 4.0         # cost (in σ²) of a class mismatch (soft: classifiers flip)
    tentative_penalty: float = 4.0     # cost (in σ²) of joining a tentative track
    min_hits: int = 2
    tentative_max_misses: int = 2
    confirmed_max_misses: int = 14     # 2 s at 7 fps in view and not seen: the lump is gone
    weak_hits: int = 3                 # a lump with fewer hits than this and …
    weak_misses: int = 2               # … at least this many frames in view unseen is retracted
    suppress_frac: float = 0.9
    retire_downstream_mm: float = 300.0   # beyond the field's exit (covers short reversals)
    retire_upstream_mm: float = 3000.0
    edge_margin_mm: float = 5.0
    max_tracks: int = 4096
    n_classes: int = 8


def tracker_config_from_calibration(cal, **overrides) -> TrackerConfig:
    """A :class:`TrackerConfig` using what the calibration knows about its own uncertainty.

    Looked for: ``extra["runtime"]`` (keys of :class:`TrackerConfig`, e.g. ``sigma_det_mm``,
    ``gate_min_mm``), and the covariance entry of the encoder scale — ``encoder.scale`` of
    :mod:`calib.params` (relative: f ← f·(1 + s)) or a name containing ``encoder_scale``
    (absolute, mm/count) — whose σ, if larger, sets ``scale_rel_sigma`` (the prediction error
    grows with the travel since the last sighting). Anything absent keeps the default. The
    calibration's other uncertainties are common to all sightings of a lump and do not affect
    frame-to-frame association.
    """
    cfg = TrackerConfig()
    runtime = cal.extra.get("runtime") if isinstance(getattr(cal, "extra", None), dict) else None
    if isinstance(runtime, dict):
        for k, v in runtime.items():
            if hasattr(cfg, k) and isinstance(v, (int, float)) and np.isfinite(v):
                setattr(cfg, k, type(getattr(cfg, k))(v))
    cov = getattr(cal, "covariance", None)
    if cov is not None:
        try:
            names = list(cov["names"])
            M = np.asarray(cov["matrix"], dtype=float)
            for i, name in enumerate(names):
                if M[i, i] < 0:
                    continue
                if name == "encoder.scale":     # calib.params: relative already
                    cfg.scale_rel_sigma = max(cfg.scale_rel_sigma, float(np.sqrt(M[i, i])))
                elif "encoder_scale" in name:   # absolute σ of f (mm/count) → relative
                    sigma = float(np.sqrt(M[i, i])) / float(cal.encoder_scale_mm_per_count)
                    cfg.scale_rel_sigma = max(cfg.scale_rel_sigma, sigma)
        except (KeyError, TypeError, ValueError, IndexError):
            pass
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg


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


# float columns
SX, SY, SH, SR, LX, LY, LH, LR, LT = range(9)
# int columns
ID, NHIT, CONF, FFRAME, MISS, LFRAME, LENC = range(7)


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


class BeltTracker:
    """One track per physical lump; ``update(...)`` once per frame (in encoder order or not).

    ``field_x_mm``: (x_lo, x_hi) of the image's footprint on the belt (mm, belt frame); a lump is
    expected to be seen while ``x_lo + r ≤ x ≤ x_hi − r``. ``backend``: "c" (the compiled
    kernel of :mod:`runtime.native`; RuntimeError when it cannot be built), "numpy", or "auto"
    (C when available); both give the same results bit for bit, C ≈ 2× faster per frame.
    The kernel copies the settings of ``config`` at construction.
    """

    def __init__(self, f_mm_per_count: float, field_x_mm, config: TrackerConfig | None = None,
                 bits: int = 32, signed: bool = False, record: bool = False,
                 backend: str = "auto"):
        if backend not in ("auto", "c", "numpy"):
            raise ValueError("backend must be 'auto', 'c' or 'numpy'")
        self.cfg = config or TrackerConfig()
        self.f, self.bits, self.signed = float(f_mm_per_count), int(bits), bool(signed)
        self.x_lo, self.x_hi = (float(v) for v in field_x_mm)
        cap = 64
        self.F = np.zeros((cap, 9))
        self.I = np.zeros((cap, 7), dtype=np.int64)
        self.V = np.zeros((cap, self.cfg.n_classes + 1), dtype=np.int32)   # last column: unknown
        self.size = 0
        self.next_id = 0
        self.T = 0.0                 # cumulative belt travel (mm) since the first frame
        self._modulus = 1 << self.bits
        self._enc_half = self._modulus >> 1
        self.last_encoder = None
        self.record = record
        self.last_retired = (np.empty(0),) * 4
        self.last_confirmed = np.empty((0, 6))   # block of the last frame's confirmations
        self.members: dict[int, list] = {}   # track id → detection keys (only with record)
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
        self.stats = {"suppressed": 0, "ambiguous_frames": 0, "capped": 0, "tentative_dropped": 0,
                      "retracted": 0}
        self.last_retracted: list = []
        # the compiled kernel (runtime.native) when it can be built, else numpy; same results
        self._kernel = None     # (the kernel copies the settings: change cfg before this)
        if backend != "numpy":
            self._kernel = nv.load()
            if self._kernel is None and backend == "c":
                raise RuntimeError("the tracker kernel could not be built (gcc missing or "
                                   "SORTCAL_NO_JIT set)")
            if self._kernel is not None:
                self._native_init()
        self.backend = "numpy" if self._kernel is None else "c"

    # --- state ----------------------------------------------------------------------------
    def _advance(self, encoder) -> float:
        """Add the belt travel since the previous frame (signed shortest difference modulo
        2**bits, as :func:`kinematics.belt.encoder_delta`, in Python ints: one frame, one call)."""
        encoder = int(encoder)
        if self.last_encoder is not None:
            d = (encoder - self.last_encoder + self._enc_half) % self._modulus - self._enc_half
            self.T += self.f * d
        self.last_encoder = encoder
        return self.T

    def _grow(self):
        cap = 2 * len(self.F)
        for name in ("F", "I", "V"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
            new[:len(old)] = old
            setattr(self, name, new)
        if self._kernel is not None:
            self._bind()                        # the kernel's pointers follow the tables

    def fused(self, rows=None):
        """Fused estimates of the live tracks: dict of arrays (id, x_belt now, y, height, radius,
        hits, confirmed)."""
        n = self.size
        F, I = self.F[:n], self.I[:n]
        hits = I[:, NHIT].astype(float)
        return {"id": I[:, ID].copy(), "x_belt_mm": F[:, SX] / hits + self.T,
                "y_belt_mm": F[:, SY] / hits, "height_mm": F[:, SH] / hits,
                "radius_mm": F[:, SR] / hits, "hits": I[:, NHIT].copy(),
                "confirmed": I[:, CONF].astype(bool)}

    def _confirm_block(self, rows):
        """(k, 6) block [id, ξ, y, height, class, 0] of newly confirmed rows, for the queue."""
        Ir = self.I[rows]                     # one gather for both columns
        hits = Ir[:, NHIT]
        B = np.empty((len(rows), 6))
        B[:, 0] = Ir[:, ID]
        B[:, 1:4] = self.F[rows, :3] / hits[:, None]
        votes = self.V[rows, :-1]
        B[:, 4] = np.where(votes.any(1), votes.argmax(1), -1)   # votes ≥ 0: none = unknown
        B[:, 5] = 0.0                         # as documented (the queue fills it)
        self.last_confirmed = B

    def fused_of(self, ids=None):
        """(ids, ξ, y, height, class) of live tracks ``ids`` (sorted list; None = all live),
        fused estimates in material coordinates (ξ = x_belt − T). Unknown ids are skipped."""
        n = self.size
        live = self.I[:n, ID]
        if ids is None:
            rows = slice(0, n)
        else:
            pos = np.searchsorted(live, ids)
            pos = pos[pos < n]
            rows = pos[live[pos] == np.asarray(ids)[:len(pos)]] if len(pos) else pos
        F = self.F[rows]
        hits = self.I[rows, NHIT]
        votes = self.V[rows, :-1]
        cls = np.where(votes.any(1), votes.argmax(1), -1).astype(float)
        return (self.I[rows, ID].astype(float), F[:, SX] / hits, F[:, SY] / hits,
                F[:, SH] / hits, cls)

    # --- the frame -------------------------------------------------------------------------
    def update(self, xy_belt, height_mm, radius_mm, cls, encoder, frame: int = 0, keys=None):
        """Fold one frame's detections in.

        xy_belt (N,2) mm at reading ``encoder``; height_mm, radius_mm (N,) mm; cls (N,) int
        (−1 unknown). ``keys`` (N,) optional labels kept per track when ``record``.
        Returns (det_track (N,) track id per detection or −1 if dropped, confirmed_ids list,
        retired :class:`RetiredBatch`).
        """
        T = self._advance(encoder)
        if self._kernel is not None:
            det_track, confirmed = self._update_native(xy_belt, height_mm, radius_mm, cls, T,
                                                       int(encoder), int(frame))
        else:
            det_track, confirmed = self._update_numpy(xy_belt, height_mm, radius_mm, cls, T,
                                                      encoder, frame)
        if self.record and keys is not None:
            for j in np.nonzero(det_track >= 0)[0]:
                self.members.setdefault(int(det_track[j]), []).append(keys[j])
        return det_track, confirmed, self._retire(T)

    def _update_numpy(self, xy_belt, height_mm, radius_mm, cls, T, encoder, frame):
        """The frame in numpy (the reference; :meth:`_update_native` does the same in C)."""
        cfg = self.cfg
        m = len(xy_belt)
        n = self.size
        det_track = np.empty(m, dtype=np.int64)
        det_track.fill(-1)
        # detection block in track-column order: ξ, y, height, radius (material coordinates)
        D = np.empty((m, 4))
        D[:, 0] = xy_belt[:, 0] - T
        D[:, 1] = xy_belt[:, 1]
        D[:, 2] = height_mm
        D[:, 3] = radius_mm
        # class codes as vote columns: −1 and out-of-range codes → the "unknown" column
        if cls.dtype == np.int64:               # one pass: negative codes are huge as uint64
            bad_cls = m and cls.view(np.uint64).max() >= cfg.n_classes
        else:
            bad_cls = m and (cls.min() < 0 or cls.max() >= cfg.n_classes)
        if bad_cls:
            c_col = np.where((cls >= 0) & (cls < cfg.n_classes), cls, cfg.n_classes)
        else:
            c_col = cls
        F, I = self.F, self.I
        ti = None
        assigned = None
        dist = None
        if n and m:
            Fn = F[:n]
            # position gate first, on complex positions (one subtract + one abs per pair)
            # (LX, LY) and (ξ, y) are adjacent columns: complex views (the tracks' a copy: the
            # suppression below wants the sightings from before this frame's assignment)
            zt = Fn[:, LX:LY + 1].copy().view(np.complex128)[:, 0]
            zd = D[:, :2].view(np.complex128)[:, 0]
            gate = None
            if self._gate_const:                                  # the usual case
                # candidates by belt x first (|Δξ| ≤ |Δ|, with a 1 mm margin), the exact
                # distance on those only; row-major flat indices give the pairs in the order
                # of ``nonzero()`` on the full matrix (ti ascending, then di)
                ax = np.subtract(D[:, 0], Fn[:, LX, None])
                np.abs(ax, out=ax)
                ti, di = np.divmod(np.flatnonzero(ax <= cfg.gate_min_mm + 1.0), m)
                dpair = np.abs(zd[di] - zt[ti])
                near = dpair <= cfg.gate_min_mm
                if not near.all():
                    ti, di, dpair = ti[near], di[near], dpair[near]
            else:
                dist = np.abs(zd - zt[:, None])      # (n, m) mm
                gate = np.clip(cfg.k_sigma * np.sqrt(self._sig2_const + (cfg.scale_rel_sigma * (T - Fn[:, LT])) ** 2),
                               cfg.gate_min_mm, cfg.gate_max_mm)
                ti, di = (dist <= gate[:, None]).nonzero()
                dpair = None
            if len(ti):
                # height and radius consistency on the gated pairs only (touching lumps of
                # different sizes, spurious blobs)
                Dd = D[di]
                Ft = Fn[ti, LH:LR + 1]                            # last height, last radius
                okr = (np.abs(Dd[:, 2:4] - Ft) <= np.maximum(self._tol_abs, self._tol_rel * Ft)).all(1)
                if not okr.all():
                    ti, di, Dd, Ft = ti[okr], di[okr], Dd[okr], Ft[okr]
                    if dpair is not None:
                        dpair = dpair[okr]
            if len(ti):
                # nonzero gives ti sorted: a repeated track shows as equal neighbours
                if (ti[1:] == ti[:-1]).any() or np.bincount(di).max() > 1:
                    g = cfg.gate_min_mm if gate is None else gate[ti]
                    ti, di = self._resolve(ti, di, dist[ti, di] if dpair is None else dpair, g,
                                           Ft[:, 1], Dd[:, 3], c_col)
                    Dd = D[di]
                F[ti, :4] += Dd                # sums for the fused estimate
                F[ti, 4:8] = Dd                # last sighting
                F[ti, LT] = T
                I[ti, NHIT] += 1
                I[ti, MISS:] = (0, frame, encoder)   # MISS, LFRAME, LENC
                self.V[ti, c_col[di]] += 1
                det_track[di] = I[ti, ID]
                assigned = np.zeros(m, dtype=bool)
                assigned[di] = True
            else:
                ti = None
        confirmed = []
        if n:
            In = I[:n]
            tent = In[:, CONF] == 0
            unseen = np.ones(n, dtype=bool)
            if ti is not None:
                unseen[ti] = False
            if unseen.any():                  # tracks not seen though they should have been
                # expected = wholly inside the field: |x − mid| + r ≤ half-length
                unseen &= np.abs(F[:n, LX] + (T - self._mid)) + F[:n, LR] <= self._half
                In[:, MISS] += unseen
            if ti is not None:
                newly = tent[ti] & (In[ti, NHIT] >= cfg.min_hits)
                if newly.any():
                    rows = ti[newly]
                    In[rows, CONF] = 1
                    confirmed = In[rows, ID].tolist()
                    self._confirm_block(rows)
        # new tracks from unassigned detections
        idx = np.arange(m) if assigned is None else (~assigned).nonzero()[0]
        if len(idx):
            if n:
                conf = I[:n, CONF] == 1
                if conf.any():
                    # an unassigned detection inside a confirmed lump is that lump, not a new
                    # one (distances to the tracks' last sightings, for these detections only)
                    zd = D[idx, :2].view(np.complex128)[:, 0]   # a gathered (contiguous) copy
                    dist = np.abs(zd - zt[:, None])
                    lim = cfg.suppress_frac * np.maximum(F[:n, LR, None], D[idx, 3])
                    close = ((dist < lim) & conf[:, None]).any(0)
                    if close.any():
                        self.stats["suppressed"] += int(close.sum())
                        idx = idx[~close]
            k = len(idx)
            if k:
                while self.size + k > len(self.F):
                    self._grow()
                F, I = self.F, self.I
                s = slice(self.size, self.size + k)
                Dk = D[idx]
                F[s, :4] = Dk
                F[s, 4:8] = Dk
                F[s, LT] = T
                ids = np.arange(self.next_id, self.next_id + k)
                I[s] = 0
                I[s, ID] = ids
                I[s, NHIT] = 1
                I[s, LFRAME] = frame
                I[s, FFRAME] = frame
                I[s, LENC] = encoder
                self.V[s] = 0
                self.V[np.arange(self.size, self.size + k), c_col[idx]] = 1
                self.next_id += k
                self.size += k
                det_track[idx] = ids
                if cfg.min_hits <= 1:
                    I[s, CONF] = 1
                    confirmed.extend(ids.tolist())
                    new_rows = np.arange(self.size - k, self.size)
                    old = self.last_confirmed if len(confirmed) > k else np.empty((0, 6))
                    self._confirm_block(new_rows)
                    self.last_confirmed = np.vstack([old, self.last_confirmed])
        return det_track, confirmed

    # --- the frame in C (runtime/tracker_kernel.c) ------------------------------------------
    def _native_init(self):
        c = self.cfg
        self._P = np.zeros(nv.NP)
        self._P[[nv.P_GMIN, nv.P_GMAX, nv.P_K, nv.P_SIG2, nv.P_SREL, nv.P_TOL_ABS_H,
                 nv.P_TOL_ABS_R, nv.P_TOL_REL_H, nv.P_TOL_REL_R, nv.P_MID, nv.P_HALF,
                 nv.P_SUPPRESS]] = (c.gate_min_mm, c.gate_max_mm, c.k_sigma, self._sig2_const,
                                    c.scale_rel_sigma, c.height_abs_tol_mm, c.radius_abs_tol_mm,
                                    c.height_rel_tol, c.radius_rel_tol, self._mid, self._half,
                                    c.suppress_frac)
        self._Q = np.zeros(nv.NQ, dtype=np.int64)
        self._Q[nv.Q_MIN_HITS], self._Q[nv.Q_NC] = c.min_hits, c.n_classes
        self._Q[nv.Q_GATE_CONST] = int(self._gate_const)
        self._det_cap = self._pair_cap = 0
        self._bind()

    def _bind(self, m: int = 64, pairs: int = 256):
        """(Re)allocate the kernel's buffers for ``m`` detections and ``pairs`` pairs and
        rebuild its pointer table (again after a table grows)."""
        if m > self._det_cap:
            self._det_cap = max(m, 2 * self._det_cap)
            k = self._det_cap
            self._D = np.zeros((k, 4))
            self._cls, self._ccol, self._dcount, self._det = (np.zeros(k, dtype=np.int64)
                                                              for _ in range(4))
            self._assigned = np.zeros(k, dtype=np.uint8)
        if pairs > self._pair_cap:
            self._pair_cap = max(pairs, 2 * self._pair_cap)
            k = self._pair_cap
            self._ti, self._di = np.zeros(k, dtype=np.int64), np.zeros(k, dtype=np.int64)
            self._dp, self._g = np.zeros(k), np.zeros(k)
            self._Q[nv.Q_PAIR_CAP] = k
        cap = len(self.F)
        if getattr(self, "_zt", None) is None or len(self._seen) < cap:
            self._zt, self._seen = np.zeros(2 * cap), np.zeros(cap, dtype=np.uint8)
            self._conf_ids, self._B = np.zeros(cap, dtype=np.int64), np.zeros((cap, 6))
        self._table, self._ptr = self._kernel.pointer_table({
            "F": self.F, "I": self.I, "V": self.V, "P": self._P, "Q": self._Q, "D": self._D,
            "CLS": self._cls, "CCOL": self._ccol, "TI": self._ti, "DI": self._di,
            "DP": self._dp, "G": self._g, "DCOUNT": self._dcount, "DET": self._det,
            "CONF": self._conf_ids, "B": self._B, "ZT": self._zt, "SEEN": self._seen,
            "ASSIGNED": self._assigned})

    def _update_native(self, xy_belt, height_mm, radius_mm, cls, T, encoder, frame):
        m, n = len(xy_belt), self.size
        while self.size + m > len(self.F):      # room for every detection as a new track
            self._grow()
        if m > self._det_cap:
            self._bind(m)
        D = self._D[:m]
        # copies into the kernel's buffers (any strides, scalars broadcast; the kernel turns
        # belt x into ξ)
        np.copyto(D[:, :2], xy_belt[:, :2])
        np.copyto(D[:, 2], height_mm)
        np.copyto(D[:, 3], radius_mm)
        np.copyto(self._cls[:m], cls)
        P, Q = self._P, self._Q
        P[nv.P_T] = T
        Q[nv.Q_N], Q[nv.Q_M], Q[nv.Q_FRAME], Q[nv.Q_ENCODER] = n, m, frame, encoder
        Q[nv.Q_NEXT_ID] = self.next_id
        Q[nv.Q_PREPARED] = 0
        self._kernel.gate(self._ptr)
        if Q[nv.Q_NPAIRS] > self._pair_cap:    # more gated pairs than room: grow, gate again
            self._bind(m, int(Q[nv.Q_NPAIRS]))
            self._kernel.gate(self._ptr)
        if Q[nv.Q_AMBIGUOUS]:
            npairs = int(Q[nv.Q_NPAIRS])
            ti, di = self._ti[:npairs].copy(), self._di[:npairs].copy()
            ti, di = self._resolve(ti, di, self._dp[:npairs], self._g[:npairs],
                                   self.F[ti, LR], D[di, 3], self._ccol[:m])
            self._ti[:len(ti)], self._di[:len(di)] = ti, di
            Q[nv.Q_NPAIRS] = len(ti)
        self._kernel.apply(self._ptr)
        new, nconf, suppressed = Q[nv.Q_NEW:].tolist()
        self.size += new
        self.next_id += new
        if suppressed:
            self.stats["suppressed"] += suppressed
        confirmed = []
        if nconf:
            confirmed = self._conf_ids[:nconf].tolist()
            self.last_confirmed = self._B[:nconf].copy()
        return self._det[:m].copy(), confirmed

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
            votes = self.V[ti, :nc]
            t_cls = np.where(votes.any(1), votes.argmax(1), nc)
            d_cls = cls[di]                  # vote columns; nc = unknown
            cost = cost + self.cfg.class_penalty * ((t_cls < nc) & (d_cls < nc) & (t_cls != d_cls))
        # prefer a confirmed lump over a tentative track (often a spurious blob) at equal fit
        cost = cost + self.cfg.tentative_penalty * (self.I[ti, CONF] == 0)
        M = np.full((len(rows), len(cols)), 1e6)
        M[r_inv, c_inv] = cost
        r, c = _linear_assignment(M)
        keep = M[r, c] < 1e6
        return rows[r[keep]], cols[c[keep]]

    def _retire(self, T):
        n = self.size
        if self.last_retracted:
            self.last_retracted = []
        if not n:
            return EMPTY_BATCH
        cfg = self.cfg
        F, I = self.F[:n], self.I[:n]
        lx = F[:, LX]
        x_hi = self.x_hi + cfg.retire_downstream_mm
        x_lo = self.x_lo - cfg.retire_upstream_mm
        miss = I[:, MISS]
        down = lx.max() + T > x_hi               # rounding is monotonic: max + T ≤ x_hi ⇒ all are
        up = lx.min() + T < x_lo
        miss_max = miss.max()
        if not down and not up and miss_max <= cfg.tentative_max_misses and n <= cfg.max_tracks:
            return EMPTY_BATCH                      # the common frame: nothing to retire
        if down or up:
            px = lx + T
            if not up:
                drop = px > x_hi
            elif not down:
                drop = px < x_lo
            else:
                drop = (px > x_hi) | (px < x_lo)
        else:
            drop = np.zeros(n, dtype=bool)
        if miss_max > cfg.tentative_max_misses:
            # tentatives die quickly; a confirmed lump that should have been seen for
            # ``confirmed_max_misses`` frames in a row is gone (removed, or a spurious pair)
            drop |= miss > np.where(I[:, CONF] == 1, cfg.confirmed_max_misses, cfg.tentative_max_misses)
        if n > cfg.max_tracks:                  # table full: retire the oldest
            order = np.argsort(I[:, FFRAME], kind="stable")
            over = order[: n - cfg.max_tracks]
            drop[over] = True
            self.stats["capped"] += len(over)
        rows = drop.nonzero()[0]
        if not len(rows):
            return EMPTY_BATCH
        sub = I[rows]
        conf = sub[:, CONF] == 1
        # a "lump" confirmed by two sightings and then not seen again where it should have
        # been is almost always a pair of spurious blobs that happened to line up: retract it
        all_conf = bool(conf.all())
        if all_conf and sub[:, NHIT].min() >= cfg.weak_hits:
            out_rows = rows                     # the usual case: none weak, none tentative
        else:
            weak = conf & (sub[:, NHIT] < cfg.weak_hits) & (sub[:, MISS] >= cfg.weak_misses)
            out_rows = rows[conf & ~weak]
            if weak.any():
                self.last_retracted = sub[weak, ID].tolist()
                self.stats["retracted"] += len(self.last_retracted)
        if not all_conf:
            self.stats["tentative_dropped"] += int(len(conf) - conf.sum())
        out = self._retired_rows(out_rows)
        k = n - len(rows)
        if rows[-1] == len(rows) - 1:           # the oldest rows (the usual case): shift down
            j = len(rows)
            self.F[:k] = self.F[j:n]            # numpy copies overlapping ranges correctly
            self.I[:k] = self.I[j:n]
            self.V[:k] = self.V[j:n]
        else:
            keep = ~drop
            self.F[:k] = F[keep]
            self.I[:k] = I[keep]
            self.V[:k] = self.V[:n][keep]
        self.size = k
        return out

    def _retired_rows(self, rows):
        """:class:`RetiredBatch` of table rows (arrays; objects are made only when iterated)."""
        if not len(rows):
            return EMPTY_BATCH
        F, I, V = self.F[rows], self.I[rows], self.V[rows]
        hits = I[:, NHIT]
        M = F[:, SX:SR + 1] / hits[:, None]          # fused ξ, y, height, radius in one division
        xi, y, h = M[:, 0], M[:, 1], M[:, 2]
        ids = I[:, ID]
        # (ids, ξ, y, height) sorted by id, for the target queue's final refresh
        self.last_retired = (ids.astype(float), xi, y, h)
        return RetiredBatch(ids, I[:, LFRAME], I[:, LENC], xi + F[:, LT], y, h, M[:, 3],
                            hits, V, F[:, LT])

    def flush(self):
        """Retire every confirmed live track (end of a stream); returns :class:`Retired` list."""
        n = self.size
        out = list(self._retired_rows(np.nonzero(self.I[:n, CONF] == 1)[0]))
        self.size = 0
        return out


EMPTY_BATCH = RetiredBatch(*(np.empty(0),) * 8, np.empty((0, 1)), np.empty(0))


def _linear_assignment(cost):
    """Minimum-cost one-to-one assignment (rows, cols): scipy when present, else greedy."""
    try:
        from scipy.optimize import linear_sum_assignment  # lazy: only for ambiguous frames
    except ImportError:                                   # pragma: no cover
        return _greedy(cost)
    return linear_sum_assignment(cost)


def _greedy(cost):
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
