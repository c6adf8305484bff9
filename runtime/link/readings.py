"""Encoder readings from the controller (``sortcal run --encoder controller``, spec §12.5).

:class:`ControllerEncoder` asks the controller for its encoder count (a ``read`` → ``reading``
round trip over the link) when the sorter plans a pick, and turns it into the reading at the
sorter's line time:

* **clock offset** — the controller stamps a reading with its own clock (``t_ctl``, seconds of
  its own epoch). Each round trip gives the offset ``t_ctl − (t_sent + t_back) / 2`` with an
  error of at most half the round trip; the estimate is the one with the shortest round trip
  of the last ``window`` readings, and it starts afresh when the controller's ``boot`` changes
  (a restarted controller's clock starts again);
* **extrapolation** — from the reading's line time to the planning instant at the belt speed
  (the span is the round trip, or up to one frame in real time);
* **stale or missing** — no answer within ``timeout_s``, a link that is down, or a reading older
  than ``max_age_s`` when it arrives is not used: it is counted (``missing``, ``stale``), logged once per
  episode, and :meth:`at` returns None (the sorter then plans nothing until a reading comes;
  there is no silent fallback to a predicted reading).

Importing it needs the standard library only.
"""
from __future__ import annotations

import logging
from collections import deque

log = logging.getLogger(__name__)


class _Readings:
    """What both reading modes share: using a reading (extrapolated from its instant to the
    planning instant at the belt speed) and failing once per episode, counted and logged."""

    def _use(self, r, t_s, t_reading, speed_mm_s, what):
        if self._bad is not None:
            log.info("%s again (after %s)", what, self._bad)
            self._bad = None
        self.counts["used"] += 1
        self.last = r
        return self.wrap(int(r["encoder"]) + int(round((t_s - t_reading) * speed_mm_s / self.f)))

    def _boot_changed(self, r) -> bool:
        """True on a new boot id: the controller's clock restarted, so the clock offset is
        estimated afresh (counted and logged, except for the first boot seen)."""
        if r["boot"] == self._boot:
            return False
        self._settled = False
        if self._boot is not None:
            self.counts["clock_resets"] += 1
            log.info("controller clock restarted (boot %s): offset estimated afresh", r["boot"])
        self._boot = r["boot"]
        self._pairs.clear()
        return True

    def failing(self):
        """The episode under way (``missing`` or ``stale``: the last reading asked for was not
        usable, and none has come since), or None."""
        return self._bad

    def _fail(self, kind, why):
        self.counts[kind] += 1
        if self._bad != kind:
            log.warning("%s: not planning until a reading comes", why)
            self._bad = kind
        return None


class ControllerEncoder(_Readings):
    """Readings of the controller's encoder at the sorter's line time. ``now``: callable →
    the sorter's line clock now (s); ``mm_per_count``, ``wrap``: the encoder's scale and the
    raw counter's wrap (callable)."""

    def __init__(self, link, now, mm_per_count: float, wrap, max_age_s: float = 0.05,
                 timeout_s: float = 0.25, window: int = 32):
        self.link, self.now, self.f, self.wrap = link, now, float(mm_per_count), wrap
        self.max_age_s, self.timeout_s = float(max_age_s), float(timeout_s)
        self._pairs: deque = deque(maxlen=int(window))   # (half round trip, offset)
        self._boot = None
        self.last = None                                  # the last reading used
        self.counts = {"reads": 0, "used": 0, "missing": 0, "stale": 0, "clock_resets": 0}
        self._bad = None                                  # the episode being logged

    def offset_s(self):
        """Controller clock − sorter line clock (s), or None before the first reading."""
        return min(self._pairs, key=lambda p: p[0])[1] if self._pairs else None

    def line_time(self, t_ctl: float) -> float:
        """A time of the controller's clock on the sorter's line clock."""
        return float(t_ctl) - self.offset_s()

    def free_at(self):
        """When the robot is free by the last reading used (line clock), or None (not known,
        or the controller still has targets queued)."""
        r = self.last
        if r is None or "free_at" not in r or r.get("queued") or r.get("boot") != self._boot:
            return None          # (a reading of an earlier boot is on another clock)
        return self.line_time(r["free_at"])

    def at(self, t_s: float, speed_mm_s: float):
        """The raw reading at the sorter's line time ``t_s`` (int), or None (counted)."""
        self.counts["reads"] += 1
        t_sent = self.now()
        r = self.link.read(t_sent, self.timeout_s)
        if r is None:
            return self._fail("missing", "no encoder reading from the controller (link down or no answer "
                                         f"within {self.timeout_s:.2f} s)")
        t_back = self.now()
        self._boot_changed(r)
        self._pairs.append((0.5 * (t_back - t_sent), float(r["t_ctl"]) - 0.5 * (t_sent + t_back)))
        t_reading = self.line_time(r["t_ctl"])
        age = t_back - t_reading
        if abs(age) > self.max_age_s:
            return self._fail("stale", f"controller's encoder reading is {age * 1e3:.0f} ms old when it "
                                       f"arrives (more than {self.max_age_s * 1e3:.0f} ms)")
        return self._use(r, t_s, t_reading, speed_mm_s, "encoder readings from the controller")


