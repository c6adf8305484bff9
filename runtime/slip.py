"""The belt's travel as the camera sees it, against the encoder's (a slipping encoder wheel).

Every frame the tracker predicts each known lump at its last sighting carried by the encoder's
travel since. When the wheel slips the counter falls behind the belt and every lump in view is
found ahead of its prediction by one and the same amount: the travel the counter lost over the
frame. :func:`travel_error` measures it from the confirmed lumps in view — the displacement
along the belt of each detection against each lump's prediction, taken from pairs that agree
across the belt (y), in height and in radius, the amount most of them agree on (a cluster of
``CLUSTER_MM``), its median — and :class:`SlipWatch` keeps the account: the correction the
sorter adds to the encoder's travel (one correction, shared by the tracker, the belt motion and
the targets), the counter's rate against the belt's while it slips, and whether any slip went
unmeasured (the encoder disagreed with a belt no lump in view could show).

A correction is applied only when it stands out of the latch jitter and the lumps' own scatter
(``APPLY_MM``); on a belt whose encoder is right the per-frame error is the latch jitter (σ 0.7
mm between two latches) and perception's parallax (≈ 2 % of a step), far below it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from runtime import slip_native

log = logging.getLogger(__name__)

APPLY_MM = 8.0        # a frame's travel error at least this (mm) …
APPLY_SHARE = 0.05    # … and this share of the count's step is a slip, corrected (a 3 m/s
                      # belt's 430 mm steps: the parallax's scatter read as −13 mm slips)
CLUSTER_MM = 3.0      # pairs within this of each other agree on one travel error
Y_TOL_MM = 6.0        # a lump and a detection agree across the belt within this
MIN_PAIRS = 2         # at least this many lumps must agree …
MIN_SHARE = 0.5       # … and this share of the lumps that had a pair at all
SEARCH_MIN_MM = 60.0  # the travel error searched: ± the larger of this and …
SEARCH_STEP = 1.2     # … this × the belt's last frame step, …
SEARCH_MAX_MM = 100.0  # … never more (a 3 m/s belt's 430 mm steps: lumps paired with their
                       # neighbours made a slip of nothing, 5 more lumps lost)
PARALLAX_STEP_MM = 10.0   # pairs of lumps moved at least this …
PARALLAX_HEIGHT_MM = 10.0  # … and at least this tall teach the lumps' parallax, …
PARALLAX_SAMPLES = 512     # … the last this many of them …
PARALLAX_MIN = 30          # … once there are this many
RATE_FRAMES = 5            # a slip's rate: the count's travel over the belt's, this many frames
LEARN_EVERY = 4            # a frame the count agrees with the belt's motion is measured this seldom
QUIET_MM = 4.0             # … the count agrees: within this of the belt motion's prediction


def travel_error(pred_xy, moved, pred_hr, det_xy, det_hr, search_mm: float, tol_abs, tol_rel,
                 parallax_per_mm: float = 0.0, min_pairs: int = MIN_PAIRS):
    """(travel error mm or None, rows of the lumps that agree on it, their parallax samples)
    of one frame.

    ``pred_xy`` (n, 2): the lumps' positions predicted by the encoder's travel, ``moved`` (n,)
    that travel since each one's last sighting; ``pred_hr`` (n, 2) their last height and
    radius; ``det_xy`` (m, 2), ``det_hr`` (m, 2) the frame's detections. A pair is a lump and
    a detection within ``Y_TOL_MM`` across the belt, ``search_mm`` along it, height and radius
    within the tracker's tolerances (``tol_abs``, ``tol_rel``: arrays of two). A lump's
    measured displacement is its belt's travel × (1 − ``parallax_per_mm`` × its height) (a
    blob's centroid is pulled towards the camera's nadir by the lump's visible sides: the
    taller, the more); each pair's error is the belt's travel so implied less the encoder's.
    The frame's error is the median of the largest cluster of pair errors of width
    ``CLUSTER_MM``, each lump counted once; None when fewer than ``min_pairs`` lumps, or fewer
    than ``MIN_SHARE`` of those with a pair, agree (while a slip is known one lump is enough:
    :attr:`SlipWatch.min_pairs`). The samples: (1 − measured / encoder displacement) / height
    of the agreeing pairs in the order of their errors, what the parallax is learnt from on
    frames the encoder is right. Compiled (:mod:`runtime.slip_native`) when it can be, else
    :func:`travel_error_numpy` (the same results)."""
    none = None, np.empty(0, dtype=np.int64), np.empty(0)
    if not len(pred_xy) or not len(det_xy):
        return none
    kernel = slip_native.load()
    if kernel is not None:
        got = kernel(pred_xy, moved, pred_hr, det_xy, det_hr,
                     [search_mm, Y_TOL_MM, tol_abs[0], tol_abs[1], tol_rel[0], tol_rel[1],
                      parallax_per_mm, CLUSTER_MM, min_pairs, MIN_SHARE, PARALLAX_STEP_MM,
                      PARALLAX_HEIGHT_MM])
        if got is not NotImplemented:
            return none if got is None else got
    return travel_error_numpy(pred_xy, moved, pred_hr, det_xy, det_hr, search_mm, tol_abs,
                              tol_rel, parallax_per_mm, min_pairs)


def travel_error_numpy(pred_xy, moved, pred_hr, det_xy, det_hr, search_mm: float, tol_abs,
                       tol_rel, parallax_per_mm: float = 0.0, min_pairs: int = MIN_PAIRS):
    """:func:`travel_error` in numpy (the compiled kernel's reference and fallback; the errors
    sorted stably, as the kernel does)."""
    none = None, np.empty(0, dtype=np.int64), np.empty(0)
    if not len(pred_xy) or not len(det_xy):
        return none
    dx = det_xy[None, :, 0] - pred_xy[:, None, 0]
    ok = (np.abs(dx) <= search_mm) & (np.abs(det_xy[None, :, 1] - pred_xy[:, None, 1]) <= Y_TOL_MM)
    ti, di = ok.nonzero()           # the pairs near enough; then alike in height and radius
    for k in range(2):
        alike = (np.abs(det_hr[di, k] - pred_hr[ti, k])
                 <= np.maximum(tol_abs[k], tol_rel[k] * pred_hr[ti, k]))
        ti, di = ti[alike], di[alike]
    lumps = len(np.unique(ti))
    if lumps < min_pairs:
        return none
    measured = dx[ti, di] + moved[ti]
    height = pred_hr[ti, 0]
    d = measured / (1.0 - parallax_per_mm * height) - moved[ti]
    order = np.argsort(d, kind="stable")
    d, ti, measured, height = d[order], ti[order], measured[order], height[order]
    hi = np.searchsorted(d, d + CLUSTER_MM, side="right")
    best = int(np.argmax(hi - np.arange(len(d))))
    sel = slice(best, hi[best])
    agree = np.unique(ti[sel])
    if len(agree) < min_pairs or len(agree) < MIN_SHARE * lumps:
        return none
    m, h = moved[ti[sel]], height[sel]
    use = (np.abs(m) >= PARALLAX_STEP_MM) & (h >= PARALLAX_HEIGHT_MM)
    samples = (1.0 - measured[sel][use] / m[use]) / h[use]
    return float(np.median(d[sel])), agree, samples


def _fell_short(counted_mm: float, moved_mm: float) -> bool:
    """A frame's count fell short of the belt's travel, and is not the last count repeated: a
    slipping wheel (standing, the count moves by its latch jitter), not a repeated latch
    (exactly 0) nor a catch-up (more than the belt)."""
    return counted_mm != 0.0 and moved_mm != 0.0 and abs(counted_mm / moved_mm) < 1.0


def median(values: np.ndarray) -> float:
    """``np.median`` of a 1-d float array, bit for bit, without its checks (the two middle
    values of a partition, their mean as numpy takes it: (a + b) / 2)."""
    n = len(values)
    k = n // 2
    if np.isnan(values).any():
        return float(np.median(values))      # NaN, as numpy's
    if n % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2.0)


@dataclass
class SlipWatch:
    """The account of the encoder's travel against the camera's.

    ``correction_mm``: the travel the counter lost in all (added to the encoder's travel);
    ``frames``: frames corrected by a measurement; ``largest_mm``: the largest correction of
    one frame; ``rate``: the counter's travel per mm of belt while it slips (1 when it does
    not: what a controller's own count will read). A frame of a slip in which no error can be
    measured (too few lumps in view agree) is given the belt's last step (``extrapolated``: the
    belt moves on as it did, the count is what misbehaves; carried at the rate instead, a stale
    latch's rate of ~0 made guesses of metres); the
    next measurement on a lump seen before that gap corrects what the guess missed (the lumps
    tell the whole travel since their last sighting; one the tracker carried through the gap
    was within its gate of the guess). The measured error is taken net of the
    lumps' parallax (``parallax_per_mm``, learnt on the frames the encoder is right; left in,
    the 30 % slip of ``studies.bench.stream_sweep`` was corrected 100 mm short of 1,264). A
    gap that no lump seen before it bridges leaves the travel over it unknown: ``unbridged``
    (frames) and ``unbridged_mm`` (what was guessed over them, the size of the doubt) — the
    lumps' positions are not known, and the run is not to be trusted."""

    correction_mm: float = 0.0
    frames: int = 0
    extrapolated: int = 0
    largest_mm: float = 0.0
    rate: float = 1.0
    slipping: bool = False
    unbridged: int = 0
    unbridged_mm: float = 0.0
    parallax_per_mm: float = 0.0   # a lump's measured step is short of the belt's by this × h
    episodes: list = field(default_factory=list)    # [first frame, last frame, mm] per slip
    _samples: np.ndarray = field(default_factory=lambda: np.empty(0))   # the last frames'
                                                                        # parallax samples
    _steps: list = field(default_factory=list)      # (count's, belt's step) of the slip's frames
    _gap: list | None = None                        # [first frame, frames, mm] of a gap

    def frame(self, error_mm, oldest_seen, counter_step_mm: float, frame, samples=(),
              belt_step_mm: float = 0.0) -> float:
        """The correction (mm) to add to this frame's encoder travel: the measured error
        ``error_mm`` (None: not measurable; ``oldest_seen``: the first frame that saw one of
        the lumps that agreed on it — one the tracker carried through a gap bridges it;
        ``samples``: their parallax samples) when it is a slip; over an unmeasured frame of a
        slip the belt's step expected (``belt_step_mm``, its last scaled by the frames'
        intervals) less the count's; else 0."""
        if error_mm is None:
            if not self.slipping:
                return 0.0
            guess = belt_step_mm - counter_step_mm
            self._gap = self._gap or [frame, 0, 0.0]
            self._gap[1] += 1
            self._gap[2] += guess
            self.extrapolated += 1
            return self._account(guess, frame)
        if self._gap is not None:
            if oldest_seen >= self._gap[0]:      # no lump seen before the gap: not bridged
                self.unbridged += self._gap[1]
                self.unbridged_mm += abs(self._gap[2])
            self._gap = None
        if abs(error_mm) < self._apply_mm(counter_step_mm):
            self.slipping, self.rate = False, 1.0
            self._learn_parallax(samples)
            return 0.0
        self.frames += 1
        self.largest_mm = max(self.largest_mm, abs(error_mm))
        if not self.slipping:
            self.episodes.append([frame, frame, 0.0])
            self._steps.clear()
        # the rate over the slip's last RATE_FRAMES frames, from its second on (or its first,
        # when the count moved there but fell short: :attr:`unconfirmed`): a latch that
        # repeated the last count once (the encoder itself right) read as a rate of 0, then of
        # 2 on its catch-up, and a pick planned at either missed
        self._steps.append((counter_step_mm, counter_step_mm + error_mm))
        del self._steps[:-RATE_FRAMES]
        counted, moved = (sum(c) for c in zip(*self._steps, strict=True))
        if (len(self._steps) > 1 or _fell_short(*self._steps[0])) and abs(moved) > APPLY_MM:
            self.rate = min(2.0, max(0.05, counted / moved))
        self.slipping = True
        return self._account(error_mm, frame)

    def _learn_parallax(self, samples) -> None:
        """Learn the lumps' parallax (per mm of height) from the pairs of a frame the encoder
        is right: the median of the last ``PARALLAX_SAMPLES`` samples, once there are
        ``PARALLAX_MIN`` (before, 0). In the simulator κ/H = 0.4 / 900 mm: a 60 mm lump's
        measured step is 2.7 % short of the belt's."""
        if not len(samples):
            return
        r = np.concatenate([self._samples, np.asarray(samples, float)])[-PARALLAX_SAMPLES:]
        self._samples = r
        if len(r) >= PARALLAX_MIN:
            self.parallax_per_mm = median(r)

    def propose(self, error_mm, counter_step_mm: float, belt_step_mm: float = 0.0) -> float:
        """What :meth:`frame` would return for this frame, changing nothing (the sorter tests
        the reading with it before the frame is taken)."""
        if error_mm is None:
            return belt_step_mm - counter_step_mm if self.slipping else 0.0
        return error_mm if abs(error_mm) >= self._apply_mm(counter_step_mm) else 0.0

    @staticmethod
    def _apply_mm(counter_step_mm: float) -> float:
        """The least error (mm) of a frame that is a slip."""
        return max(APPLY_MM, APPLY_SHARE * abs(counter_step_mm))

    @property
    def unconfirmed(self) -> bool:
        """A slip seen on one frame only whose count is the last one repeated, or ran ahead: a
        wheel that stopped at the last latch, or a latch that repeated the last count once while
        the encoder went on (its next frame catches up), or that catch-up. The sorter neither plans nor
        amends until the next frame tells (planned from the stale latch with the camera's
        travel, picks were a frame's travel off: 72–263 mm). Any other count short of the
        belt is a wheel slipping (or standing: its latch jitter) from that frame on, taken at
        once at that frame's rate (waiting a frame, a pick in flight whose grasp came before
        the next frame missed by 74–134 mm when the wheel stopped)."""
        return self.slipping and len(self._steps) < 2 and not _fell_short(*self._steps[0])

    @property
    def min_pairs(self) -> int:
        """Lumps that must agree on a frame's error: ``MIN_PAIRS``, one while a slip is known
        (its rate says what to expect; a lump seen is better than a guess)."""
        return 1 if self.slipping else MIN_PAIRS

    def _account(self, mm: float, frame) -> float:
        self.correction_mm += mm
        ep = self.episodes[-1]
        ep[1], ep[2] = frame, ep[2] + mm
        return mm

    def summary(self) -> dict:
        return {"correction_mm": round(self.correction_mm, 1), "frames": self.frames,
                "extrapolated_frames": self.extrapolated, "largest_mm": round(self.largest_mm, 1),
                "unbridged_frames": self.unbridged, "unbridged_mm": round(self.unbridged_mm, 1),
                "episodes": [[a, b, round(mm, 1)] for a, b, mm in self.episodes]}
