"""Belt motion from encoder readings and their time stamps: speed, acceleration, stops, glitches.

Every frame (and every plan call) brings a pair (encoder reading, ``t_s`` on a monotonic
clock). :class:`BeltMotion` keeps the accepted pairs of the last ``history_s`` since the belt
last changed course, as travel (mm) against time, and chooses its model by testing the fit
residuals against the known latch jitter (σ ``jitter_sigma_mm``):

* **a steady belt uses the whole history**: travel = a + b·t over up to ``history_s`` (3 s:
  ~40 readings at 7 fps with plan calls) gives a speed a hundred times less noisy than a fit over
  the last 0.45 s;
* **acceleration only when significant**: the constant-acceleration fit travel = a + b·t + c·t²
  over the same readings is used when its acceleration is more than ``significance`` standard
  errors from 0 (a ramp is fitted over all of it, not over 0.45 s);
* **a change of course restarts the history**: when the chosen fit fails the χ² test of its
  residuals (Wilson–Hilferty quantile at ``significance`` σ) or its newest three residuals stand
  off together by more than ``significance`` σ (the belt just changed: a ramp begins or ends, a
  stop, a slip; counted in ``stats["changes"]``), only the readings of the last ``window_s`` are
  kept and the history grows again from there. For ``window_s`` after a change (and after a
  start or a resync) the fit is the short-window one with acceleration, without tests, as it
  was before the long history: a change is followed without the lag of a long smoothing.

It also

* **rejects glitches**: a reading whose travel differs from the fit's prediction by more than
  the latch jitter allowance ``jitter_mm`` plus ``½·max_accel·dt²`` implies an impossible
  acceleration; it is flagged (``stats["glitches"]``, logged once) and not used.
  ``resync_after`` rejected readings in a row that agree with each other mean the belt really
  went there (e.g. a stall the encoder saw): the estimator starts again from them — unless they
  all stand off the prediction by one amount (within ``jitter_mm``): then the *counter* jumped
  (a reset to 0, a jump of its count) at the readings' usual spacing in time (after a gap,
  a clock stepping forward would look the same), not the belt, whose motion goes on as before: the
  offset is ``jump_mm`` (the caller subtracts it from its travel; ``stats["counter_jumps"]``),
  the history continues across it;
* **detects stops and starts**: the belt is *stopped* while the fitted speed is below
  ``stop_speed_mm_s`` and the readings of the last ``window_s`` move less than the jitter; it
  *starts* when the travel since the stop exceeds three jitters. At each change the history
  restarts at the change so the fit never spans the kink;
* **limits acceleration**: the fitted acceleration is clipped to ``max_accel_mm_s2``, and a
  prediction never carries a decelerating belt through zero speed (it stops there).

The fits are least squares from running sums over the history (plain Python, a constant cost
per reading). There is no default speed: until two readings with distinct times were accepted,
:meth:`BeltMotion.speed_mm_s` is None and the runtime does not plan intercepts. Units: mm, s.
"""
from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

log = logging.getLogger(__name__)

MAX_SAMPLES = 64          # at most this many readings in the history (frames plus plan calls)
END_SAMPLES = 3           # the newest residuals tested together for a change of course
JUMP_GAP_FACTOR = 4.0     # a counter jump comes at the readings' usual spacing, not after a gap


@dataclass(frozen=True)
class BeltMotionLimits:
    """What a belt can physically do, and the encoder latch's noise."""

    max_speed_mm_s: float = 15000.0    # a reading implying more is not a belt moving (mine belts: ≤ 10 m/s)
    max_accel_mm_s2: float = 20000.0   # nor a speed change faster than this (≈ 2 g)
    jitter_mm: float = 4.0             # latch jitter allowance (8σ of 10 counts at 0.05 mm/count)
    jitter_sigma_mm: float = 0.5       # latch jitter, 1σ (10 counts at 0.05 mm/count): the tests
    stop_speed_mm_s: float = 8.0       # below this (and within the jitter) the belt is stopped
    window_s: float = 0.45             # the shortest history: kept after a change of course
    history_s: float = 3.0             # the longest history a steady belt's fit uses
    significance: float = 3.0          # σ of the acceleration and residual tests
    resync_after: int = 3              # consecutive rejected readings that agree → accept


