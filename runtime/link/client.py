"""The sorter's end of the link, shared by both transports: outbox, outcome sequence numbers,
the controller's boot id, heartbeat contents and counters. A transport subclass moves the
messages; this class decides what they mean."""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque

from runtime.link import Link, messages
from runtime.link.delivery import Outbox

log = logging.getLogger(__name__)
HB_CLOCKS_KEPT = 256            # heartbeats whose clock is remembered (≈ 36 s of frames at 7 fps)


def _period_s(value) -> float:
    """A push period in s, finite and positive (the hello carries it as JSON, which has no inf)."""
    period = float(value)
    if not math.isfinite(period) or period <= 0:
        raise ValueError(f"push_period_s must be a finite number of seconds > 0, not {value!r}")
    return period


class SorterEnd(Link):
    """Transport-independent state. ``conveyor``: what the controller needs to track the belt
    (``mm_per_count``, ``bits``, ``signed``, ``belt_dir`` in robot axes); sent in the hello.
    ``push_period_s``: ask the controller to push its readings at that period (spec §12.6;
    they go to :attr:`on_push`); ``wall_clock``: the sorter's line clock is the wall clock
    (``--realtime``), so the controller runs its own clock between heartbeats."""

    def __init__(self, conveyor: dict | None = None, outbox_limit: int = 1024,
                 dead_after_s: float = 1.0, heartbeat_every_s: float = 0.2,
                 push_period_s: float | None = None, wall_clock: bool = False):
        self.conveyor = dict(conveyor or {})
        self.push_period_s = None if push_period_s is None else _period_s(push_period_s)
        self.wall_clock = bool(wall_clock)
        self.on_push = None             # callable(reading) for pushed readings (link thread)
        self.outbox = Outbox(outbox_limit)
        self.dead_after_s = float(dead_after_s)
        self.heartbeat_every_s = float(heartbeat_every_s)
        self._in: deque = deque()
        self._outcome_seq = 0           # highest outcome seq received from the current boot
        self._boot = None
        self._hb_seq = 0
        self._clock = (None, None)      # last (t_s, encoder) of the line
        self._hb_clocks: dict[int, float] = {}   # seq → the line time its heartbeat carried
        # a heartbeat's seq and the clock it carries are taken together (the runtime's thread
        # and the link's keep-alive both make heartbeats): a seq names a clock, and a later
        # seq never carries an earlier clock
        self._hb_lock = threading.RLock()
        self._connected = threading.Event()
        self._closed = threading.Event()
        self.health = {"connects": 0, "disconnects": 0, "dead_peer": 0, "controller_restarts": 0,
                       "bad_messages": 0, "refused_connects": 0, "reading_replies": 0,
                       "unannounced_restarts": 0}
        self.last_rx_wall = 0.0
        self._t_frame: dict[int, float] = {}
        self._read_seq = 0
        self._reads: dict[int, list] = {}       # req → [Event, reading or None] (waiting)
        self._reads_lock = threading.Lock()
        self.wire_latency_s: list[float] = []   # frame arrived → target written to the transport

    # --- what the runtime calls -----------------------------------------------------
    def send_target(self, msg, now_t, t_frame_wall=None):
        """``t_frame_wall``: ``time.perf_counter()`` when the frame arrived, for the
        frame → wire latency (:attr:`wire_latency_s`)."""
        self.outbox.add(messages.check(msg), now_t)
        if t_frame_wall is not None:
            self._t_frame[msg["id"]] = t_frame_wall
        if self._transmit(msg):
            self.outbox.mark_sent(msg["id"], self.health["connects"])

    def cancel(self, target_id):
        if self.outbox.remove(target_id):
            self._transmit(messages.cancel(target_id))

    def heartbeat(self, t_s, encoder, ask_reading: bool = False) -> int:
        """Returns the heartbeat's ``seq`` (a pushed reading's ``hb`` at or above it was latched
        after the controller had this clock). ``ask_reading``: ask for a reading latched after
        this heartbeat in the controller's reply (spec §12.6; it goes to :attr:`on_push` like a
        push; a controller that ignores the request still pushes one)."""
        with self._hb_lock:
            if self._clock[0] is None or float(t_s) >= self._clock[0]:
                self._clock = (float(t_s), int(encoder))
            # (else the clock stays: the line clock does not run back, as the controller's
            # does not; a seq stands for "the line clock had reached this heartbeat's")
            msg = self._heartbeat_msg(ask_reading)
        self.outbox.expire_unsent(float(t_s))
        self._transmit(msg)
        return msg["seq"]

    def read(self, t_s, timeout_s=0.25):
        """The controller's readings (a ``reading`` message: ``encoder``, ``t_ctl``, ``boot``,
        maybe ``joints``/``tcp``) asked for at the sorter's line time ``t_s``; None when the link
        is down or no answer came within ``timeout_s`` (wall seconds)."""
        if not self._connected.is_set():
            return None
        with self._reads_lock:
            self._read_seq += 1
            req = self._read_seq
            slot = self._reads[req] = [threading.Event(), None]
        try:
            if not self._transmit(messages.read(req, t_s)):
                return None
            slot[0].wait(timeout_s)
            return slot[1]
        finally:
            with self._reads_lock:
                self._reads.pop(req, None)

    def send(self, msg) -> bool:
        """Send a message that needs no delivery bookkeeping (e.g. controller-sim's ``jog``)
        now; True if it went out (False while the link is down)."""
        return self._transmit(messages.check(msg))

    def outcomes(self):
        out = []
        while self._in:
            out.append(self._in.popleft())
        return out

    def backlog(self) -> int:
        """Messages accepted but not yet handed to the connection (0 where sends are
        synchronous, as on TCP)."""
        return 0

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def status(self):
        return {"connected": self._connected.is_set(), "boot": self._boot,
                "outbox": len(self.outbox), **self.health, **self.outbox.counts}

    def wait_connected(self, timeout_s):
        return self._connected.wait(timeout_s)

    # --- what the transport calls ---------------------------------------------------
    def _on_wire(self, msg):
        """A message was just written to the connection."""
        t0 = self._t_frame.pop(msg.get("id"), None) if msg["type"] == "target" else None
        if t0 is not None:
            self.wire_latency_s.append(time.perf_counter() - t0)

    def _heartbeat_msg(self, ask_reading: bool = False, seq=None, clock=None):
        """A heartbeat with the line clock; a new ``seq`` with the clock now (atomically), or
        ``seq`` and ``clock`` given (a transport that sends a queued heartbeat's clock later:
        the seq it was given then, so the seq goes with that clock)."""
        with self._hb_lock:
            if seq is None:
                self._hb_seq += 1
                seq, clock = self._hb_seq, self._clock
        t, e = clock
        if t is not None:
            self._remember_clock(seq, t)
        extra = {"outcome_seq": self._outcome_seq, "boot": self._boot}
        if ask_reading:
            extra["ask_reading"] = True
        if t is not None:
            extra.update(t_s=t, encoder=e)
        return messages.heartbeat(seq, **extra)

    def _remember_clock(self, seq: int, t_s: float) -> None:
        with self._hb_lock:
            self._hb_clocks[int(seq)] = float(t_s)
            while len(self._hb_clocks) > HB_CLOCKS_KEPT:
                del self._hb_clocks[next(iter(self._hb_clocks))]

    def heartbeat_clock(self, seq) -> float | None:
        """The line time the heartbeat numbered ``seq`` carried (None: not one of the last
        ``HB_CLOCKS_KEPT`` with a clock). A reading with ``hb`` = seq was latched after the
        controller had it, so no earlier than that line time: the round trip's bound on the
        clock offset (:class:`runtime.link.readings.PushedEncoder`)."""
        with self._hb_lock:
            return self._hb_clocks.get(int(seq))

    def _hello_msg(self):
        extra = {"clock": "wall" if self.wall_clock else "stream"}
        if self.push_period_s is not None:
            extra["readings"] = {"period_s": self.push_period_s}
        return messages.hello("sorter", conveyor=self.conveyor, **extra)

    def _refusal(self, why: str) -> None:
        """A connection that did not become a link (no hello, another protocol): counted in
        ``refused_connects``; the last reason is ``health['refusal']`` (the run's exit names
        it), logged when it changes."""
        self.health["refused_connects"] += 1
        if self.health.get("refusal") != why:
            log.warning("controller refused as a link: %s", why)
            self.health["refusal"] = why

    def _hello_understood(self, msg) -> bool:
        """The controller's hello speaks our protocol (spec §12.1: ``proto``); another version's
        messages may mean other things (a field renamed, another unit), so the link is not
        opened (before, any ``proto`` was taken)."""
        if msg.get("proto") == messages.PROTOCOL:
            return True
        self._refusal(f"it speaks {msg.get('proto')!r}, the sorter {messages.PROTOCOL!r}")
        return False

    def _on_controller_hello(self, msg) -> list[dict]:
        """The controller's hello: returns what to (re)send, oldest first."""
        boot = msg.get("boot")
        new_boot = self._boot is not None and boot != self._boot
        if new_boot:
            self.health["controller_restarts"] += 1
            log.warning("controller restarted (boot %s → %s): resending targets without outcome",
                        self._boot, boot)
        if boot != self._boot:
            self._outcome_seq = 0
        self._boot = boot
        return self.outbox.resend_list(new_boot)

    def _on_message(self, msg):
        self.last_rx_wall = time.monotonic()
        kind = msg["type"]
        if kind == "ack":
            self.outbox.on_ack(msg["id"])
        elif kind == "reading" and msg["req"] == messages.PUSHED:
            self._pushed(msg)
        elif kind == "heartbeat" and msg.get("reading") is not None:
            self.health["reading_replies"] += 1          # the reply to an ask_reading heartbeat
            self._pushed(msg["reading"])
        elif kind == "reading":
            with self._reads_lock:
                slot = self._reads.get(msg["req"])
            if slot is not None and slot[1] is None:
                slot[1] = msg
                slot[0].set()
        elif kind == "outcome":
            before = self._outcome_seq
            went_back = msg["seq"] <= before and self.outbox.is_open(msg["id"])
            if went_back or msg["seq"] > before:
                self._outcome_seq = msg["seq"]
            if self.outbox.on_outcome(msg):
                self._in.append(msg)
            if went_back:
                self._restart_unannounced(msg["seq"], before)

    def _restart_unannounced(self, seq, before):
        """A first outcome of one of our targets numbered at or below one already received:
        the controller's numbers started again, a restart under the same ``boot`` id (one
        configured, not drawn at boot). It lost its queue then, so, as after an announced
        restart (spec §12.1), every target without an outcome goes again; a controller that
        did keep them acknowledges them as duplicates (before, they waited for outcomes that
        never came)."""
        self.health["controller_restarts"] += 1
        self.health["unannounced_restarts"] += 1
        log.warning("controller's outcome numbers started again (seq %d after %d) under the same "
                    "boot id %s: a restart; resending targets without outcome", seq, before,
                    self._boot)
        for target in self.outbox.resend_list(True):
            if self._transmit(target):
                self.outbox.mark_sent(target["id"], self.health["connects"])

    def _pushed(self, reading):
        if self.on_push is not None:
            self.on_push(reading)

    def _transmit(self, msg) -> bool:
        """Send now if connected; True if it went out."""
        raise NotImplementedError
