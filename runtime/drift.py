"""Drift watch: is the calibration still true? From production alone (spec §14).

Channels, each a residual with a physical unit:

- ``encoder_scale`` (%) — each lump is seen 5–10 times while the belt carries it through the
  field: the slope of its measured belt x against the travel the calibration predicts from the
  encoder (``f·Δcounts``) is 1 when the scale is right. A slipping wheel or a new belt changes
  it. (The slope also carries a stationary perception bias — a lump's blob centroid is pulled
  towards the camera's nadir in proportion to its height — so the reference is a line
  ``a + b·height`` fitted over the reference period, not 1.)
- ``camera_yaw`` (deg) — the slope of the measured belt y against the travel: the belt's
  direction as the camera sees it. A camera knocked about the vertical turns it.
- ``camera_shift_x``, ``camera_shift_y`` (mm) — where the controller reports the lump was
  found relative to the gripper's centre at the grasp (``grasp_offset_mm`` in belt axes, from
  a centring sensor; only where reported): a camera (or belt frame) that moved shifts every
  target by the same amount, which the sightings alone cannot see.
- ``miss_rate`` (%) — the share of grasps reported as ``miss``.

Each channel closes a *batch* once it holds ``min_n`` values and its robust mean (10 % trimmed,
standard error from the MAD) is known to ``k/4`` — or after ``max_batch_s`` of line time. The
first ``reference_s`` of production (after a calibration) sets each channel's reference; from
then on a two-sided CUSUM with allowance ``k = D/2`` and threshold ``h = 2k`` (``D`` = the drift
to detect, in the channel's unit: 0.3 %, 0.1°, 1 mm, +5 % misses) runs on the batch means. An
alarm names the channel, the estimated change since the reference (mean of the batches since
the CUSUM last left zero, but the first, which may straddle the onset) with its 95 % interval,
and the line time. With batches known to k/4
a false alarm needs a batch mean 4 standard errors out *and* another after it; a drift D adds
k per batch and alarms within three batches.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

# channel → (detectable drift D, unit, what it means)
CHANNELS = {
    "encoder_scale": (0.3, "%", "belt travel per encoder count (as the camera measures it)"),
    "camera_yaw": (0.1, "deg", "belt direction seen by the camera (camera turned about the vertical)"),
    "camera_shift_x": (1.0, "mm", "camera / belt frame shifted along the belt (grasp offsets)"),
    "camera_shift_y": (1.0, "mm", "camera / belt frame shifted across the belt (grasp offsets)"),
    "miss_rate": (5.0, "%", "share of missed grasps"),
}


def robust_mean(values):
    """(10 % trimmed mean, its standard error from the MAD) of a 1-D array."""
    v = np.sort(np.asarray(values, float))
    n = len(v)
    cut = int(0.1 * n)
    core = v[cut:n - cut] if n - 2 * cut >= 3 else v
    sigma = 1.4826 * np.median(np.abs(v - np.median(v)))
    return float(core.mean()), float(sigma / math.sqrt(n)) if n else math.inf


@dataclass
class Channel:
    name: str
    drift: float
    unit: str
    min_n: int = 30
    max_batch_s: float = 120.0
    values: list = field(default_factory=list)
    features: list = field(default_factory=list)
    t_open: float | None = None
    ref_values: list = field(default_factory=list)
    ref_features: list = field(default_factory=list)
    reference: tuple | None = None      # (a, b): expected value a + b·feature
    s_hi: float = 0.0
    s_lo: float = 0.0
    since: list = field(default_factory=list)   # batch residuals since the CUSUM left zero
    batches: list = field(default_factory=list)  # (t, residual mean, se)
    alarm: dict | None = None

    @property
    def k(self):
        return 0.5 * self.drift

    def add(self, value, t, feature=0.0):
        if self.t_open is None:
            self.t_open = t
        self.values.append(float(value))
        self.features.append(float(feature))

    def expected(self, feature):
        a, b = self.reference
        return a + b * np.asarray(feature, float)

    def set_reference(self):
        v, f = np.asarray(self.ref_values), np.asarray(self.ref_features)
        if len(v) < self.min_n:
            return False
        if np.ptp(f) > 0:
            A = np.column_stack([np.ones_like(f), f])
            w = np.ones_like(v)
            for _ in range(5):                           # robust (Huber-like) reweighting
                coef = np.linalg.lstsq(A * w[:, None], v * w, rcond=None)[0]
                r = v - A @ coef
                s = 1.4826 * np.median(np.abs(r)) + 1e-12
                w = np.sqrt(np.minimum(1.0, 2.0 * s / np.maximum(np.abs(r), 1e-12)))
            self.reference = (float(coef[0]), float(coef[1]))
        else:
            self.reference = (robust_mean(v)[0], 0.0)
        return True

    def close_batch(self, t, in_reference: bool):
        """Close the open batch if it is ready; returns the alarm dict if one is raised."""
        n = len(self.values)
        if n < self.min_n and not (n >= 3 and t - (self.t_open or t) >= self.max_batch_s):
            return None
        if in_reference or self.reference is None:
            m, se = robust_mean(self.values)
            if se > self.k / 4 and t - (self.t_open or t) < self.max_batch_s:
                return None
            self.ref_values += self.values
            self.ref_features += self.features
            self.values, self.features, self.t_open = [], [], None
            return None
        r = np.asarray(self.values) - self.expected(self.features)
        m, se = robust_mean(r)
        if se > self.k / 4 and t - (self.t_open or t) < self.max_batch_s:
            return None
        self.values, self.features, self.t_open = [], [], None
        return self._cusum(t, m, se)

    def _cusum(self, t, m, se):
        self.batches.append((t, m, se))
        was_zero = self.s_hi == 0.0 and self.s_lo == 0.0
        self.s_hi = max(0.0, self.s_hi + m - self.k)
        self.s_lo = max(0.0, self.s_lo - m - self.k)
        if was_zero:
            self.since = []
        if self.s_hi > 0 or self.s_lo > 0:
            self.since.append((m, se))
        else:
            self.since = []
        if self.alarm is None and max(self.s_hi, self.s_lo) > 2 * self.k:
            used = self.since[1:] if len(self.since) > 1 else self.since   # the first batch
            ms = np.array([x for x, _ in used])                          # may straddle the onset
            ses = np.array([s for _, s in used])
            est, est_se = float(ms.mean()), float(math.sqrt(np.sum(ses ** 2)) / len(ses))
            self.alarm = {"channel": self.name, "t_s": t, "change": est, "ci95": 1.96 * est_se,
                          "unit": self.unit, "batches": len(ms)}
            return self.alarm
        return None


class DriftWatch:
    """Online drift estimates from a running :class:`runtime.pipeline.Sorter`.

    ``frame(enc, u, v, h, det_track, retired, t_s)`` after each frame; ``outcome(msg, target)``
    for each pick outcome. ``alarms`` lists the alarms raised (each once per channel)."""

    def __init__(self, cal, reference_s: float = 600.0, min_sightings: int = 4):
        from runtime.transform import FrameTransform
        self.tf = cal if isinstance(cal, FrameTransform) else FrameTransform(cal)
        self.reference_s = float(reference_s)
        self.min_sightings = int(min_sightings)
        self.channels = {n: Channel(n, d, u) for n, (d, u, _) in CHANNELS.items()}
        self.channels["miss_rate"].min_n = 200
        self.tracks: dict[int, list] = {}
        self.t0 = None
        self.t = None
        self.alarms: list[dict] = []

    def _in_reference(self):
        return self.t - self.t0 < self.reference_s

    def frame(self, enc, u, v, h, det_track, retired, t_s):
        if self.t0 is None:
            self.t0 = t_s
        self.t = t_s
        det = np.asarray(det_track)
        keep = det >= 0
        if keep.any():
            pts, _ = self.tf.pixels_to_belt(np.asarray(u, float)[keep], np.asarray(v, float)[keep],
                                            np.asarray(h, float)[keep])
            for tid, p, hh in zip(det[keep].tolist(), pts.tolist(), np.asarray(h, float)[keep].tolist(),
                                  strict=False):
                self.tracks.setdefault(tid, []).append((int(enc), p[0], p[1], hh))
        ids = getattr(retired, "ids", None)
        ids = ids.tolist() if ids is not None else [r.id for r in retired]
        for tid in ids:
            self._track_done(self.tracks.pop(int(tid), None))
        if len(self.tracks) > 5000:               # tracks that never retired (spurious)
            for tid in list(self.tracks)[:1000]:
                del self.tracks[tid]
        self._close_batches()

    def _track_done(self, s):
        if s is None or len(s) < self.min_sightings:
            return
        a = np.asarray(s, float)
        d = self.tf.travel_mm(a[:, 0].astype(np.int64), int(a[0, 0]))
        d = d - d.mean()
        if np.ptp(d) < 100.0:                     # too short a stretch to measure a slope
            return
        x, y = a[:, 1] - a[:, 1].mean(), a[:, 2] - a[:, 2].mean()
        dd = float(d @ d)
        self.channels["encoder_scale"].add(100.0 * (float(d @ x) / dd - 1.0), self.t, feature=a[:, 3].mean())
        self.channels["camera_yaw"].add(math.degrees(math.atan(float(d @ y) / dd)), self.t)

    def outcome(self, msg, target=None):
        if self.t is None:
            return
        res = msg.get("result")
        if res in ("success", "miss"):
            self.channels["miss_rate"].add(100.0 if res == "miss" else 0.0, self.t)
        off = msg.get("grasp_offset_mm")
        if off is not None and len(off) >= 2:
            self.channels["camera_shift_x"].add(off[0], self.t)
            self.channels["camera_shift_y"].add(off[1], self.t)

    def _close_batches(self):
        in_ref = self._in_reference()
        for ch in self.channels.values():
            if not in_ref and ch.reference is None and ch.ref_values:
                ch.set_reference()
            alarm = ch.close_batch(self.t, in_ref)
            if alarm is not None:
                alarm["meaning"] = CHANNELS[ch.name][2]
                alarm["message"] = (f"drift: {ch.name} changed by {alarm['change']:+.3g} ± "
                                    f"{alarm['ci95']:.2g} {ch.unit} (95 %) — {alarm['meaning']}")
                self.alarms.append(alarm)
                log.warning("%s", alarm["message"])

    def summary(self) -> dict:
        out = {"alarms": [a["message"] for a in self.alarms]}
        for name, ch in self.channels.items():
            last = ch.batches[-1] if ch.batches else None
            out[name] = {"reference": ch.reference, "last_batch": last and {"t_s": last[0],
                         "change": last[1], "se": last[2]}, "cusum": max(ch.s_hi, ch.s_lo)}
        return out
