"""The paper's de-duplication rule (Eq. 18), on detections in belt coordinates.

A new detection P = (x0, y0, z0, E0) is discarded as already known when, for some detection
(xi, yi, zi) of the *previous picture* taken at Ei,
``| ‖(xi, yi, zi) − (x0, y0, z0)‖ − |(Ei − E0)·Factor_c| | < Δ``. (The extracted text lost the
minus sign between the two magnitudes; this is the reading that makes sense.) It compares only
distances (docs/spec.md §9): any lump lying at about one belt step from a lump of the previous
frame — in any direction, e.g. a touching neighbour — passes as the same lump (a *merge*, the
second lump is never sent), and a lump missed in one frame comes back as a new one (a
*duplicate*). Our tracker is :mod:`runtime.tracker`.
"""
from __future__ import annotations

import numpy as np

from kinematics.belt import encoder_delta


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
