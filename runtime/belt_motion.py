"""Belt motion from encoder readings and their time stamps: speed, acceleration, stops, glitches.

Every frame (and every plan call) brings a pair (encoder reading, ``t_s`` on a monotonic
clock). :class:`BeltMotion` keeps the accepted pairs of the last ``window_s`` as travel (mm)
against time and fits travel = a + b·t + c·t² over them (a straight line when there are too few),
so a ramping belt is followed without the lag of a smoothed speed. It

* **rejects glitches**: a reading whose travel differs from the fit's prediction by more than
  the latch jitter plus ``½·max_accel·dt²`` implies an impossible acceleration; it is flagged
  (``stats["glitches"]``, logged once) and not used. ``resync_after`` rejected readings in a row
  that agree with each other mean the belt really went there (e.g. a stall the encoder saw):
  the estimator starts again from them;
* **detects stops and starts**: the belt is *stopped* while the fitted speed is below
  ``stop_speed_mm_s`` and the readings move less than the jitter; it *starts* when the travel
  since the stop exceeds three jitters. At each change the window restarts at the change so the
  fit never spans the kink;
* **limits acceleration**: the fitted acceleration is clipped to ``max_accel_mm_s2``, and a
  prediction never carries a decelerating belt through zero speed (it stops there).

There is no default speed: until two readings with distinct times were accepted,
:meth:`BeltMotion.speed_mm_s` is None and the runtime does not plan intercepts. Units: mm, s.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

log = logging.getLogger(__name__)

MAX_SAMPLES = 12          # at most this many readings in the fit (frames plus plan calls)


@dataclass(frozen=True)
class BeltMotionLimits:
    """What a belt can physically do, and the encoder latch's noise."""

    max_speed_mm_s: float = 6000.0     # a reading implying more is not a belt moving
    max_accel_mm_s2: float = 20000.0   # nor a speed change faster than this (≈ 2 g)
    jitter_mm: float = 4.0             # latch jitter allowance (8σ of 10 counts at 0.05 mm/count)
    stop_speed_mm_s: float = 8.0       # below this (and within the jitter) the belt is stopped
    window_s: float = 0.45             # readings used by the fit
    accel_deadband_mm_s2: float = 20.0    # fitted accelerations below this are noise: 0
    resync_after: int = 3              # consecutive rejected readings that agree → accept


class BeltMotion:
    """Speed and acceleration of the belt from (time, travel) samples; see the module text."""

    def __init__(self, limits: BeltMotionLimits | None = None):
        self.limits = limits or BeltMotionLimits()
        self._t: list = []          # accepted times (s) in the window
        self._x: list = []          # accepted travel (mm) at those times
        self.stopped = False
        self._stop_x = None         # travel where the belt stopped
        self._rejected: list = []   # (t, x) of consecutive rejected readings
        self.v = None               # speed (mm/s) at the last accepted time, None = unknown
        self.a = 0.0                # acceleration (mm/s²)
        self.stats = {"accepted": 0, "glitches": 0, "stale_time": 0, "resyncs": 0, "stops": 0,
                      "starts": 0}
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
            self.stats["resyncs"] += 1
            log.warning("encoder readings consistently off the estimate: restarting the belt "
                        "motion estimate from them")
            pts = self._rejected[-self.limits.resync_after:]
            self._rejected.clear()
            self._t, self._x, self.v, self.a, self.stopped = [], [], None, 0.0, False
            for t, xx in pts:
                self._accept(t, xx)
            return True
        return False

    def _agree(self, pts) -> bool:
        lim = self.limits
        for (t0, x0), (t1, x1) in zip(pts[-lim.resync_after:], pts[-lim.resync_after + 1:], strict=False):
            if t1 < t0 or abs(x1 - x0) > lim.max_speed_mm_s * (t1 - t0) + lim.jitter_mm:
                return False
        return True

    def _accept(self, t_s, x):
        self.stats["accepted"] += 1
        self._t.append(float(t_s))
        self._x.append(float(x))
        while len(self._t) > 2 and (self._t[-1] - self._t[0] > self.limits.window_s
                                    or len(self._t) > MAX_SAMPLES):
            del self._t[0], self._x[0]
        self._fit()
        self._stops_and_starts()

    def _fit(self):
        lim = self.limits
        t_last = self._t[-1]
        t = [ti - t_last for ti in self._t]
        x = self._x
        if len(t) < 2 or t[0] == t[-1]:
            return
        a = 0.0
        if len(t) >= 4 and -t[0] >= 0.5 * lim.window_s:
            c1, a = _quadratic_slope(t, x)
            if abs(a) < lim.accel_deadband_mm_s2:
                c1, a = _line_slope(t, x), 0.0
        else:
            c1 = (x[-1] - x[0]) / (t[-1] - t[0])
        self.a = min(max(a, -lim.max_accel_mm_s2), lim.max_accel_mm_s2)
        self.v = min(max(c1, -lim.max_speed_mm_s), lim.max_speed_mm_s)

    def _stops_and_starts(self):
        lim = self.limits
        x = self._x[-1]
        if not self.stopped:
            span = self._x[-1] - self._x[0]
            if (self.v is not None and abs(self.v) < lim.stop_speed_mm_s
                    and len(self._x) >= 3 and abs(span) <= lim.jitter_mm):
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
        """The fit restarts at a stop or a start (it must not span the kink)."""
        self._t, self._x = self._t[-keep:], self._x[-keep:]


def _line_slope(t, x) -> float:
    """Least-squares slope of x against t (plain Python: a handful of samples)."""
    n = len(t)
    mt, mx = sum(t) / n, sum(x) / n
    stt = sum((ti - mt) ** 2 for ti in t)
    return sum((ti - mt) * (xi - mx) for ti, xi in zip(t, x, strict=True)) / stt


def _quadratic_slope(t, x):
    """Least-squares x = c0 + c1·t + c2·t²: (c1, 2·c2), i.e. speed and acceleration at t = 0
    (the newest sample), by the normal equations (3×3, Cramer's rule, plain Python)."""
    s0 = len(t)
    s1 = s2 = s3 = s4 = b0 = b1 = b2 = 0.0
    for ti, xi in zip(t, x, strict=True):
        t2 = ti * ti
        s1 += ti
        s2 += t2
        s3 += t2 * ti
        s4 += t2 * t2
        b0 += xi
        b1 += xi * ti
        b2 += xi * t2
    m00 = s2 * s4 - s3 * s3            # cofactors of the symmetric matrix [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]]
    m01 = s1 * s4 - s3 * s2
    m02 = s1 * s3 - s2 * s2
    d = s0 * m00 - s1 * m01 + s2 * m02
    if d == 0:
        return _line_slope(t, x), 0.0
    c1 = (s0 * (b1 * s4 - s3 * b2) - b0 * (s1 * s4 - s3 * s2) + s2 * (s1 * b2 - b1 * s2)) / d
    c2 = (s0 * (s2 * b2 - b1 * s3) - s1 * (s1 * b2 - b1 * s2) + b0 * (s1 * s3 - s2 * s2)) / d
    return c1, 2.0 * c2
