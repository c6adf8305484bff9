"""De-duplication across frames: the paper's Eq. 18 rule and our belt tracker.

Both work on detections already in belt coordinates (mm, on the plane at each lump's height)
at the frame's encoder reading.

**Paper (Eq. 18).** A new detection P = (x0, y0, z0, E0) is discarded as already known when,
for some detection (xi, yi, zi) of the *previous picture* taken at Ei,
``| ‖(xi, yi, zi) − (x0, y0, z0)‖ − |(Ei − E0)·Factor_c| | < Δ``. (The extracted text lost the
minus sign between the two magnitudes; this is the reading that makes sense.) It compares only
distances (SPEC §9): any lump lying at about one belt step from a lump of the previous frame —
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

from dataclasses import dataclass

import numpy as np

from kinematics.belt import encoder_delta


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
    class_penalty: float = 4.0         # cost (in σ²) of a class mismatch (soft: classifiers flip)
    tentative_penalty: float = 4.0     # cost (in σ²) of joining a tentative track
    min_hits: int = 2
    tentative_max_misses: int = 2
    suppress_frac: float = 0.9
    retire_downstream_mm: float = 300.0   # beyond the field's exit (covers short reversals)
    retire_upstream_mm: float = 3000.0
    edge_margin_mm: float = 5.0
    max_tracks: int = 4096
    n_classes: int = 8


def tracker_config_from_calibration(cal, **overrides) -> TrackerConfig:
    """A :class:`TrackerConfig` using what the calibration knows about its own uncertainty.

    Looked for: ``extra["runtime"]`` (keys of :class:`TrackerConfig`, e.g. ``sigma_det_mm``,
    ``gate_min_mm``), and a covariance entry whose name contains ``encoder_scale`` (its σ,
    relative to the scale, sets ``scale_rel_sigma``). Anything absent keeps the default.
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
                if "encoder_scale" in name and M[i, i] >= 0:
                    sigma = float(np.sqrt(M[i, i]))
                    if "log" not in name:      # absolute σ of f → relative
                        sigma /= float(cal.encoder_scale_mm_per_count)
                    cfg.scale_rel_sigma = max(cfg.scale_rel_sigma, sigma)
        except (KeyError, TypeError, ValueError, IndexError):
            pass
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg


# float columns
SX, SY, SH, SR, LX, LY, LT, LR = range(8)
# int columns
ID, NHIT, MISS, CONF, LFRAME, LENC, FFRAME = range(7)


@dataclass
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


