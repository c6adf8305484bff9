"""Delivery bookkeeping on both ends of the link, independent of the transport.

:class:`Outbox` (sorter side): every target has a unique id and stays in the outbox until the
controller reports its outcome. Targets not yet acknowledged are sent again after every
reconnect; after a controller restart (a new ``boot`` id in its hello) the acknowledged ones
without an outcome are sent again too (the controller lost them). The outbox is bounded: when
full it drops targets whose deadline has passed first, then the one with the earliest deadline,
and counts both.

:class:`SeenIds` (controller side): the ids already accepted, so that a target that arrives
twice (resent after a reconnect, or duplicated on the wire) is acknowledged again but queued
once.
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict, deque

log = logging.getLogger(__name__)


class Outbox:
    """Targets in flight, keyed by id (thread-safe). Line clock in seconds (``t``)."""

    def __init__(self, limit: int = 1024):
        self.limit = int(limit)
        self._lock = threading.Lock()
        self._entries: OrderedDict[int, dict] = OrderedDict()   # id → {"msg", "acked"}
        self.counts = {"sent": 0, "resent": 0, "acked": 0, "duplicate_acks": 0, "outcomes": 0,
                       "duplicate_outcomes": 0, "expired_unsent": 0, "dropped_expired": 0,
                       "dropped_overflow": 0, "cancelled": 0,
                       "late_outcomes": 0, "unknown_acks": 0, "unknown_outcomes": 0,
                       "stale_outcomes": 0}
        self.results: dict[int, dict] = {}     # id → outcome message (the last ones, bounded)
        self._result_order: deque = deque()
        self.lost_ids: list[int] = []          # dropped by overflow while still reachable
        self._gone = SeenIds()                 # ids dropped here without an outcome
        self.first_id = None                   # this run's first target id
        self.unknown_ids: list[int] = []       # outcomes of ids never sent (the first 100)

    def __len__(self):
        return len(self._entries)

    def add(self, msg: dict, now_t: float) -> bool:
        """Queue a target; False (and counted) when the id was used before."""
        tid = msg["id"]
        with self._lock:
            if tid in self._entries or tid in self.results:
                raise ValueError(f"target id {tid} used twice")
            if len(self._entries) >= self.limit:
                self._make_room(now_t)
            self._entries[tid] = {"msg": msg, "acked": False, "epoch": None}
            self.first_id = tid if self.first_id is None else self.first_id
            self.counts["sent"] += 1
        return True

    def _make_room(self, now_t):
        gone = [i for i, e in self._entries.items() if e["msg"]["t_deadline_s"] < now_t]
        if gone:
            for i in gone:
                del self._entries[i]
                self._gone.add(i)
            self.counts["dropped_expired"] += len(gone)
            return
        victim = min(self._entries, key=lambda i: self._entries[i]["msg"]["t_deadline_s"])
        del self._entries[victim]
        self._gone.add(victim)
        self.counts["dropped_overflow"] += 1
        self.lost_ids.append(victim)
        log.warning("outbox full (%d): dropped target %d, the most urgent", self.limit, victim)

    def remove(self, tid: int) -> bool:
        with self._lock:
            if self._entries.pop(tid, None) is None:
                return False
            self._gone.add(tid)
            self.counts["cancelled"] += 1
            return True

    def resend_list(self, new_boot: bool) -> list[dict]:
        """Messages to send after a (re)connect: the unacknowledged targets, and after a
        controller restart also the acknowledged ones without outcome. Oldest first."""
        with self._lock:
            out = [e["msg"] for e in self._entries.values() if new_boot or not e["acked"]]
            # (the caller marks them sent on the new connection)
            if new_boot:
                for e in self._entries.values():
                    e["acked"] = False
            self.counts["resent"] += len(out)
            return out

    def mark_sent(self, tid: int, epoch: int) -> None:
        """The target went out on connection number ``epoch``."""
        with self._lock:
            e = self._entries.get(tid)
            if e is not None:
                e["epoch"] = epoch

    def _never_sent(self, tid: int) -> bool:       # caller holds _lock
        return tid not in self._entries and tid not in self.results and tid not in self._gone

    def on_ack(self, tid: int) -> bool:
        with self._lock:
            e = self._entries.get(tid)
            if e is None and tid in self.results:     # the outcome came first: fine
                return False
            if self._never_sent(tid):
                self.counts["unknown_acks"] += 1
                return False
            if e is None or e["acked"]:
                self.counts["duplicate_acks"] += 1
                return False
            e["acked"] = True
            self.counts["acked"] += 1
            return True

    def on_outcome(self, msg: dict) -> bool:
        """Record an outcome; False for one already seen (duplicated on the wire) and for one
        of an id this outbox never held: ``stale_outcomes`` when the id is older than this
        run's first (a previous run's, resent by a controller that stayed up), else
        ``unknown_outcomes`` (a pick this run never sent: before, it was counted as the
        run's, so a controller that reported phantom picks doubled ``success``)."""
        tid = msg["id"]
        with self._lock:
            if tid in self.results:
                self.counts["duplicate_outcomes"] += 1
                return False
            if self._never_sent(tid):
                old = self.first_id is None or tid < self.first_id
                self.counts["stale_outcomes" if old else "unknown_outcomes"] += 1
                if not old and len(self.unknown_ids) < 100:
                    self.unknown_ids.append(tid)
                return False
            if self._entries.pop(tid, None) is None:
                self.counts["late_outcomes"] += 1     # of a target dropped here (overflow)
            self.results[tid] = msg
            self._result_order.append(tid)
            if len(self._result_order) > 100_000:
                self.results.pop(self._result_order.popleft(), None)
            self.counts["outcomes"] += 1
            return True

    def expire_unsent(self, now_t: float) -> list[int]:
        """Targets past their deadline that never went out: nobody can pick them any more.
        (A target that went out may have reached the controller, which reports an outcome for
        every target it received: it stays until that outcome arrives.)"""
        with self._lock:
            gone = [i for i, e in self._entries.items()
                    if e["epoch"] is None and e["msg"]["t_deadline_s"] < now_t]
            for i in gone:
                del self._entries[i]
                self._gone.add(i)
            self.counts["expired_unsent"] += len(gone)
            return gone

    def is_open(self, tid: int) -> bool:
        """The target is here and has no outcome yet."""
        with self._lock:
            return tid in self._entries

    def open_ids(self) -> list[int]:
        with self._lock:
            return list(self._entries)

    def latest_deadline(self) -> float | None:
        with self._lock:
            return max((e["msg"]["t_deadline_s"] for e in self._entries.values()), default=None)


class SeenIds:
    """Ids accepted so far, remembering the last ``limit`` of them."""

    def __init__(self, limit: int = 200_000):
        self.limit = int(limit)
        self._set: set[int] = set()
        self._order: deque = deque()

    def __contains__(self, tid) -> bool:
        return tid in self._set

    def add(self, tid: int) -> bool:
        """True if new."""
        if tid in self._set:
            return False
        self._set.add(tid)
        self._order.append(tid)
        if len(self._order) > self.limit:
            self._set.discard(self._order.popleft())
        return True