class BeltMotion:
    """Speed and acceleration of the belt from (time, travel) samples; see the module text."""

    def __init__(self, limits: BeltMotionLimits | None = None):
        self.limits = limits or BeltMotionLimits()
        self._t: list = []          # accepted times (s) in the history
        self._x: list = []          # accepted travel (mm) at those times
        self._sums = _Sums()        # least-squares sums over the history
        self._t_cut = -math.inf     # time of the last change of course (stop, start, test)
        self.stopped = False
        self._stop_x = None         # travel where the belt stopped
        self._rejected: list = []   # (t, x) of consecutive rejected readings
        self.v = None               # speed (mm/s) at the last accepted time, None = unknown
        self.a = 0.0                # acceleration (mm/s²)
        self.stats = {"accepted": 0, "glitches": 0, "stale_time": 0, "resyncs": 0, "stops": 0,
                      "starts": 0, "changes": 0, "counter_jumps": 0}
        self.jump_mm = 0.0          # the counter's last jump (mm), until the caller takes it
        self._warned = False

    @property
    def t_last(self):
        return self._t[-1] if self._t else None

    @property
    def x_last(self):
        return self._x[-1] if self._x else None

    def speed_mm_s(self):
        """The speed at the last accepted reading (mm/s), or None while unknown."""
        return self.v

    # --- samples ----------------------------------------------------------------------------
    def predict_travel(self, t_s: float) -> float:
        """Travel (mm) expected at time ``t_s`` (≥ the last accepted time): constant
        acceleration, but a decelerating belt stops at zero speed instead of turning round."""
        x0, t0 = self._x[-1], self._t[-1]
        v, a = (self.v or 0.0), self.a
        tau = max(0.0, t_s - t0)
        if a and v and (a > 0) != (v > 0):          # decelerating: stops at −v/a
            tau = min(tau, -v / a)
        return x0 + v * tau + 0.5 * a * tau * tau

    def check(self, t_s: float, travel_mm: float) -> bool:
        """Would this reading be accepted (without taking it)?"""
        return self._verdict(t_s, travel_mm) == "ok"

    def observe(self, t_s: float, travel_mm: float) -> bool:
        """Take a reading: ``travel_mm`` = belt travel since an arbitrary origin (the same for
        every call), ``t_s`` its time. Returns False when it was rejected (glitch or stale)."""
        verdict = self._verdict(t_s, travel_mm)
        if verdict == "stale":
            self.stats["stale_time"] += 1
            return False
        if verdict == "glitch":
            return self._glitch(t_s, travel_mm)
        if self._rejected:
            self._rejected.clear()
        if self._t and t_s == self._t[-1]:
            return True                 # the same instant again (e.g. a plan call): nothing new
        self._accept(t_s, travel_mm)
        return True

    def _verdict(self, t_s, x):
        if not (math.isfinite(t_s) and math.isfinite(x)):
            return "glitch"
        if not self._t:
            return "ok"
        dt = t_s - self._t[-1]
        if dt < 0:
            return "stale"
        lim = self.limits
        if dt == 0:
            return "ok" if abs(x - self._x[-1]) <= lim.jitter_mm else "glitch"
        if self.v is None:
            return "ok" if abs(x - self._x[-1]) <= lim.max_speed_mm_s * dt + lim.jitter_mm else "glitch"
        tol = lim.jitter_mm + 0.5 * lim.max_accel_mm_s2 * dt * dt
        return "ok" if abs(x - self.predict_travel(t_s)) <= tol else "glitch"

    def _glitch(self, t_s, x):
        self.stats["glitches"] += 1
        if not self._warned:
            self._warned = True
            log.warning("encoder reading %.1f mm off the belt's motion at t=%.3f s: an impossible "
                        "acceleration, reading not used (further glitches counted, not logged)",
                        x - self.predict_travel(t_s), t_s)
        self._rejected.append((t_s, x))
        if len(self._rejected) >= self.limits.resync_after and self._agree(self._rejected):
            pts = self._rejected[-self.limits.resync_after:]
            jump = self._counter_jump(pts)
            if jump is not None:
                self._rejected.clear()
                self.stats["counter_jumps"] += 1
                self.jump_mm += jump
                for t, xx in pts:
                    self._accept(t, xx - jump)
                return True
            self.stats["resyncs"] += 1
            log.warning("encoder readings consistently off the estimate: restarting the belt "
                        "motion estimate from them")
            pts = self._rejected[-self.limits.resync_after:]
            self._rejected.clear()
            self._t, self._x, self.v, self.a, self.stopped = [], [], None, 0.0, False
            self._sums.rebuild(self._t, self._x)
            for t, xx in pts:
                self._accept(t, xx)
            return True
        return False

    def _counter_jump(self, pts):
        """The offset (mm) by which the readings ``pts`` all stand off the belt's predicted
        motion, when they do by one amount (within ``jitter_mm``: the counter jumped, the belt
        moves on as before); None otherwise (or while the speed is unknown)."""
        if self.v is None or not self._t:
            return None
        gaps = [b[0] - a[0] for a, b in zip(pts, pts[1:], strict=False)]
        if pts[0][0] - self._t[-1] > JUMP_GAP_FACTOR * max(gaps):
            return None             # after a gap in time: a clock step forward looks the same
        off = sorted(x - self.predict_travel(t) for t, x in pts)
        if off[-1] - off[0] > self.limits.jitter_mm:
            return None
        return off[len(off) // 2]

    def _agree(self, pts) -> bool:
        lim = self.limits
        for (t0, x0), (t1, x1) in zip(pts[-lim.resync_after:], pts[-lim.resync_after + 1:], strict=False):
            if t1 < t0 or abs(x1 - x0) > lim.max_speed_mm_s * (t1 - t0) + lim.jitter_mm:
                return False
        return True

    def _accept(self, t_s, x):
        self.stats["accepted"] += 1
        if not self._t:                 # a first reading (or a resync) starts like a change
            self._t_cut = float(t_s)
        self._t.append(float(t_s))
        self._x.append(float(x))
        if not self._sums.add(self._t[-1], self._x[-1]):
            self._sums.rebuild(self._t, self._x)
        while len(self._t) > 2 and (self._t[-1] - self._t[0] > self.limits.history_s
                                    or len(self._t) > MAX_SAMPLES):
            self._sums.remove(self._t.pop(0), self._x.pop(0))
        self._fit()
        self._stops_and_starts()

    def _fit(self):
        """Speed and acceleration from the history (see the module text: model by test)."""
        lim = self.limits
        if len(self._t) < 2 or self._t[0] == self._t[-1]:
            return
        if self._t[-1] - self._t_cut < lim.window_s:     # just after a change: short window
            while len(self._t) > 2 and self._t[-1] - self._t[0] > lim.window_s:
                self._sums.remove(self._t.pop(0), self._x.pop(0))
            fit = self._short_fit()
        else:
            fit = self._choose()
            if fit is None:             # a change of course: keep the newest window_s only
                self.stats["changes"] += 1
                self._cut(self._short_count())
                fit = self._short_fit()
        v, a = fit
        self.a = min(max(a, -lim.max_accel_mm_s2), lim.max_accel_mm_s2)
        self.v = min(max(v, -lim.max_speed_mm_s), lim.max_speed_mm_s)

    def _short_fit(self):
        """Within ``window_s`` of a change: with acceleration once there are four readings over
        half the window (the belt is changing: no test, no lag), else the line."""
        quad = None
        if len(self._t) >= 4 and self._t[-1] - self._t[0] >= 0.5 * self.limits.window_s:
            quad = self._sums.quadratic()
        return self._at_newest(quad or self._sums.line())

    def _at_newest(self, fit):
        tau = self._t[-1] - self._sums.t0
        return fit[1] + 2.0 * fit[2] * tau, 2.0 * fit[2]

    def _choose(self):
        """(speed, acceleration) at the newest reading: the constant-acceleration fit when its
        acceleration is significant, else the constant-speed one; None when the chosen fit fails
        the residual tests (the belt changed course)."""
        lim, sm = self.limits, self._sums
        line, quad = sm.line(), (sm.quadratic() if len(self._t) >= 4 else None)
        if quad is not None and abs(quad[2]) > lim.significance * lim.jitter_sigma_mm * math.sqrt(quad[4]):
            chosen, dof = quad, len(self._t) - 3
        else:
            chosen, dof = line, len(self._t) - 2
        return self._at_newest(chosen) if self._passes(chosen, dof) else None

    def _passes(self, fit, dof) -> bool:
        """χ² of the residuals and the newest residuals together, against the latch jitter."""
        lim, sm = self.limits, self._sums
        sig, k = lim.jitter_sigma_mm, lim.significance
        if dof > 0 and fit[3] > sig * sig * _chi2_quantile(dof, k):
            return False
        m = min(END_SAMPLES, len(self._t) - 1)
        c0, c1, c2 = fit[:3]
        end = 0.0
        for t, x in zip(self._t[-m:], self._x[-m:], strict=True):
            tt = t - sm.t0
            end += (x - sm.x0) - (c0 + c1 * tt + c2 * tt * tt)
        return abs(end) <= k * sig * math.sqrt(m)

    def _short_count(self) -> int:
        t_new, n = self._t[-1], 0
        for t in reversed(self._t):
            if t_new - t > self.limits.window_s:
                break
            n += 1
        return min(max(n, 2), len(self._t))

    def _stops_and_starts(self):
        lim = self.limits
        x = self._x[-1]
        if not self.stopped:
            if self.v is None or abs(self.v) >= lim.stop_speed_mm_s:
                return
            n = self._short_count()
            if n >= 3 and abs(self._x[-1] - self._x[-n]) <= lim.jitter_mm:
                self.stopped, self._stop_x = True, x
                self.v, self.a = 0.0, 0.0
                self.stats["stops"] += 1
                self._restart_window()
        elif abs(x - self._stop_x) > 3 * lim.jitter_mm:
            self.stopped = False
            self.stats["starts"] += 1
            self._restart_window(keep=2)
            self._fit()
        else:
            self.v, self.a = 0.0, 0.0

    def _restart_window(self, keep: int = 1):
        """The history restarts at a stop or a start (the fit must not span the kink)."""
        self._cut(keep)

    def _cut(self, keep: int):
        """Keep the newest ``keep`` readings; the next ``window_s`` is a change's (short fits)."""
        self._t, self._x = self._t[-keep:], self._x[-keep:]
        self._sums.rebuild(self._t, self._x)
        self._t_cut = self._t[-1]


OFFSET_READINGS = 5       # refused robot readings in a row that agree: an offset, not glitches
SMALL_OFFSET_READINGS = 50   # accepted robot readings before their mean residual is judged
SMALL_OFFSET_MM = 0.5        # … and the smallest mean worth a word (1 ms at 0.5 m/s)


class ReadingOffset:
    """Robot readings (plan and dispatch calls) that the frames' belt motion refuses, all by
    about the same amount: the robot's encoder and the camera's latch disagree by a constant (a
    latch delay, or a clock offset between the camera and the controller), not glitches.

    :meth:`refused` takes the residual (mm: the robot's reading's travel minus the frames'
    prediction at its time) of each refused reading; once ``n`` in a row lie within
    ``spread_mm`` of their median, that median is the offset (``offset_mm``; the largest seen
    in ``worst_mm``) and every later refused reading near it is one of it (True). A reading the
    belt motion accepts ends the run (:meth:`accepted`). Before, each such reading was a
    "glitch": a camera latching 20 ms late (10 mm at 0.5 m/s) had every plan call refused, no
    pick made, and exit 0.

    An offset under the ``spread_mm`` a single reading is allowed is not refused; the accepted
    readings' residuals (before each is fed to the fit) are summed, and :meth:`small_offset`
    gives their mean when it stands off zero (a camera latching 5 ms late, 2.5 mm at 0.5 m/s:
    +1.6 ± 0.1 mm over 200 readings; the fit takes the readings in, so the mean is about 0.6 of
    the offset — a lower bound)."""

    def __init__(self, spread_mm: float, n: int = OFFSET_READINGS):
        self.spread_mm, self.n = float(spread_mm), int(n)
        self._run: list = []
        self.offset_mm = None
        self.worst_mm = None
        self._sums = [0, 0.0, 0.0]      # accepted readings' residuals: n, Σr, Σr²

    def refused(self, residual_mm: float) -> bool:
        r = float(residual_mm)
        if not math.isfinite(r):
            return False
        if self.offset_mm is not None and abs(r - self.offset_mm) <= self.spread_mm:
            return True
        self._run = (self._run + [r])[-self.n:]
        if len(self._run) < self.n:
            return False
        mid = sorted(self._run)[self.n // 2]
        if max(abs(x - mid) for x in self._run) > self.spread_mm:
            return False
        self.offset_mm = mid
        if self.worst_mm is None or abs(mid) > abs(self.worst_mm):
            self.worst_mm = mid
        return True

    def accepted(self, residual_mm: float | None = None) -> None:
        self._run.clear()
        if residual_mm is not None and math.isfinite(residual_mm):
            sm = self._sums
            sm[0] += 1
            sm[1] += residual_mm
            sm[2] += residual_mm * residual_mm

    def small_offset(self, min_readings: int = SMALL_OFFSET_READINGS,
                     min_mm: float = SMALL_OFFSET_MM, k: float = 4.0):
        """(mean, its standard error) of the accepted robot readings' residuals (mm) when at
        least ``min_readings`` stand off zero by ``k`` standard errors and ``min_mm``; else
        None."""
        n, s1, s2 = self._sums
        if n < min_readings:
            return None
        mean = s1 / n
        sem = math.sqrt(max(s2 / n - mean * mean, 0.0) / (n - 1))
        return (mean, sem) if abs(mean) >= max(min_mm, k * sem) else None


@functools.lru_cache(maxsize=256)
def _chi2_quantile(dof: int, k: float) -> float:
    """The χ² quantile of ``dof`` degrees of freedom at k σ of a normal (Wilson–Hilferty)."""
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + k * math.sqrt(c)) ** 3


class _Sums:
    """Running least-squares sums of (t − t0, x − x0) over the history, origin at its start;
    fits of travel = c0 + c1·t + c2·t² from them (3×3 normal equations, Cramer's rule)."""

    REBASE_S = 10.0          # a new origin once the newest time is this far from it

    def __init__(self):
        self.t0 = self.x0 = 0.0
        self.s = [0.0] * 9          # n, Σt, Σt², Σt³, Σt⁴, Σx, Σtx, Σt²x, Σx²

    def rebuild(self, ts, xs):
        self.t0, self.x0 = (ts[0], xs[0]) if ts else (0.0, 0.0)
        self.s = [0.0] * 9
        for t, x in zip(ts, xs, strict=True):
            self._update(t, x, 1.0)

    def add(self, t, x) -> bool:
        """Add a reading; False when the origin is too old (the caller rebuilds)."""
        if self.s[0] == 0.0:
            self.t0, self.x0 = t, x
        elif t - self.t0 > self.REBASE_S:
            return False
        self._update(t, x, 1.0)
        return True

    def remove(self, t, x):
        self._update(t, x, -1.0)

    def _update(self, t, x, w):
        t, x = t - self.t0, x - self.x0
        t2 = t * t
        s = self.s
        s[0] += w
        s[1] += w * t
        s[2] += w * t2
        s[3] += w * t2 * t
        s[4] += w * t2 * t2
        s[5] += w * x
        s[6] += w * t * x
        s[7] += w * t2 * x
        s[8] += w * x * x

    def line(self):
        """(c0, c1, 0, residual sum of squares, 0)."""
        n, s1, s2, _, _, b0, b1, _, sxx = self.s
        den = n * s2 - s1 * s1
        if den <= 0:
            return 0.0, 0.0, 0.0, 0.0, 0.0
        c1 = (n * b1 - s1 * b0) / den
        c0 = (b0 - c1 * s1) / n
        return c0, c1, 0.0, max(0.0, sxx - c0 * b0 - c1 * b1), 0.0

    def quadratic(self):
        """(c0, c1, c2, residual sum of squares, var(c2)/σ²), or None when singular."""
        s0, s1, s2, s3, s4, b0, b1, b2, sxx = self.s
        m00 = s2 * s4 - s3 * s3        # cofactors of [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]]
        m01 = s1 * s4 - s3 * s2
        m02 = s1 * s3 - s2 * s2
        d = s0 * m00 - s1 * m01 + s2 * m02
        if d <= 0:
            return None
        c0 = (b0 * m00 - s1 * (b1 * s4 - s3 * b2) + s2 * (b1 * s3 - s2 * b2)) / d
        c1 = (s0 * (b1 * s4 - s3 * b2) - b0 * m01 + s2 * (s1 * b2 - b1 * s2)) / d
        c2 = (s0 * (s2 * b2 - b1 * s3) - s1 * (s1 * b2 - b1 * s2) + b0 * m02) / d
        rss = max(0.0, sxx - c0 * b0 - c1 * b1 - c2 * b2)
        return c0, c1, c2, rss, (s0 * s2 - s1 * s1) / d