class BeltTracker:
    """One track per physical lump; ``update(...)`` once per frame (in encoder order or not).

    ``field_x_mm``: (x_lo, x_hi) of the image's footprint on the belt (mm, belt frame); a lump is
    expected to be seen while ``x_lo + r ≤ x ≤ x_hi − r``.
    """

    def __init__(self, f_mm_per_count: float, field_x_mm, config: TrackerConfig | None = None,
                 bits: int = 32, signed: bool = False, record: bool = False):
        self.cfg = config or TrackerConfig()
        self.f, self.bits, self.signed = float(f_mm_per_count), int(bits), bool(signed)
        self.x_lo, self.x_hi = (float(v) for v in field_x_mm)
        cap = 64
        self.F = np.zeros((cap, 8))
        self.I = np.zeros((cap, 7), dtype=np.int64)
        self.V = np.zeros((cap, self.cfg.n_classes), dtype=np.int32)
        self.size = 0
        self.next_id = 0
        self.T = 0.0                 # cumulative belt travel (mm) since the first frame
        self.last_encoder = None
        self.record = record
        self.members: dict[int, list] = {}   # track id → detection keys (only with record)
        self.stats = {"suppressed": 0, "ambiguous_frames": 0, "capped": 0, "tentative_dropped": 0}

    # --- state ----------------------------------------------------------------------------
    def _advance(self, encoder) -> float:
        if self.last_encoder is not None:
            self.T += self.f * float(encoder_delta(encoder, self.last_encoder, self.bits, self.signed))
        self.last_encoder = encoder
        return self.T

    def _grow(self):
        cap = 2 * len(self.F)
        for name in ("F", "I", "V"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
            new[:len(old)] = old
            setattr(self, name, new)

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

    # --- the frame -------------------------------------------------------------------------
    def update(self, xy_belt, height_mm, radius_mm, cls, encoder, frame: int = 0, keys=None):
        """Fold one frame's detections in.

        xy_belt (N,2) mm at reading ``encoder``; height_mm, radius_mm (N,) mm; cls (N,) int
        (−1 unknown). ``keys`` (N,) optional labels kept per track when ``record``.
        Returns (det_track (N,) track id per detection or −1 if dropped, confirmed_ids list,
        retired list of :class:`Retired`).
        """
        cfg = self.cfg
        T = self._advance(encoder)
        m = len(xy_belt)
        n = self.size
        det_track = np.full(m, -1, dtype=np.int64)
        xi = xy_belt[:, 0] - T if m else np.empty(0)
        yd = xy_belt[:, 1] if m else np.empty(0)
        F, I = self.F, self.I
        ti = di = np.empty(0, dtype=np.int64)
        assigned = np.zeros(m, dtype=bool)
        if n and m:
            dx = xi[None, :] - F[:n, LX][:, None]
            dy = yd[None, :] - F[:n, LY][:, None]
            d2 = dx * dx + dy * dy
            r_t = F[:n, LR]
            since = np.abs(T - F[:n, LT])
            sig2 = 2 * cfg.sigma_det_mm ** 2 + 2 * cfg.jitter_mm ** 2 + (cfg.scale_rel_sigma * since) ** 2
            gate = np.clip(cfg.k_sigma * np.sqrt(sig2), cfg.gate_min_mm, cfg.gate_max_mm)
            g2 = (gate * gate)[:, None]
            dr = np.abs(radius_mm[None, :] - r_t[:, None])
            ok = (d2 <= g2) & (dr <= np.maximum(cfg.radius_abs_tol_mm, cfg.radius_rel_tol * r_t)[:, None])
            if ok.any():
                per_row = ok.sum(1)
                per_col = ok.sum(0)
                if per_row.max() <= 1 and per_col.max() <= 1:
                    ti, di = np.nonzero(ok)
                else:
                    self.stats["ambiguous_frames"] += 1
                    sig2n = (gate / cfg.k_sigma) ** 2
                    ti, di = self._assign(ok, d2 / sig2n[:, None],
                                          dr / np.maximum(cfg.radius_rel_tol * r_t, 1.0)[:, None],
                                          cls, per_row, per_col)
            if len(ti):
                assigned[di] = True
                F[ti, SX] += xi[di]
                F[ti, SY] += yd[di]
                F[ti, SH] += height_mm[di]
                F[ti, SR] += radius_mm[di]
                F[ti, LX] = xi[di]
                F[ti, LY] = yd[di]
                F[ti, LT] = T
                F[ti, LR] = radius_mm[di]
                I[ti, NHIT] += 1
                I[ti, MISS] = 0
                I[ti, LFRAME] = frame
                I[ti, LENC] = encoder
                ok_cls = cls[di] >= 0
                self.V[ti[ok_cls], np.minimum(cls[di][ok_cls], cfg.n_classes - 1)] += 1
                det_track[di] = I[ti, ID]
            # tracks not seen though they should have been
            seen = np.zeros(n, dtype=bool)
            seen[ti] = True
        else:
            seen = np.zeros(n, dtype=bool)
        confirmed = []
        if n:
            newly = (~I[:n, CONF].astype(bool)) & (I[:n, NHIT] >= cfg.min_hits)
            if newly.any():
                I[:n, CONF][newly] = 1
                confirmed = I[:n, ID][newly].tolist()
            if not seen.all():
                r_t = F[:n, SR] / I[:n, NHIT]
                px = F[:n, LX] + T
                expected = ((px - r_t >= self.x_lo + cfg.edge_margin_mm)
                            & (px + r_t <= self.x_hi - cfg.edge_margin_mm))
                I[:n, MISS] += (~seen & expected)
        # new tracks from unassigned detections
        if m and not assigned.all():
            new = ~assigned
            if n:
                conf = I[:n, CONF].astype(bool)
                if conf.any():
                    cx = F[:n, LX][conf][:, None]
                    cy = F[:n, LY][conf][:, None]
                    rr = (F[:n, SR] / I[:n, NHIT])[conf][:, None]
                    lim = cfg.suppress_frac * np.maximum(rr, radius_mm[None, :])
                    close = ((xi[None, :] - cx) ** 2 + (yd[None, :] - cy) ** 2 < lim * lim).any(0)
                    supp = new & close
                    if supp.any():
                        self.stats["suppressed"] += int(supp.sum())
                        new &= ~close
            idx = np.nonzero(new)[0]
            k = len(idx)
            if k:
                while self.size + k > len(self.F):
                    self._grow()
                F, I = self.F, self.I
                s = slice(self.size, self.size + k)
                F[s, SX] = F[s, LX] = xi[idx]
                F[s, SY] = F[s, LY] = yd[idx]
                F[s, SH] = height_mm[idx]
                F[s, SR] = F[s, LR] = radius_mm[idx]
                F[s, LT] = T
                ids = np.arange(self.next_id, self.next_id + k)
                I[s, ID] = ids
                I[s, NHIT] = 1
                I[s, MISS] = 0
                I[s, CONF] = 0
                I[s, LFRAME] = I[s, FFRAME] = frame
                I[s, LENC] = encoder
                self.V[s] = 0
                c = cls[idx]
                okc = c >= 0
                self.V[np.arange(self.size, self.size + k)[okc], np.minimum(c[okc], cfg.n_classes - 1)] = 1
                self.next_id += k
                self.size += k
                det_track[idx] = ids
                if cfg.min_hits <= 1:
                    I[s, CONF] = 1
                    confirmed.extend(ids.tolist())
        if self.record and keys is not None:
            for j in np.nonzero(det_track >= 0)[0]:
                self.members.setdefault(int(det_track[j]), []).append(keys[j])
        return det_track, confirmed, self._retire(T)

    def _assign(self, ok, d2n, drn, cls, per_row, per_col):
        """One-to-one assignment on the ambiguous block; returns (track rows, detections)."""
        rows = np.nonzero(per_row)[0]
        cols = np.nonzero(per_col)[0]
        sub_ok = ok[np.ix_(rows, cols)]
        cost = d2n[np.ix_(rows, cols)] + drn[np.ix_(rows, cols)] ** 2
        if self.cfg.class_penalty:
            votes = self.V[rows]
            t_cls = np.where(votes.sum(1) > 0, votes.argmax(1), -1)
            d_cls = cls[cols]
            mism = (t_cls[:, None] >= 0) & (d_cls[None, :] >= 0) & (t_cls[:, None] != d_cls[None, :])
            cost = cost + self.cfg.class_penalty * mism
        # prefer a confirmed lump over a tentative track (often a spurious blob) at equal fit
        cost = cost + self.cfg.tentative_penalty * (self.I[rows, CONF] == 0)[:, None]
        cost = np.where(sub_ok, cost, 1e6)
        r, c = _linear_assignment(cost)
        keep = sub_ok[r, c]
        return rows[r[keep]], cols[c[keep]]

    def _retire(self, T):
        n = self.size
        if not n:
            return []
        cfg = self.cfg
        F, I = self.F[:n], self.I[:n]
        px = F[:, LX] + T
        conf = I[:, CONF].astype(bool)
        gone = ((px > self.x_hi + cfg.retire_downstream_mm) | (px < self.x_lo - cfg.retire_upstream_mm))
        dead = ~conf & (I[:, MISS] > cfg.tentative_max_misses)
        drop = gone | dead
        if n > cfg.max_tracks:                  # table full: retire the oldest
            order = np.argsort(I[:, FFRAME], kind="stable")
            over = order[: n - cfg.max_tracks]
            drop[over] = True
            self.stats["capped"] += len(over)
        if not drop.any():
            return []
        out = []
        self.stats["tentative_dropped"] += int((dead & ~gone).sum())
        for j in np.nonzero(drop & conf)[0]:
            hits = I[j, NHIT]
            votes = self.V[j]
            lt = F[j, LT]
            out.append(Retired(int(I[j, ID]), int(I[j, LFRAME]), int(I[j, LENC]),
                               float(F[j, SX] / hits + lt), float(F[j, SY] / hits),
                               float(F[j, SH] / hits), float(F[j, SR] / hits), int(hits),
                               int(votes.argmax()) if votes.sum() else -1, True))
        keep = ~drop
        k = int(keep.sum())
        self.F[:k] = F[keep]
        self.I[:k] = I[keep]
        self.V[:k] = self.V[:n][keep]
        self.size = k
        return out

    def flush(self):
        """Retire every confirmed live track (end of a stream); returns :class:`Retired` list."""
        out = []
        n = self.size
        F, I = self.F[:n], self.I[:n]
        for j in range(n):
            if I[j, CONF]:
                hits = I[j, NHIT]
                votes = self.V[j]
                out.append(Retired(int(I[j, ID]), int(I[j, LFRAME]), int(I[j, LENC]),
                                   float(F[j, SX] / hits + F[j, LT]), float(F[j, SY] / hits),
                                   float(F[j, SH] / hits), float(F[j, SR] / hits), int(hits),
                                   int(votes.argmax()) if votes.sum() else -1, True))
        self.size = 0
        return out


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