class PushedEncoder(_Readings):
    """Readings the controller pushes (``sortcal run --encoder pushed``, spec §12.6), kept as
    they arrive, and turned into the reading at a planning instant without asking:

    * **clock offset** — each push gives ``t_ctl − t_rx`` (its time stamp minus the sorter's
      line clock when it arrived), the offset minus the push's transit: a lower bound, the
      largest of the last ``window`` (the push that travelled fastest). In real time a push
      also gives an upper bound, ``t_ctl − t_hb``: it was latched after the controller had
      heartbeat ``hb``, which carried the line time ``t_hb`` (``link.heartbeat_clock``); the
      smallest of the last ``window``. The estimate is the middle of the two (error at most
      half the interval, as a ``read``'s round trip; before, the lower bound alone: at load
      ≈ 22 a run's first pushes all took ≈ 20 ms, and its first reading was refused as a
      −9.6 mm glitch), the lower bound while no upper one is known (or it is below it: a
      controller that does not keep ``hb``'s promise). On the simulated clock the line clock
      stands while a message travels: the lower bound is exact there. It starts afresh when
      ``boot`` changes (a restarted controller's clock starts again);
    * **extrapolation** — from the latest push's line time to the planning instant at the belt
      speed (a few ms in real time; up to one frame on a simulated clock);
    * **stale or missing** — no push since the link came up or the controller booted
      (``missing``), or the latest one older than ``max_age_s`` on the sorter's line clock
      (``stale``: a dead peer, a link down, a controller whose clock stopped): not used, counted,
      logged once per episode; :meth:`at` returns None and nothing is planned. A stopped belt
      is not stale: the controller keeps pushing its (unchanged) count with new time stamps.

    ``sync``: on a simulated clock (the controller follows the sorter's heartbeats), a callable
    → the ``seq`` of a heartbeat carrying the sorter's current clock (and asking for a reading
    in the controller's answer); :meth:`at` then waits (≤ ``timeout_s``) for a reading latched
    after the controller had it (``hb`` ≥ that seq): the answer's, or a push. In real time
    (``sync`` None) it waits only at the first plan of a boot (``settle``: a callable → the seq
    of the last heartbeat sent; see :meth:`_wait_synced`). Importing it needs the standard
    library only."""

    def __init__(self, link, now, mm_per_count: float, wrap, max_age_s: float = 0.05,
                 sync=None, timeout_s: float = 0.25, window: int = 64, settle=None):
        import threading
        self.link, self.now, self.f, self.wrap = link, now, float(mm_per_count), wrap
        self.max_age_s, self.timeout_s, self.sync = float(max_age_s), float(timeout_s), sync
        self.settle, self._settled = settle, False
        self._pairs: deque = deque(maxlen=int(window))   # t_ctl − t_rx of the last pushes
        self._upper: deque = deque(maxlen=int(window))   # real time: t_ctl − t_hb of the last pushes
        self._boot = None
        self._latest = None
        self.last = None                                  # the last push used
        self._cond = threading.Condition()
        self.counts = {"reads": 0, "used": 0, "missing": 0, "stale": 0, "clock_resets": 0, "pushes": 0,
                       "repeats": 0}
        self._bad = None
        link.on_push = self.on_push

    def on_push(self, r):
        """A pushed reading arrived (called from the link's thread)."""
        t_rx = self.now()
        with self._cond:
            changed = self._boot_changed(r)
            if changed:
                self._upper.clear()
            same_boot = not changed and self._latest is not None
            if same_boot and r == self._latest:
                self.counts["repeats"] += 1               # delivered again (OPC UA re-subscribing)
                return
            self.counts["pushes"] += 1
            if same_boot and r["t_ctl"] < self._latest["t_ctl"]:
                return                                    # overtaken by a newer one
            if t_rx is not None:
                self._pairs.append(float(r["t_ctl"]) - t_rx)
            t_hb = self._heartbeat_clock(r["hb"])
            if t_hb is not None:
                self._upper.append(float(r["t_ctl"]) - t_hb)
            self._latest = r
            self._cond.notify_all()

    def _heartbeat_clock(self, seq):
        """Real time: the line time heartbeat ``seq`` carried (None on the simulated clock, or
        unknown to the link)."""
        clock_of = getattr(self.link, "heartbeat_clock", None)
        return clock_of(seq) if self.sync is None and clock_of is not None else None

    def _offset(self):
        """The estimate (the caller holds ``_cond``): see the class's doc."""
        if not self._pairs:
            return None
        low = max(self._pairs)
        high = min(self._upper) if self._upper else None
        return low if high is None or high < low else 0.5 * (low + high)

    def offset_s(self):
        """Controller clock − sorter line clock (s), or None before the first push."""
        with self._cond:
            return self._offset()

    def offset_bound_s(self):
        """At most how far :meth:`offset_s` is off (half the interval between the bounds), or
        None while there is no upper bound."""
        with self._cond:
            if not (self._pairs and self._upper) or min(self._upper) < max(self._pairs):
                return None
            return 0.5 * (min(self._upper) - max(self._pairs))

    def line_time(self, t_ctl: float) -> float:
        return float(t_ctl) - self.offset_s()

    def free_at(self):
        """When the robot is free by the push used last (line clock), or None (not known, or
        the controller still has targets queued)."""
        r = self.last
        if r is None or "free_at" not in r or r.get("queued") or r.get("boot") != self._boot:
            return None          # (a reading of an earlier boot is on another clock)
        return self.line_time(r["free_at"])

    def _wait_synced(self):
        """Simulated clock: wait for a push latched after the controller had the clock now
        asked for. Real time: only at the first plan of a boot, for a push latched after the
        controller had the last heartbeat (``settle`` → its seq; a controller given a new line
        clock pushes at once): before, the first plan took a push latched before the controller
        knew the belt's motion (the first frame's count a frame later: refused as a −5 … −70 mm
        glitch), or found it stale."""
        if not self.link.connected:
            return
        if self.sync is None:
            if self.settle is not None and not self._settled:
                self._settled, seq = True, self.settle()
                with self._cond:
                    self._cond.wait_for(lambda: self._latest is not None and self._latest["hb"] >= seq,
                                        self.timeout_s)
            return
        seq = self.sync()
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None and self._latest["hb"] >= seq,
                                self.timeout_s)

    def at(self, t_s: float, speed_mm_s: float):
        """The raw reading at the sorter's line time ``t_s`` (int), or None (counted)."""
        self.counts["reads"] += 1
        self._wait_synced()
        with self._cond:
            r = self._latest
            offset = self._offset()
        if r is None or offset is None:
            return self._fail("missing", "no encoder reading pushed by the controller yet")
        t_reading = float(r["t_ctl"]) - offset
        age = self.now() - t_reading
        if age > self.max_age_s:
            return self._fail("stale", f"the controller's latest pushed reading is {age * 1e3:.0f} ms old "
                                       f"(more than {self.max_age_s * 1e3:.0f} ms)")
        return self._use(r, t_s, t_reading, speed_mm_s, "pushed encoder readings from the controller")
