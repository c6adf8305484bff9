"""The sorter's per-frame entry point: validate → sieve → transform → de-duplicate → queue.

:class:`Sorter` never raises from :meth:`Sorter.frame`: bad input is dropped and counted in
``Sorter.dropped`` by reason:

``type`` (a column is not numeric / shapes differ), ``encoder`` (the frame's reading is not an
integer, or outside the counter's range: the whole frame is dropped), ``glitch`` (the reading
implies an impossible belt acceleration, :mod:`runtime.belt_motion`: the whole frame is
dropped), ``flood`` (a frame with implausibly many detections, :meth:`Sorter._flood`: the whole
frame is dropped), ``nonfinite`` (NaN/inf
in u, v, radius or height),
``out_of_image`` (centroid outside the image), ``radius`` (≤ 0 or larger than the image),
``height`` (below 0 or above ``max_height_mm``), ``edge`` (cut by the image edge: the sieve),
``projection`` (the ray misses the belt plane), ``lens`` (the centroid lies outside the lens's
valid region, docs/spec.md §13: never mapped), ``internal`` (a bug: counted, not raised).

Detections are pixel centroids (u, v) with ``radius_px`` (the blob's extent radius), the
estimated top-surface height (mm) and a class code (int, −1 unknown), one frame at a time with
the frame's encoder reading.
"""
from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field, replace

import numpy as np

from calib.calfile import Calibration
from runtime import framerate, slip
from runtime.belt_motion import BeltMotion, BeltMotionLimits, ReadingOffset
from runtime.paper_rule import PaperDedup
from runtime.picks import Pick
from runtime.tracker import BeltTracker
from runtime.tracks import FIRST_FRAME, LAST_TRAVEL
from runtime.tracker_config import TrackerConfig, tracker_config_from_calibration
from runtime.motion import MotionLimits
from runtime.safety import SafetyGate, SafetyLimits
from runtime.sieve import r_max_px_for, sieve_paper
from runtime.targeting import Q_XI, TargetQueue
from runtime.transform import FrameTransform

log = logging.getLogger(__name__)

MAX_PENDING_FRAMES = 32     # retired lumps' final estimates reach the queue at most this late
STEP_FRAMES = 3             # the frame-rate check uses the largest belt step of this many frames
GAP_INTERVALS = 4.0         # a frame this many usual frame intervals after the last is a pause
GAP_MIN_S = 0.5             # … when at least this long
AMEND_MM = 5.0              # a pick in flight whose count at the grasp is this far off: amended
POSTPONE_MM = 10.0          # while the wheel slips, a grasp that may end this far off unamended
                            # is postponed (Sorter._postponed; at AMEND_MM most grasps of a 60 %
                            # slip were, and a robot that picks all it can picked a lump fewer) …
AFTER_FRAME_S = 0.01        # … to this long after a frame (its amendment then reaches it)
LOST_WINDOW_FRAMES = 20     # confirmed lumps not seen where the encoder puts them, within …
LOST_ALARM = 3              # … this many frames: the encoder and the belt disagree
UNSEEN_SHARE = 0.45         # known lumps in view unseen more often than this (of their chances) …
UNSEEN_MIN = 20             # … and at least this often in LOST_WINDOW_FRAMES frames, …
UNSEEN_FRAMES = 40          # … this many frames in a row: not one camera's view of one belt
FLOOD_FACTOR = 4.0          # a frame with more detections than this × the most of …
FLOOD_FRAMES = 10           # … the last frames (at least ``FLOOD_MIN``) is a flood of blobs
FLOOD_MIN = 60

DROP_REASONS = ("type", "encoder", "glitch", "flood", "nonfinite", "out_of_image", "radius",
                "height", "edge", "projection", "lens", "duplicate", "internal")


@dataclass
class FrameResult:
    """What one frame produced: track id per kept detection (−1 dropped), newly confirmed
    track ids, lumps that left the field (:class:`runtime.tracks.Retired`), expired targets."""

    det_track: np.ndarray
    confirmed: list = field(default_factory=list)
    retired: object = ()        # iterable of Retired (a RetiredBatch in track mode)
    expired: list = field(default_factory=list)


def _copies(u, v):
    """Mask of the detections of one frame at exactly the pixel of an earlier one (a message
    or row sent twice: two lumps cannot share a centroid); None when there are none."""
    us = np.sort(u)
    if not (us[1:] == us[:-1]).any():    # no two u alike (the usual frame): no pixel twice
        return None
    order = np.lexsort((v, u))
    same = (np.diff(u[order]) == 0) & (np.diff(v[order]) == 0)
    if not same.any():
        return None
    mask = np.zeros(len(u), dtype=bool)
    mask[order[1:][same]] = True
    return mask


def _empty():
    return FrameResult(np.empty(0, dtype=np.int64))


class Sorter:
    """Runtime state for one line: calibration, sieve, tracker (ours) or Eq. 18 (paper), queue.

    sieve: "bbox" (default) or "paper" (centroid in [r, L − r] with ``r_max_mm``);
    dedup: "track" (default) or "paper" (Eq. 18 with ``paper_delta_mm``; no fusion, a target per
    accepted detection). ``pick_classes``: class codes to send to the robot (None = all);
    ``with_queue=False`` skips targeting (replay of belt positions only). ``backend``: the
    tracker's "c" kernel (built on first use), "numpy", or "auto" (C when it can be built).
    ``robots``: calibrations of further robots downstream on the same belt and camera (robot
    1, 2, …; robot 0 is ``cal``), each with its own target queue; a lump goes to one robot only.
    ``belt_motion``: limits of :class:`runtime.belt_motion.BeltMotion`. Belt speed comes only from
    encoder readings with time stamps (``t_s``): without them no intercept is planned.
    ``scheduler``: e.g. :class:`runtime.scheduler.HorizonScheduler` (default None: most urgent
    first).
    """

    def __init__(self, cal: Calibration, sieve: str = "bbox", dedup: str = "track",
                 tracker_config: TrackerConfig | None = None, r_max_mm: float = 100.0,
                 paper_delta_mm: float = 10.0, max_height_mm: float = 400.0,
                 sieve_margin_px: float = 1.0, safety: SafetyLimits | None = None,
                 motion: MotionLimits | None = None, pick_classes=None, with_queue: bool = True,
                 record: bool = False, backend: str = "auto", robots=(),
                 belt_motion: BeltMotionLimits | None = None, scheduler=None):
        if sieve not in ("bbox", "paper") or dedup not in ("track", "paper"):
            raise ValueError("sieve must be 'bbox' or 'paper', dedup 'track' or 'paper'")
        self.cal = cal
        self.tf = FrameTransform(cal)
        if not self.tf.has_camera:
            raise ValueError("the calibration has no camera_to_belt/camera: it cannot use detections")
        self.sieve, self.dedup = sieve, dedup
        self.max_height_mm = float(max_height_mm)
        self.sieve_margin_px = float(sieve_margin_px)
        self.r_max_px = r_max_px_for(r_max_mm, self.tf)
        self.w, self.h = self.tf.image_size
        x_lo, x_hi, _, _ = self.tf.image_belt_extent(0.0)
        cfg = tracker_config or tracker_config_from_calibration(cal)
        self.tracker = BeltTracker(self.tf.f_mm_per_count, (x_lo, x_hi), cfg, cal.encoder_bits,
                                   cal.encoder_signed, record=record, backend=backend,
                                   in_view=self.wholly_in_view)
        self.paper = PaperDedup(self.tf.f_mm_per_count, paper_delta_mm, cal.encoder_bits,
                                cal.encoder_signed) if dedup == "paper" else None
        self.paper_targets: list = []      # (label, frame, encoder, x, y, h, r, cls)
        self.record = record
        self.paper_members: list = []     # per kept detection: (key, label) when record
        self.gate = SafetyGate(cal, safety or SafetyLimits(max_height_mm=max_height_mm))
        self.queues = [TargetQueue(self.tf, self.gate, motion, pick_classes)] if with_queue else []
        for rc in robots if with_queue else ():
            self.queues.append(_queue_for(rc, cal, motion, pick_classes, safety, max_height_mm))
        self.queue = self.queues[0] if self.queues else None
        self.r_max_mm = float(r_max_mm)
        self.scheduler = scheduler
        if scheduler is not None:
            for q in self.queues:
                scheduler.prepare(q)          # its tables now, not in the first decision
        self._pending: list = []          # retired lumps' final estimates not yet in the queue
        self.dropped = {r: 0 for r in DROP_REASONS}
        self.flagged = {"side_cut": 0, "frame_gaps": 0, "lost_lumps": 0, "counter_jumps": 0,
                        "floods": 0, "unseen_lumps": 0, "clock_steps": 0,
                        "amended_picks": 0, "withdrawn_picks": 0}
        self._seen_window: list = []       # (known lumps missed, seen) of the last frames
        self._seen_sums = [0, 0]
        self._unseen_run = 0               # frames in a row with known lumps unseen too often
        self._counts: list = []            # detections of the last frames (not floods)   # worth knowing
        self._flood_run = 0                # floods in a row (a level held this long is the belt's)
        # validation box of (u, v, radius_px, height): NaN fails every comparison
        self._lo = np.array([[0.0], [0.0], [1e-9], [0.0]])
        self._hi = np.array([[self.w - 1.0], [self.h - 1.0], [float(max(self.w, self.h)) - 1e-9],
                             [self.max_height_mm]])
        m = self.sieve_margin_px            # + the bounding box along the belt (image u)
        self._lo6 = np.vstack([self._lo, [[m], [-np.inf]]])
        self._hi6 = np.vstack([self._hi, [[np.inf], [self.w - 1.0 - m]]])
        self.frames = 0
        bits = int(cal.encoder_bits)             # readings a counter of these bits can give
        signed = cal.encoder_signed
        self._enc_lo, self._enc_hi = (-(1 << bits - 1), 1 << bits - 1) if signed else (0, 1 << bits)
        self.motion = BeltMotion(belt_motion)
        self.reading_offset = ReadingOffset(self.motion.limits.jitter_mm)
        self._motion_x = 0.0               # travel (mm) at the last accepted reading
        self._motion_enc = None            # that reading
        self._steps: list = []             # belt travel of the last frames (mm)
        self._resyncs = 0
        self._tracked_frames = 0           # frame count at the last frame the tracker took
        self._min_hits = cfg.min_hits      # the configured confirmation
        # where the largest lump (as tall as it is wide) is wholly in view, along the belt
        lo_h, hi_h, _, _ = self.tf.image_belt_extent(self.r_max_mm)
        self._window_mm = (hi_h - lo_h) - 2.0 * self.r_max_mm - 2.0 * cfg.edge_margin_mm
        # frames on a belt too fast for it; the fewest sightings confirmed on (None: the
        # configured min_hits throughout)
        self.fast = {"frames": 0, "fps_needed": None, "confirmed_on": None, "step_mm": None}
        self._t_frame = None               # t_s of the last frame taken
        self._lost_frames: list = []       # frames where confirmed lumps were not found
        self._frame_dts: list = []         # the last frame intervals (s)
        self._logged: set = set()          # places whose warning/error was logged already
        self.plan_stats = {"no_speed": 0, "glitch": 0, "cancelled": 0, "postponed": 0}
        self._start_slip_watch()

    def _start_slip_watch(self):
        """The encoder's travel against the camera's (:mod:`runtime.slip`) and the picks in
        flight it may make wrong (:meth:`amendments`)."""
        self.slip = slip.SlipWatch()
        self._last_step_mm = 0.0          # the belt's travel over the last frame (mm)
        self._slip_clock = (None, None)   # t_s of the last two frames the slip watch saw
        self.in_flight: dict = {}         # target → the pick sent, until its grasp or outcome
        self._unbridged_seen = 0          # slip.unbridged when picks in flight were last checked
        self.amend_lead_s = 0.0           # an amendment reaches a grasp this long after its frame
        self._frame_motion = None         # the belt motion before robots' readings since the frame

    # --- input ------------------------------------------------------------------------
    def _columns(self, u, v, radius_px, height_mm, cls):
        try:
            cols = [np.asarray(c, dtype=float).reshape(-1) for c in (u, v, radius_px, height_mm)]
            c = np.asarray(cls).reshape(-1)
            if c.dtype.kind not in "iu":
                cf = c.astype(float)
                c = np.where(np.isfinite(cf) & (np.abs(cf) < 2**62), cf, -1).astype(np.int64)
            else:
                c = c.astype(np.int64, copy=False)
        except (TypeError, ValueError, OverflowError):
            return None
        n = len(cols[0])
        if len(cols[1]) != n or len(cols[2]) != n or len(cols[3]) != n or len(c) != n:
            return None
        return cols, c

    def frame(self, encoder, u, v, radius_px, height_mm, cls, frame=None, t_s=None, keys=None):
        """Process one frame; returns :class:`FrameResult`. Never raises."""
        try:
            # garbage input (inf − inf, …) must not warn, nor raise under np.seterr(all="raise")
            with np.errstate(all="ignore"):
                return self._frame(encoder, u, v, radius_px, height_mm, cls, frame, t_s, keys)
        except Exception as exc:   # a bug must not stop the line: count it, log it, drop the frame
            self._internal_error("frame", exc)
            return _empty()

    def _internal_error(self, where: str, exc: Exception) -> None:
        """Count a bug; log it with its traceback the first time per place (never raised)."""
        self.dropped["internal"] += 1
        if where not in self._logged:
            self._logged.add(where)
            log.error("internal error in Sorter.%s (counted in dropped['internal'], further "
                      "ones not logged): %r", where, exc, exc_info=exc)

    def frame_xyz(self, encoder, camera_xyz, radius_mm, height_mm, cls, frame=None, t_s=None,
                  keys=None):
        """Like :meth:`frame` for camera-frame detections (N,3) mm with radii in mm.

        Each point is projected to its pixel and handled as a pixel detection: back-projecting
        that pixel onto the plane at ``height_mm`` is exactly docs/spec.md §5's "moved along its camera
        ray onto that height", and the sieve needs the pixel anyway. Never raises.
        """
        try:
            p = np.asarray(camera_xyz, dtype=float).reshape(-1, 3)
            r = np.asarray(radius_mm, dtype=float).reshape(-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                ok = p[:, 2] > 0                              # in front of the camera
                uv = np.full((len(p), 2), np.nan)
                if ok.any():
                    uv[ok] = self.cal.camera.project(p[ok])
                r_px = r * self.tf.f_mean_px / p[:, 2]
        except (TypeError, ValueError):
            self.frames += 1
            self.dropped["type"] += 1
            return _empty()
        return self.frame(encoder, uv[:, 0], uv[:, 1], r_px, height_mm, cls, frame, t_s, keys)

    def _frame(self, encoder, u, v, radius_px, height_mm, cls, frame, t_s, keys):
        """The stages: reading → columns → validation and sieve → belt → tracker → queue."""
        self.frames += 1
        frame = self.frames - 1 if frame is None else frame
        encoder = self._reading(encoder)
        if encoder is None:
            self.dropped["encoder"] += 1
            return _empty()
        pause = self._pause(t_s, frame, encoder)
        (u, v, r, h), c = self._parse_or_count(u, v, radius_px, height_mm, cls)
        n_in = len(u)
        if self._flood(n_in, frame, pause):
            self._frame_reading(encoder, t_s, 0.0)
            return _empty()
        idx = self._kept(u, v, r, h) if n_in else None
        if idx is not None:
            u, v, r, h, c = u[idx], v[idx], r[idx], h[idx], c[idx]
        copies = _copies(u, v) if len(u) > 1 else None
        if copies is not None:                   # a detection sent twice: one lump, not two
            self.dropped["duplicate"] += int(copies.sum())
            idx = (np.arange(n_in) if idx is None else idx)[~copies]
            u, v, r, h, c = u[~copies], v[~copies], r[~copies], h[~copies], c[~copies]
        pts, depth = self.tf.pixels_to_belt(u, v, h)
        okp = depth == depth                 # not NaN
        if not okp.all():
            lens = int(self.tf.outside_lens(u, v).sum())
            if lens:
                self._once("lens", "detections outside the lens's valid region (%.1f px around the "
                           "principal point) are dropped, not mapped", self.tf.valid_radius_px)
            self.dropped["lens"] += lens
            self.dropped["projection"] += int((~okp).sum()) - lens
            if idx is None:
                idx = np.arange(n_in)
            pts, depth, r, h, c, idx = pts[okp], depth[okp], r[okp], h[okp], c[okp], idx[okp]
        r_mm = self.tf.radius_px_to_mm(r, depth)
        if idx is None:
            idx = slice(None)
            sub_keys = keys
        else:
            sub_keys = None if keys is None else [keys[i] for i in idx]
        slip_mm, commit = (0.0, None) if self.dedup == "paper" else self._slip_of_frame(
            pts, h, r_mm, encoder, frame, t_s)
        if self._frame_reading(encoder, t_s, slip_mm) is None:
            return _empty()
        if commit is not None:
            commit()
        if self.dedup == "paper":
            return self._paper(pts, h, r_mm, c, encoder, frame, idx, n_in, sub_keys)
        return self._track(pts, h, r_mm, c, encoder, frame, idx, n_in, sub_keys, slip_mm, pause)

    def _track(self, pts, h, r_mm, c, encoder, frame, idx, n_in, sub_keys, slip_mm, pause):
        """The tracker's stage (its travel corrected by ``slip_mm``), its alarms, the queue."""
        if slip_mm:
            self.tracker.correct_travel(slip_mm)
        T_before, id_before = self.tracker.T, self.tracker.next_id
        det, confirmed, retired = self.tracker.update(pts[:, :2], h, r_mm, c, encoder, frame, sub_keys)
        frames = self.frames - self._tracked_frames   # > 1 after dropped frames
        self._tracked_frames = self.frames
        if self.motion.stats["resyncs"] != self._resyncs:   # the estimate restarted: that
            self._resyncs = self.motion.stats["resyncs"]     # jump is not a step
        elif not pause:                     # nor is the belt's travel over a pause
            self._frame_rate_check((self.tracker.T - T_before) / frames)
        if isinstance(idx, slice):
            det_track = det
        else:
            det_track = np.empty(n_in, dtype=np.int64)
            det_track.fill(-1)
            det_track[idx] = det
        self._track_alarms(det, id_before, frame)
        res = FrameResult(det_track, confirmed, retired)
        if self.queue is not None:
            self._queue(res)
        return res

    def _frame_reading(self, encoder: int, t_s, slip_mm: float):
        """The frame's reading with the travel the counter lost over the frame (``slip_mm``,
        measured by the camera), fed to the belt motion; None when the frame is dropped for it
        (counted: ``glitch``, an impossible one)."""
        if slip_mm and self._frame_motion is not None:
            # robots' readings fed since the last frame counted a slipping wheel's count: the
            # belt motion before them (a wheel standing from mid-frame: readings a few mm short
            # bent it, the frame that measured 63 mm lost was refused, the slip went unseen and
            # every later pick was 500 mm off)
            self.motion, self.reading_offset, self._motion_x, self._motion_enc = self._frame_motion
        self._frame_motion = None
        if not self._reading_ok(encoder, t_s, slip_mm):
            self.dropped["glitch"] += 1
            return None
        return encoder

    def _slip_of_frame(self, pts, h, r_mm, encoder: int, frame, t_s):
        """(The travel in mm the encoder's count lost over this frame as the camera sees it,
        when it is a slip, else 0; the call that books it, once the frame is taken, or None).
        The lumps in view all found ahead of where the count puts them
        (:func:`runtime.slip.travel_error`); :class:`runtime.slip.SlipWatch` keeps the account.
        Measured while a slip is known, when the count's step is not the belt's last
        (:meth:`_expected_step`), and every ``slip.LEARN_EVERY`` frames (the lumps' parallax);
        else the frame costs nothing (it cost 0.3–0.5 ms a frame measured on every one)."""
        tr = self.tracker
        if tr.last_encoder is None:
            return 0.0, None
        T_counter = tr.predicted_travel(encoder)
        step = T_counter - tr.T
        t_last, t_before = self._slip_clock
        self._slip_clock = (None if t_s is None else float(t_s), t_last)
        belt_step = self._expected_step(t_s, t_last, t_before)
        if (not self.slip.slipping and self.frames % slip.LEARN_EVERY and belt_step is not None
                and abs(step - belt_step) < slip.QUIET_MM):
            self._last_step_mm = step
            return 0.0, None
        belt_step = self._last_step_mm if belt_step is None else belt_step
        last = tr.last_sightings()
        error, oldest, samples = None, None, ()
        if len(last) and len(pts):
            pred_xy = np.column_stack([last[:, 0] + T_counter, last[:, 1]])
            moved = T_counter - tr.tracks.floats[:tr.tracks.size, LAST_TRAVEL]
            search = min(slip.SEARCH_MAX_MM, max(slip.SEARCH_MIN_MM,
                                                 slip.SEARCH_STEP * abs(self._last_step_mm)))
            error, rows, samples = slip.travel_error(
                pred_xy, moved, last[:, 2:4], pts[:, :2], np.column_stack([h, r_mm]), search,
                tr._tol_abs, tr._tol_rel, self.slip.parallax_per_mm, self.slip.min_pairs)
            if error is not None:
                oldest = int(tr.tracks.ints[rows, FIRST_FRAME].min())

        def commit():
            correction = self.slip.frame(error, oldest, step, frame, samples, belt_step)
            self._last_step_mm = step + correction
            if correction and error is not None:
                self._once("slip", "frame %s: the lumps in view are %+.1f mm ahead of where the "
                           "encoder's count puts them (the belt moved %.1f mm, the count %.1f "
                           "mm): the encoder's wheel slips; the belt's travel is taken from the "
                           "camera while they disagree (further frames counted in slip.frames)",
                           frame, correction, step + correction, step)
        return self.slip.propose(error, step, belt_step), commit

    def _expected_step(self, t_s, t_last, t_before):
        """The belt's travel over this frame as its last frame's, scaled by the frames'
        intervals (None when not known). A count's step within ``slip.QUIET_MM`` of it leaves
        no slip to look for (a slip of ``slip.APPLY_MM`` a frame changes it by as much; a
        steady belt's latch jitter by σ 1.2 mm): frames, not the belt motion — robots' readings
        fed to it at a slip's onset (the count standing) bent its prediction to the count's."""
        if t_s is None or t_last is None or t_before is None or not self._last_step_mm:
            return None
        dt, dt_last = float(t_s) - t_last, t_last - t_before
        if not dt > 0 or not dt_last > 0:
            return None
        return self._last_step_mm * dt / dt_last

    def _reading(self, encoder):
        """The frame's reading as an int of this counter's range, or None."""
        if isinstance(encoder, bool) or not isinstance(encoder, (int, np.integer)):
            if not (isinstance(encoder, float) and encoder.is_integer()):
                return None
        encoder = int(encoder)
        return encoder if self._enc_lo <= encoder < self._enc_hi else None

    def _parse_or_count(self, u, v, radius_px, height_mm, cls):
        """Numeric columns; a frame whose columns do not parse counts as ``type`` and is empty."""
        parsed = self._columns(u, v, radius_px, height_mm, cls)
        if parsed is not None:
            return parsed
        try:
            self.dropped["type"] += max(1, len(u))
        except TypeError:
            self.dropped["type"] += 1
        return [np.empty(0)] * 4, np.empty(0, dtype=np.int64)

    def _tests(self, u, v, r, h):
        """(X, C, keep) of detections (N,): the columns u, v, radius_px, height (and, for the
        bbox sieve, u − r, u + r: the belt runs along u), their comparisons with the validation
        box (and the bbox sieve's) and the keep-mask of validation and sieve; NaN fails every
        comparison."""
        n = len(u)
        if self.sieve == "paper":
            X = np.empty((4, n))
            X[0], X[1], X[2], X[3] = u, v, r, h
            C = (X >= self._lo) & (X <= self._hi)
            return X, C, C.all(0) & sieve_paper(u, v, self.r_max_px, (self.w, self.h))
        X = np.empty((6, n))
        X[0], X[1], X[2], X[3] = u, v, r, h
        np.subtract(u, r, out=X[4])
        np.add(u, r, out=X[5])
        C = (X >= self._lo6) & (X <= self._hi6)
        return X, C, C.all(0)

    def _kept(self, u, v, r, h):
        """Indices of the detections that pass validation and the sieve (None: all pass);
        the others are counted by reason."""
        n_in = len(u)
        X, C, oks = self._tests(u, v, r, h)
        n_oks = int(np.count_nonzero(oks))
        all_ok = n_oks == n_in
        if self.sieve == "paper":
            ok = C.all(0)
            if not ok.all():
                self._count_bad(X, ok)
            self.dropped["edge"] += int(ok.sum()) - n_oks
            return None if all_ok else oks.nonzero()[0]
        if not all_ok:
            ok = C[:4].all(0)              # validation rows only (same comparisons)
            n_ok = int(np.count_nonzero(ok))
            if n_ok < n_in:
                self._count_bad(X[:4], ok)
            self.dropped["edge"] += n_ok - n_oks
        vr = X[1] - X[2]
        cut = (vr < self.sieve_margin_px) | (vr + 2 * X[2] > self.h - 1 - self.sieve_margin_px)
        if cut.any():
            self.flagged["side_cut"] += int((cut & oks).sum())
        return None if all_ok else oks.nonzero()[0]

    def wholly_in_view(self, x, y, h, r):
        """Mask (N,): a lump at belt (x, y) mm (the tracker's current belt position), top at
        height ``h`` mm, radius ``r`` mm would pass this sorter's own tests — its centre's
        pixel inside the image and the lens's valid region, its radius in px in range, and the
        sieve (for the bbox sieve: the box ``u ± r_px`` inside the image with the sieve's margin
        along the belt). The tracker asks it before counting a miss (:class:`BeltTracker`'s
        ``in_view``)."""
        u, v, depth = self.tf.belt_to_pixels(np.column_stack([x, y, h]))
        depth[~(depth > 0)] = np.nan            # behind the camera: fails every test
        r_px = self.tf.f_mean_px * np.asarray(r, dtype=float) / depth
        keep = self._tests(u, v, r_px, h)[2]
        if self.tf.valid_radius_px is not None:
            keep &= ~self.tf.outside_lens(u, v)
        return keep

    def _count_bad(self, X, ok):
        """Per-reason counts of the rows that failed validation (rare path)."""
        bad = X[:, ~ok]
        finite = np.isfinite(bad).all(0)
        self.dropped["nonfinite"] += int((~finite).sum())
        b = bad[:, finite]
        inimg = (b[0] >= 0) & (b[0] <= self.w - 1) & (b[1] >= 0) & (b[1] <= self.h - 1)
        self.dropped["out_of_image"] += int((~inimg).sum())
        b = b[:, inimg]
        okr = (b[2] >= self._lo[2, 0]) & (b[2] <= self._hi[2, 0])
        self.dropped["radius"] += int((~okr).sum())
        self.dropped["height"] += int(okr.sum())

    @property
    def belt_speed_mm_s(self):
        """Measured belt speed (mm/s), None while unknown (no time stamps yet)."""
        return self.motion.speed_mm_s()

    def _once(self, key: str, message: str, *args) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.warning(message, *args)

    def _reading_ok(self, encoder: int, t_s, slip_mm: float = 0.0) -> bool:
        """Feed a reading (with the travel its count lost, ``slip_mm``) to the belt motion;
        False when it is a glitch (not to be used)."""
        if self._motion_enc is None:
            x = 0.0
        else:
            x = self._motion_x + float(self.tf.travel_mm(encoder, self._motion_enc)) + slip_mm
        if t_s is None:
            self._once("no_clock", "readings without time stamps (t_s): belt speed unknown, no "
                       "intercepts are planned (belt positions stay valid)")
        elif not self.motion.observe(float(t_s), x):
            return False
        elif self.motion.jump_mm:
            x = self._counter_jumped(x, encoder)
        self._motion_x, self._motion_enc = x, encoder
        return True

    def _counter_jumped(self, x: float, encoder: int) -> float:
        """The belt motion found the counter jumped (a reset to 0, a jump of its count: its
        readings stand off the belt's motion by one amount, and move on with it): the belt did
        not, so its travel (the tracker's and the belt motion's) is carried across the jump as
        the belt moved — lumps keep their tracks (before: every lump in view re-created as a new
        target, one picked twice). Returns the travel at this reading, without the jump."""
        jump, self.motion.jump_mm = self.motion.jump_mm, 0.0
        self.tracker.counter_jumped(jump)
        self.flagged["counter_jumps"] += 1
        self._once("counter_jump", "the encoder's count jumped by %+.0f counts (%+.1f mm) before "
                   "reading %d, while the belt moved on as before: a counter reset or jump, not a "
                   "belt movement; lumps keep their tracks across it (further jumps counted in "
                   "flagged['counter_jumps'])", jump / self.tf.f_mm_per_count, jump, encoder)
        return x - jump

    def _pause(self, t_s, frame, encoder) -> bool:
        """True when this frame comes after a pause of the frames (a camera outage, frames
        lost: ≥ ``GAP_INTERVALS`` usual intervals and ``GAP_MIN_S``): logged once, counted in
        ``flagged['frame_gaps']``. Before, the belt's travel over a 3 s pause was taken for a
        step per frame: 'belt too fast for the frame rate: 1571 mm per frame … frame rate
        needed: 4.0 fps' on a 7 fps stream, and lumps were confirmed on one sighting."""
        prev, self._t_frame = self._t_frame, t_s
        if t_s is None or prev is None:
            return False
        dt, dts = float(t_s) - float(prev), self._frame_dts
        usual = sorted(dts)[len(dts) // 2] if len(dts) >= 3 else None
        if usual is not None and dt >= max(GAP_INTERVALS * usual, GAP_MIN_S):
            if self._clock_step(encoder, dt, frame, prev, t_s):
                return True
            self.flagged["frame_gaps"] += 1
            self._once("pause", "no frame for %.2f s before frame %s (t_s %.3f → %.3f; frames "
                       "come every %.3f s): lumps that passed meanwhile were not seen (further "
                       "pauses counted in flagged['frame_gaps'])", dt, frame, prev, t_s, usual)
            return True
        dts.append(dt)
        if len(dts) > 9:
            del dts[0]
        return False

    def _clock_step(self, encoder, dt, frame, prev, t_s) -> bool:
        """A pause of the frames over which the running belt moved no more than two of its
        usual frame steps: the frames' clock stepped forward (NTP setting a wall clock), no
        frame was lost. Logged once, counted in ``flagged['clock_steps']`` (before: 'no frame
        for 30.14 s … lumps that passed meanwhile were not seen', which none had)."""
        steps, last = self._steps, self.tracker.last_encoder
        if not steps or last is None or max(steps) <= 3.0 * self.motion.limits.jitter_mm:
            return False
        moved = abs(float(self.tf.travel_mm(encoder, last)))
        if moved > 2.0 * max(steps):
            return False
        self.flagged["clock_steps"] += 1
        self._once("clock_step", "the frames' clock stepped forward %.2f s before frame %s (t_s "
                   "%.3f → %.3f) while the belt moved %.0f mm, about one frame's travel: t_s is "
                   "not a monotonic clock (a wall clock set by NTP?); no frame was lost (further "
                   "steps counted in flagged['clock_steps'])", dt, frame, prev, t_s, moved)
        return True

    def _track_alarms(self, det, id_before: int, frame) -> None:
        """Lumps not where the encoder puts them; known lumps unseen too often."""
        tr = self.tracker
        if tr.last_retracted:
            self._lumps_not_where_expected(frame, len(tr.last_retracted))
        missed = tr.last_missed
        # detections on known lumps (−1: suppressed inside a confirmed lump, seen too)
        seen = len(det) - (tr.next_id - id_before)
        w, sums = self._seen_window, self._seen_sums
        w.append((missed, seen))
        sums[0] += missed
        sums[1] += seen
        if len(w) > LOST_WINDOW_FRAMES:
            m0, s0 = w.pop(0)
            sums[0] -= m0
            sums[1] -= s0
        if missed or self._unseen_run:
            self._unseen_share(frame)

    def _unseen_share(self, frame) -> None:
        """Known lumps in view unseen in more than ``UNSEEN_SHARE`` of their chances over the last
        ``LOST_WINDOW_FRAMES`` frames (at least ``UNSEEN_MIN`` misses; a detector misses a few
        per cent), ``UNSEEN_FRAMES`` frames in a row (a lump sitting at the image's edge on a
        slow belt is missed frame after frame for a while; stale latches for a few frames): the
        frames are not one camera's view of this belt — two cameras or streams
        interleaved (each frame sees the other's lumps missing), or an encoder that does not
        follow it. Logged once, counted in ``flagged['unseen_lumps']`` (frames at which it
        held); ``replay --picks`` and ``run`` exit 3. Before: two cameras on one frame counter
        made 557 targets of 300 lumps, 51 of 101 picks missed, exit 0."""
        missed, seen = self._seen_sums
        if missed < UNSEEN_MIN or missed <= UNSEEN_SHARE * (missed + seen):
            self._unseen_run = 0
            return
        self._unseen_run += 1
        if self._unseen_run < UNSEEN_FRAMES:
            return
        self.flagged["unseen_lumps"] += 1
        self._once("unseen", "known lumps in view went unseen %d times against %d sightings in "
                   "the last %d frames, %d frames in a row (frame %s; a detector misses a few per cent): "
                   "the frames "
                   "are not one camera's view of this belt (two cameras or streams interleaved? "
                   "an encoder not on this belt, or slipping?); targets and picks are not to be "
                   "trusted (further frames counted in flagged['unseen_lumps'])", missed, seen,
                   LOST_WINDOW_FRAMES, UNSEEN_FRAMES, frame)

    def _flood(self, n: int, frame, pause: bool) -> bool:
        """True for a frame with implausibly many detections: more than ``FLOOD_FACTOR`` × the
        most of the last ``FLOOD_FRAMES`` frames, and more than ``FLOOD_MIN`` — a flash, a
        sensor fault, a mask gone wrong. Lumps enter the view a belt step at a time, so a real
        frame's count grows by at most the strip that came in; random blobs that dense line up
        by chance from frame to frame (before: 5 frames of 1,000 blobs made 1,030 spurious
        targets and 2 wasted picks). The whole frame is dropped (``dropped['flood']``, counted
        in ``flagged['floods']``, logged once); the lumps in it are seen in the other frames.
        No test until ``FLOOD_FRAMES`` frames are known, nor after a pause of the frames. A
        level held for ``FLOOD_FRAMES`` frames in a row is not a flash but the belt's new load
        (a wave of fine lumps after an empty belt): it is taken from then on, logged once."""
        counts = self._counts
        if pause:
            counts.clear()
        if len(counts) >= FLOOD_FRAMES and n > FLOOD_MIN and n > FLOOD_FACTOR * max(counts):
            self.flagged["floods"] += 1
            if self._flood_run < FLOOD_FRAMES:
                self._flood_run += 1
                self.dropped["flood"] += n
                self._once("flood", "frame %s has %d detections, more than %.0f× the most of "
                           "the last %d frames (%d): a frame flooded with spurious blobs (a flash, "
                           "a sensor or mask fault?), not used (further ones counted in "
                           "flagged['floods'])", frame, n, FLOOD_FACTOR, FLOOD_FRAMES, max(counts))
                return True
            self._once("flood_level", "frame %s: %d frames in a row had more than %.0f× the "
                       "detections before them: taken as the belt's new load from here (the %d "
                       "frames before were not used)", frame, FLOOD_FRAMES, FLOOD_FACTOR,
                       FLOOD_FRAMES)
            counts.clear()
        self._flood_run = 0
        counts.append(n)
        if len(counts) > FLOOD_FRAMES:
            del counts[0]
        return False

    def _lumps_not_where_expected(self, frame, n: int) -> None:
        """Confirmed lumps the tracker took back (not seen where the encoder's travel puts
        them): one now and then is a pair of spurious blobs; ``LOST_ALARM`` frames with them
        within ``LOST_WINDOW_FRAMES`` mean the belt and the encoder disagree (a slipping
        encoder wheel, a wrong scale): logged once, counted in ``flagged['lost_lumps']``.
        Before, an encoder under-counting by 30 % for 60 frames lost 13 of 300 lumps with no
        word."""
        self.flagged["lost_lumps"] += n
        now = self.frames
        self._lost_frames = [k for k in self._lost_frames if now - k < LOST_WINDOW_FRAMES] + [now]
        if len(self._lost_frames) >= LOST_ALARM:
            self._once("lost", "confirmed lumps not seen where the encoder's travel puts them in "
                       "%d of the last %d frames (frame %s): the belt and its encoder disagree (a "
                       "slipping encoder wheel? a wrong encoder scale?); lumps are being lost "
                       "(further ones counted in flagged['lost_lumps'])", len(self._lost_frames),
                       LOST_WINDOW_FRAMES, frame)

    def _frame_rate_check(self, step_mm: float) -> None:
        """Live Eq. 17 check: when the belt moves so far per frame that the largest lump is
        seen fewer than ``min_hits`` + 1 times in full view (no spare for a missed detection),
        say so (``fast``; logged once with the frame rate needed); when fewer than ``min_hits``
        times, confirm on what it gets instead of losing lumps."""
        self._steps.append(abs(step_mm))
        if len(self._steps) > STEP_FRAMES:
            del self._steps[0]
        step = max(self._steps)
        tr = self.tracker
        seen = int(self._window_mm // step) if step > 0 else self._min_hits + 1
        want = max(1, min(self._min_hits, seen))
        if seen < self._min_hits + 1:          # (5 % speed margin in the rate named)
            self.fast["frames"] += 1
            v = self.belt_speed_mm_s
            if v:
                self.fast["fps_needed"] = framerate.plan_frame_rate(
                    1.05 * abs(v), self._window_mm + 2.0 * self.r_max_mm, self.r_max_mm,
                    self._min_hits + 1)["fps"]
            self._once("fast", "belt too fast for the frame rate: %.0f mm per frame, the largest "
                       "lump is seen %d time(s) in full view; confirmation wants %d and one "
                       "spare; confirming on %d (frame rate needed: %s fps)", step, seen,
                       self._min_hits, want, self.fast["fps_needed"] or "unknown (no time stamps)")
        lowest = self.fast["confirmed_on"]
        if want < min(self._min_hits, lowest or self._min_hits + 1):
            self.fast.update(confirmed_on=want, step_mm=step)
        if want != tr.cfg.min_hits:
            tr.set_min_hits(want)

    def _queue(self, res: FrameResult):
        q, tr = self.queue, self.tracker
        if res.confirmed:
            q.add_block(tr.last_confirmed)
        if q.size and res.retired:                 # final estimates of lumps that left the field:
            self._pending.append(tr.last_retired)  # applied before planning (expiry does not
            if len(self._pending) > MAX_PENDING_FRAMES:   # need the last mm)
                self._apply_pending()
        if q.size and tr.last_retracted:           # spurious pairs taken back
            q.remove(tr.last_retracted)
        # live targets get their newer fused estimates when a pick is planned (see plan)
        v = abs(self.belt_speed_mm_s or 0.0)
        res.expired = q.expire(tr.T, v)
        for other in self.queues[1:]:
            if res.confirmed:
                other.add_block(tr.last_confirmed)
            if other.size and tr.last_retracted:
                other.remove(tr.last_retracted)
            res.expired += other.expire(tr.T, v)

    def _apply_pending(self):
        if self._pending:
            cols = [np.concatenate(c) for c in zip(*self._pending, strict=False)]
            self._pending.clear()
            order = np.argsort(cols[0], kind="stable")     # refresh wants ascending ids
            for q in self.queues:
                q.refresh(*(c[order] for c in cols))

    def _paper(self, pts, h, r_mm, c, encoder, frame, idx, n_in, keys):
        labels, is_new = self.paper.update(pts, encoder)
        for j in np.nonzero(is_new)[0]:
            self.paper_targets.append((int(labels[j]), frame, encoder, float(pts[j, 0]),
                                       float(pts[j, 1]), float(h[j]), float(r_mm[j]), int(c[j])))
        if self.record and keys is not None:
            self.paper_members.extend(zip(keys, labels.tolist(), strict=False))
        det_track = np.full(n_in, -1, dtype=np.int64)
        det_track[idx] = labels
        return FrameResult(det_track, labels[is_new].tolist(), [])

    # --- robot --------------------------------------------------------------------------
    def _now(self, encoder_now, t_s):
        """(travel T at a plan or dispatch call's reading, accepted). A reading with ``t_s``
        feeds the belt motion (and may be a glitch); without, it only moves the belt."""
        tr = self.tracker
        if encoder_now is None or tr.last_encoder is None:
            return tr.T, True
        enc = self._reading(encoder_now)
        if enc is None or self.slip.unconfirmed or (t_s is not None
                                                    and not self._robot_reading_ok(enc, float(t_s))):
            return tr.T, False
        return tr.T + self._belt_mm(float(self.tf.travel_mm(enc, tr.last_encoder))), True

    def _belt_mm(self, counted_mm: float) -> float:
        """The belt's travel over ``counted_mm`` of the encoder's count since the last frame:
        the same, but while the wheel slips (its count then runs at ``slip.rate`` of the
        belt's, :mod:`runtime.slip`)."""
        return counted_mm / self.slip.rate if self.slip.rate != 1.0 else counted_mm

    @property
    def counter_speed_mm_s(self):
        """How fast the encoder's count runs (mm/s of its scale): the belt's speed, but while
        the wheel slips; what a robot's or controller's reading ahead is predicted with."""
        v = self.belt_speed_mm_s
        return None if v is None else v * self.slip.rate

    def _robot_reading_ok(self, encoder: int, t_s: float) -> bool:
        """A robot's reading against the frames' belt motion: fed to it when it agrees; one of
        a constant offset from the frames' latches (:class:`runtime.belt_motion.ReadingOffset`:
        logged once, ``reading_offset.worst_mm``) is planned from but not fed, and once an
        offset was found no robot reading is fed (it pulled the fit off the frames, which were
        then dropped as glitches); else refused (never a resync of the frames' estimate: the
        frames are the belt's reference)."""
        mo, offset = self.motion, self.reading_offset
        counted = float(self.tf.travel_mm(encoder, self._motion_enc))
        x = self._motion_x + self._belt_mm(counted)
        if self.slip.slipping:
            # while the wheel slips a count between frames is no measure of the belt (the slip
            # may have ended: fed at the slip's rate, one such reading took the belt's speed to
            # 611 mm/s): planned from if it agrees, never fed
            return self._motion_enc is not None and mo.check(t_s, x)
        if offset.offset_mm is None and (self._motion_enc is None or mo.check(t_s, x)):
            if self._frame_motion is None:          # withdrawn if the next frame shows a slip
                self._frame_motion = (copy.deepcopy(mo), copy.deepcopy(offset), self._motion_x,
                                      self._motion_enc)
            offset.accepted(x - mo.predict_travel(t_s) if mo.t_last is not None else None)
            return self._reading_ok(encoder, t_s)
        if mo.t_last is None or t_s < mo.t_last:
            return False                      # older than the last frame: stale
        off = x - mo.predict_travel(t_s)
        if offset.refused(off) or (offset.offset_mm is not None and mo.check(t_s, x)):
            v = abs(mo.speed_mm_s() or 0.0)
            self._once("offset", "the robot's encoder readings are %+.1f mm off the frames' "
                       "latches at the same instants (%s): the camera's encoder latch and the "
                       "robot's encoder disagree (a latch delay, or a clock offset between "
                       "camera and controller); planning from the robot's readings, lump "
                       "positions may be off by as much", off,
                       f"{1e3 * abs(off) / v:.0f} ms of belt at {v:.0f} mm/s" if v > 1 else
                       "the belt is not moving")
            return True
        self._once("robot_glitch", "a robot's encoder reading %.1f mm off the belt's motion at "
                   "t=%.3f s: not used (counted in plan_stats['glitch'])", off, t_s)
        return False

    def _prediction(self, t_s):
        """travel(τ) from the reading at ``t_s`` (belt motion with acceleration)."""
        mo = self.motion
        t0 = mo.t_last if t_s is None else max(float(t_s), mo.t_last)
        base = mo.predict_travel(t0)
        return lambda tau: mo.predict_travel(t0 + tau) - base

    def _refresh(self):
        self._apply_pending()
        tr = self.tracker
        for q in self.queues:
            if q.size and tr.size:
                ids, xi, y, h, _ = tr.fused_of(np.sort(q.ids()))
                q.refresh(ids, xi, y, h)

    def plan(self, q_now_deg, encoder_now=None, t_s=None, robot: int = 0, order=None):
        """The next pick for ``robot`` from its joints ``q_now_deg`` (:class:`runtime.picks.Pick`),
        or None. ``encoder_now``, ``t_s``: the robot's own (newer) reading and its time (default:
        the last frame's). The target stays queued: send it with :meth:`dispatch`. Refuses (None)
        while the belt speed is unknown (no time stamps). ``order``: queue rows to try, e.g. from
        :mod:`runtime.scheduler` (default most urgent first). Never raises."""
        if not self.queues:
            return None
        try:
            T, ok = self._now(encoder_now, t_s)
            v = self.belt_speed_mm_s
            if not ok or v is None:
                self.plan_stats["glitch" if not ok else "no_speed"] += 1
                if v is None and "no_clock" not in self._logged:
                    log.debug("belt speed not known yet (fewer than two time-stamped readings)")
                return None
            self._refresh()
            t_now = self.motion.t_last if t_s is None else float(t_s)
            q = self.queues[robot]
            if order is None and self.scheduler is not None:
                order = self.scheduler.order(q, T, v)
            planned = q.plan(q_now_deg, T, v, order, self._prediction(t_now))
            planned = self._postponed(planned, q, q_now_deg, T, v, t_now)
            return None if planned is None else self._pick(planned, robot, t_now, encoder_now)
        except Exception as exc:
            self._internal_error("plan", exc)
            return None

    def _postponed(self, planned, q, q_now_deg, T, v, t_now):
        """``planned``, or while the wheel slips the same lump grasped later, just after a
        frame. A pick's count at the grasp is predicted at the slip's rate; should the slip end
        (or change) after the last frame whose amendment still reaches the grasp (its frame
        time + ``amend_lead_s`` + ``AFTER_FRAME_S`` before it), the controller's count runs |1 − rate| × the
        belt's speed off for the rest of the way (the wheel standing for 1 s: a grasp 56 ms
        after the frame that still saw it stand missed by 28.7 mm). When that doubt is
        ``POSTPONE_MM`` or more, the grasp is moved to that reach of the next frame
        (``plan_stats['postponed']``), where the frame's amendment reaches it; kept as planned
        when the robot cannot meet the lump then."""
        rate, dts = self.slip.rate, self._frame_dts
        if planned is None or rate == 1.0 or self._t_frame is None or len(dts) < 3:
            return planned
        dt = sorted(dts)[len(dts) // 2]
        t_grasp = t_now + planned.t_s
        frame = float(self._t_frame) + self.amend_lead_s + AFTER_FRAME_S   # a frame's reach …
        tail = (t_grasp - frame) % dt                        # … and the grasp's time past it
        if abs(1.0 - rate) * abs(v) * tail < POSTPONE_MM:
            return planned
        rows = q.rows_of([planned.target])
        later = q.plan_row(int(rows[0]), q_now_deg, T, v, self._prediction(t_now),
                           not_before_s=t_grasp - tail + dt - t_now)
        if later is None:
            return planned
        self.plan_stats["postponed"] += 1
        return later

    def _pick(self, planned, robot, t_now, encoder_now) -> Pick:
        tr = self.tracker
        enc0 = tr.last_encoder if encoder_now is None else int(encoder_now)
        rate = self.slip.rate                   # the count's travel per mm of belt (1: no slip)
        counts = int(round(planned.travel_mm * rate / self.tf.f_mm_per_count))
        enc = self._wrap(enc0 + counts)
        # the belt position refers to the predicted reading exactly (form A's latch); while the
        # wheel slips, that reading is where the count will be when the belt got there
        x = planned.belt_mm[0] - planned.travel_mm + counts * self.tf.f_mm_per_count / rate
        return Pick(planned.target, robot, t_now, t_now + planned.t_s, enc,
                    (x, planned.belt_mm[1], planned.belt_mm[2]), planned.command, planned.cls,
                    tuple(planned.intercept.joints_deg))

    def _wrap(self, counts: int) -> int:
        m = self._enc_hi - self._enc_lo
        return (counts - self._enc_lo) % m + self._enc_lo

    def dispatch(self, pick, q_now_deg, encoder_now=None, t_s=None):
        """Send ``pick``: re-planned with the latest reading (its target may have moved, the
        belt changed speed); cancelled (None, ``plan_stats['cancelled']``) when the lump is no
        longer queued or would leave the workspace before the intercept. The returned pick's
        target leaves every robot's queue (one pick per lump). Never raises."""
        if pick is None or not self.queues:
            return None
        try:
            q = self.queues[pick.robot]
            T, ok = self._now(encoder_now, t_s)
            v = self.belt_speed_mm_s
            row = q.rows_of([pick.target])
            planned = None
            if ok and v is not None and len(row):
                t_now = self.motion.t_last if t_s is None else float(t_s)
                planned = q.plan_row(int(row[0]), q_now_deg, T, v, self._prediction(t_now))
                planned = self._postponed(planned, q, q_now_deg, T, v, t_now)
            if planned is None:
                self.plan_stats["cancelled"] += 1
                return None
            final = self._pick(planned, pick.robot, t_now, encoder_now)
            self.in_flight[final.target] = final
            q.take(pick.target)
            for other in self.queues:
                if other is not q:
                    other.take_elsewhere(pick.target)
            return final
        except Exception as exc:
            self._internal_error("dispatch", exc)
            return None

    def next_pick(self, q_now_deg, encoder_now=None, t_s=None, robot: int = 0):
        """:meth:`plan` and :meth:`dispatch` in one call (the usual loop of one robot)."""
        return self.dispatch(self.plan(q_now_deg, encoder_now, t_s, robot), q_now_deg,
                             encoder_now, t_s)

    def report(self, pick, success: bool, encoder_now=None) -> bool:
        """The outcome of a dispatched pick: a success ends its target; a miss puts it back in
        its robot's queue when the lump is still reachable (True when restored)."""
        try:
            self.in_flight.pop(pick.target, None)
            T, _ = self._now(encoder_now, None) if encoder_now is not None else (self.tracker.T, True)
            restored = self.queues[pick.robot].report(pick.target, success, T,
                                                      abs(self.belt_speed_mm_s or 0.0))
            return restored
        except Exception as exc:
            self._internal_error("report", exc)
            return False

    def amendments(self):
        """Picks sent whose grasp is still ahead and whose form-A count is now known wrong:
        [(sent, amended or None)], each to be re-sent in place of the one sent (or withdrawn,
        None). While the encoder's wheel slips (:mod:`runtime.slip`), a controller tracking
        the lump with that encoder reads another count at the grasp than a pick planned at the
        rate before said: the lump is where the pick says at the grasp instant, but the
        controller would look for it at the wrong count (a pick in flight across a slip's end
        missed by 85 mm). The amended pick is the same lump at the same instant and place
        (form B unchanged) with the count the encoder will read then, at the slip's rate now
        (``AMEND_MM`` or more off). When the belt's travel went unmeasured (a slip with no lump
        in view to show it, ``slip.unbridged``), where the lumps are is not known: every pick
        in flight is withdrawn. Call after each frame; never raises."""
        try:
            return self._amendments()
        except Exception as exc:
            self._internal_error("amendments", exc)
            return []

    def _amendments(self):
        mo, tr = self.motion, self.tracker
        t_now = mo.t_last
        if not self.in_flight or t_now is None or tr.last_encoder is None or self.slip.unconfirmed:
            return []
        out = []
        withdraw = self.slip.unbridged > self._unbridged_seen
        self._unbridged_seen = self.slip.unbridged
        for target, pick in list(self.in_flight.items()):
            if pick.t_grasp_s <= t_now:
                del self.in_flight[target]        # grasped by now (its outcome may follow)
                continue
            if withdraw:
                del self.in_flight[target]
                out.append((pick, None))
                continue
            q = self.queues[pick.robot]
            row = q.in_flight.get(target)
            if row is None:
                continue
            # the lump at the grasp instant and the count then, as known now; the controller
            # with the pick sent would look for it at x + f·(count − encoder_grasp)
            travel = mo.predict_travel(pick.t_grasp_s) - mo.predict_travel(t_now)
            x = float(row[Q_XI]) + tr.T + travel
            enc = self._wrap(tr.last_encoder + int(round(travel * self.slip.rate / self.tf.f_mm_per_count)))
            off = pick.belt_mm[0] + float(self.tf.travel_mm(enc, pick.encoder_grasp)) - x
            if abs(off) < AMEND_MM:
                continue
            belt = (x, *pick.belt_mm[1:])
            cmd = q.command_at(belt)
            if cmd is None:                        # the gate refuses the point now: withdrawn
                del self.in_flight[target]
                out.append((pick, None))
                continue
            amended = replace(pick, encoder_grasp=enc, belt_mm=belt, command=cmd)
            self.in_flight[target] = amended
            out.append((pick, amended))
        if out:
            self.flagged["amended_picks"] += sum(1 for _, a in out if a is not None)
            self.flagged["withdrawn_picks"] += sum(1 for _, a in out if a is None)
        return out

    def finish(self):
        """End of stream: every remaining confirmed lump as :class:`Retired` (track mode)."""
        return self.tracker.flush() if self.dedup == "track" else []


def _queue_for(robot_cal, cal0, motion, pick_classes, safety, max_height_mm):
    """A target queue for a further robot: its own calibration, expressed on robot 0's belt
    coordinates (the tracker's) through the shared camera: belt_k ← camera ← belt_0."""
    import copy
    c = copy.copy(robot_cal)
    H_k0 = np.asarray(robot_cal.camera_to_belt, float) @ np.linalg.inv(np.asarray(cal0.camera_to_belt, float))
    c.belt_to_robot = np.asarray(robot_cal.belt_to_robot, float) @ H_k0
    c.camera_to_belt = np.asarray(cal0.camera_to_belt, float)
    tf = FrameTransform(c)
    gate = SafetyGate(c, safety or SafetyLimits(max_height_mm=max_height_mm))
    return TargetQueue(tf, gate, motion, pick_classes)
