"""A virtual robot controller for ``sortcal controller-sim`` (spec §12).

It plays the robot controller of the paper's cell: it keeps a target database fed over the link
(TCP or OPC UA, :mod:`runtime.link`), tracks the conveyor from the encoder, and executes each
target with a Delta in a *true* cell:

* the robot is the true Delta of the cell (``--cell``), driven by the nominal controller: a
  command ``cmd`` puts the joints at ``IK_nominal(cmd)`` and the real TCP at
  ``FK_true(IK_nominal(cmd))``;
* moves take the time of :mod:`runtime.motion` (trapezoidal joints, settle, latency) from where
  the robot is; the gripper closes at the planned ``t_grasp_s`` if the robot is there in time,
  else on arrival, as long as that is before the target's deadline (else the outcome is
  ``expired``); its conveyor tracking puts the TCP where the lump is by its own encoder at that
  instant: the command moved along the belt direction it was given (``belt_dir``,
  ``mm_per_count`` in the sorter's hello) by the travel since ``encoder_grasp``; then the robot
  follows the lump through the dwell, carries it to its bin and releases it (as the line
  simulator, :mod:`studies.line`);
* a grasp succeeds when the real TCP is within the gripper tolerance (15 mm, as the line
  simulator) of the lump. The lump is where the sorter said (``x_belt, y_belt, height`` at
  ``encoder_latch``), carried by the *true* encoder scale and mapped by the *true*
  ``belt_to_robot``: the controller judges the link, the timing and the calibration, not the
  sorter's perception.

The controller's clock and encoder are the line's: the sorter's heartbeats carry the stream's
``t_s`` and encoder reading (the controller-sim follows the stream's clock, so an hour of stream
can run as fast as the sorter goes); while no sorter is connected the line runs on in real time
(and so does the sorter's simulated clock while its link is down).

Fault injection (``--drop-at/--drop-for``, ``--restart-at``, ``--ack-delay-ms``,
``--duplicate``) follows spec §12; a restart loses the target database, the ids seen, the
unsent outcomes and acks, and the connection. After a restart the controller refuses every
target whose planned grasp lies before its boot (``encoder_grasp`` before the belt's reading at
the restart plus ``EARLY_PICK_S`` of travel, from its own conveyor tracking): such a target may
already have been picked before the restart, so picking it again could be a duplicate — the one
rule that keeps restarts free of duplicate picks.
"""
from __future__ import annotations

import heapq
import logging
import math
import queue
import random
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass

import numpy as np

from kinematics.belt import encoder_delta
from runtime.link import messages
from runtime.link.delivery import SeenIds
from runtime.motion import MotionLimits, ScalarIK, move_time_s
from runtime.safety import ScalarFK
from runtime.motion import BIN_ROBOT_MM

log = logging.getLogger(__name__)

# the controller's clock counts from its boot; the first boot was this long before line time 0
POWER_ON_S = 3600.0

# the most a pick may run ahead of the grasp instant the sorter planned for it (the controller
# plans its own intercept from its own clock): after a restart, a target planned to be grasped
# before the restart instant plus this may already have been picked, and is refused
EARLY_PICK_S = 1.0

PICK_COLUMNS = ("pick", "robot", "target", "t_dispatch_s", "t_grasp_s", "encoder_grasp", "x_belt",
                "y_belt", "height", "cmd_x", "cmd_y", "cmd_z", "class", "outcome")


@dataclass
class Faults:
    drop_at_s: float | None = None
    drop_for_s: float = 2.0
    restart_at_s: float | None = None
    restart_down_s: float = 0.5
    ack_delay_s: float = 0.0
    duplicate_p: float = 0.0
    seed: int = 0


class LineClock:
    """The line's clock and encoder as the controller sees them: samples (t, unwrapped counts)
    from heartbeats, interpolated and extrapolated. Unwrapped counts are relative to the last
    raw reading, so counters that wrap are harmless (docs/spec.md §1)."""

    def __init__(self, bits: int = 32, signed: bool = False):
        self.bits, self.signed = bits, signed
        self.samples: deque = deque(maxlen=256)     # (t_s, unwrapped counts, wall)
        self.raw_last, self.U_last = None, 0
        self.rate = 1.0                              # stream s per wall s
        self.t_ahead = -math.inf                     # a read's line time beyond the samples
        # a sorter on the wall clock (its hello's ``clock``): the controller's clock runs on its
        # own between heartbeats, line time = wall + offset, the offset the largest
        # heartbeat t_s − arrival seen (the heartbeat that travelled fastest)
        self.wall = False
        self.wall_offset = -math.inf

    def unwrap(self, raw: int) -> int:
        if self.raw_last is None:
            return 0
        return self.U_last + int(encoder_delta(int(raw), self.raw_last, self.bits, self.signed))

    def add(self, t_s: float, raw: int, wall: float):
        if self.samples:
            t0, _, w0 = self.samples[-1]
            if t_s <= t0:
                return
            if wall > w0:
                self.rate += 0.2 * ((t_s - t0) / (wall - w0) - self.rate)
                self.rate = min(max(self.rate, 0.01), 1e4)
        if self.wall:
            self.wall_offset = max(self.wall_offset, float(t_s) - wall)
        U = self.unwrap(raw)
        self.raw_last, self.U_last = int(raw), U
        self.samples.append((float(t_s), U, wall))

    def now(self, wall: float, connected: bool) -> float | None:
        """Line time: the last heartbeat's while a sorter is connected; without one the line
        runs on in real time (the sorter, when it runs faster than real time, slows to real
        time while its link is down, so that both ends agree on how long a fault lasts)."""
        if not self.samples:
            return None
        t, _, w = self.samples[-1]
        if self.wall and math.isfinite(self.wall_offset):
            return max(t, self.t_ahead, wall + self.wall_offset)
        return max(t, self.t_ahead) if connected else t + max(0.0, wall - w)

    def knows(self, t_s: float) -> bool:
        """Whether the counts at line time ``t_s`` are known: at or before the last heartbeat,
        or after it once two heartbeats give the belt's rate (with one, the belt would read
        as standing: a push so latched was the first frame's count at a later instant, which
        the sorter refused as a −5 … −70 mm glitch)."""
        return len(self.samples) >= 2 or (bool(self.samples) and t_s <= self.samples[-1][0])

    def counts_at(self, t_s: float) -> float:
        """Unwrapped counts at line time ``t_s`` (linear between samples, extrapolated after)."""
        s = self.samples
        if len(s) == 1:
            return float(s[0][1])
        i = len(s) - 1
        while i > 1 and s[i - 1][0] > t_s:
            i -= 1
        (t0, u0, _), (t1, u1, _) = s[i - 1], s[i]
        return u0 + (u1 - u0) * (t_s - t0) / (t1 - t0)

    def counts_per_s(self) -> float:
        """Encoder rate over the last second of samples (0 before two samples)."""
        s = self.samples
        if len(s) < 2:
            return 0.0
        t1, u1, _ = s[-1]
        j = len(s) - 2
        while j > 0 and t1 - s[j][0] < 1.0:
            j -= 1
        t0, u0, _ = s[j]
        return (u1 - u0) / (t1 - t0) if t1 > t0 else 0.0

    def raw_of(self, counts: float) -> int:
        """Raw reading (wrapped to the counter) of unwrapped counts."""
        r = (self.raw_last + int(round(counts)) - self.U_last) % (1 << self.bits)
        if self.signed and r >= 1 << (self.bits - 1):
            r -= 1 << self.bits
        return r


class BeltEncoder:
    """The controller's own encoder on the true belt (``belt.csv`` of ``sortcal simulate-stream``:
    ``t_s, travel_mm, encoder``), read at the line time of ``clock``; the same interface as
    :class:`LineClock` (unwrapped counts), so the conveyor tracking and the readings use it
    in place of the sorter's heartbeats."""

    def __init__(self, t_s, raw, clock: LineClock):
        self.bits, self.signed, self.clock = clock.bits, clock.signed, clock
        self.t = np.asarray(t_s, float)
        raw = np.asarray(raw, np.int64)
        steps = [int(encoder_delta(int(b), int(a), self.bits, self.signed))
                 for a, b in zip(raw[:-1], raw[1:], strict=True)]
        self.U = np.concatenate([[0], np.cumsum(steps)]).astype(float)
        self.raw0 = int(raw[0])
        if len(self.t) < 2 or np.any(np.diff(self.t) <= 0):
            raise ValueError("the belt needs two or more samples with increasing t_s")

    @property
    def samples(self):
        return self.clock.samples

    def knows(self, t_s: float) -> bool:
        """Its own encoder: the counts are known at any instant."""
        return True

    def counts_at(self, t_s: float) -> float:
        t, U = self.t, self.U
        if t_s <= t[-1]:
            return float(np.interp(t_s, t, U))
        return float(U[-1] + (U[-1] - U[-2]) / (t[-1] - t[-2]) * (t_s - t[-1]))

    def counts_per_s(self) -> float:
        now = self.clock.samples[-1][0] if self.clock.samples else float(self.t[0])
        return self.counts_at(now) - self.counts_at(now - 1.0)

    def raw_of(self, counts: float) -> int:
        r = (self.raw0 + int(round(counts))) % (1 << self.bits)
        if self.signed and r >= 1 << (self.bits - 1):
            r -= 1 << self.bits
        return r

    def unwrap(self, raw: int) -> int:
        now = self.clock.samples[-1][0] if self.clock.samples else float(self.t[0])
        u_now = int(round(self.counts_at(now)))
        return u_now + int(encoder_delta(int(raw), self.raw_of(u_now), self.bits, self.signed))


class VirtualRobot:
    """The true Delta of the cell under a nominal controller."""

    def __init__(self, cell, limits: MotionLimits | None = None, tolerance_mm: float = 15.0,
                 dwell_s: float = 0.15, release_s: float = 0.05):
        self.cell = cell
        self.ik_nominal = ScalarIK(cell.nominal)
        self.fk_true = ScalarFK(cell.robot)
        self.fk_nominal = ScalarFK(cell.nominal)
        self.limits = limits or MotionLimits()
        self.tolerance_mm, self.dwell_s = float(tolerance_mm), float(dwell_s)
        H = np.asarray(cell.belt_to_robot, float)
        self.R, self.t = H[:3, :3], H[:3, 3]
        self.f_true = float(cell.encoder_scale_mm_per_count)
        self.release_s = float(release_s)
        # a move that the motion-time model puts within 2 ms of the planned grasp meets it (the
        # sorter's intercept converges to 0.1 ms; a controller stretches its profile that much)
        self.on_time_s = 2e-3
        self.q_bin = self.ik_nominal(*BIN_ROBOT_MM) or [30.0, 30.0, 30.0]
        self.q = list(self.q_bin)
        self.t_free = -math.inf

    def lump_robot(self, target: dict, counts_grasp: float, counts_latch: float):
        """True robot-frame position of the lump at the grasp."""
        x = target["x_belt"] + self.f_true * (counts_grasp - counts_latch)
        return self.R @ np.array([x, target["y_belt"], target["height"]]) + self.t

    def plan(self, target: dict, t_start: float, belt_dir, speed_mm_s: float):
        """(t_grasp, cmd, joints) of executing ``target`` from ``t_start``: the planned grasp
        if the robot gets there in time, else the tracked grasp on arrival; None if the joints
        of the command are out of reach."""
        cmd = list(target["cmd"])
        t_g, shift = float(target["t_grasp_s"]), 0.0
        speed, bd = speed_mm_s, belt_dir
        for _ in range(4):                     # tracking: the later the grasp, the further along
            c = [cmd[i] + shift * bd[i] for i in range(3)]
            q = self.ik_nominal(*c)
            if q is None:
                return None
            arrive = t_start + move_time_s(self.q, q, self.limits) + self.limits.latency_s
            if arrive <= t_g + self.on_time_s:
                return t_g, c, q
            t_g = arrive
            shift = speed * (t_g - float(target["t_grasp_s"]))
        return t_g, c, q

    def grasp(self, cmd, q, lump_robot) -> tuple[bool, list]:
        tcp = self.fk_true(q)
        err = math.dist(tcp, lump_robot)
        return err <= self.tolerance_mm, list(tcp)


class Controller:
    """Target database, conveyor tracking, execution, outcomes, faults. All state changes run
    on one thread (:meth:`step`); transports call :meth:`on_message` from theirs (queued)."""

    # a heartbeat that asks for a reading (``ask_reading``, spec §12.6) is answered with one
    # (an OPC UA Heartbeat call waits for that answer); a controller without it only pushes
    answers_heartbeats = True

    def __init__(self, cell, faults: Faults | None = None, tolerance_mm: float = 15.0,
                 queue_limit: int = 4096, motion: MotionLimits | None = None, belt=None):
        self.cell = cell
        self.faults = faults or Faults()
        self.robot = VirtualRobot(cell, motion, tolerance_mm)
        self.queue_limit = int(queue_limit)
        self.inbox: queue.Queue = queue.Queue()
        self.rng = random.Random(self.faults.seed)
        self.clock = LineClock(int(cell.encoder_bits), bool(cell.encoder_signed))
        # the controller's encoder: its own on the true belt (``belt``: (t_s, raw) arrays of
        # belt.csv), else the one the sorter's heartbeats report (a shared encoder signal)
        self.encoder = BeltEncoder(*belt, self.clock) if belt is not None else self.clock
        self.held_encoder = 0            # the reading while no line clock runs (a stopped belt)
        self.t_boot_line = -POWER_ON_S   # line time of the boot (the controller's clock's zero)
        self.reads = 0
        self.pushes = 0                  # readings sent unasked (pushes and heartbeat replies)
        self.reading_replies = 0         # of them, in replies to ask_reading heartbeats
        self._asked = None               # (conn, seq) of a heartbeat that asked for a reading
        self.push_period_s = None        # pushed readings: asked for in the sorter's hello
        self._pushed = (-math.inf, None, None)   # (line time, hb, robot free at) of the last push
        self.hb_rx = 0                   # seq of the last sorter heartbeat with a clock
        self.picks: list[dict] = []
        self.counts = {"targets": 0, "duplicate_targets": 0, "picked": 0, "missed": 0,
                       "expired": 0, "refused_before_boot": 0, "cancelled": 0, "queue_dropped": 0,
                       "restarts": 0, "drops": 0, "connections": 0, "sent_twice": 0}
        self.executed_ids: dict[int, int] = {}      # id → times executed (the observer's record)
        self.conn = None
        self.server = None
        self.t_first = None
        self.refuse_until = None
        self._done_faults = set()
        self._boot_state()

    def _boot_state(self):
        self.boot = uuid.uuid4().hex[:12]
        self.boot_counts = None          # the belt at (re)boot, in unwrapped counts
        self.seen = SeenIds()
        self.db: dict[int, dict] = {}
        self.outcomes: list[dict] = []    # sent, not yet acknowledged by the sorter
        self.next_seq = 1
        self.delayed: list = []           # heap of (wall due, n, conn, msg)
        self.conveyor = {}
        self.hb_seq = 0
        self.live = set()                 # connections whose hello this boot has seen

    # --- transport side --------------------------------------------------------------
    def on_message(self, conn, msg):
        self.inbox.put((conn, msg))

    def on_disconnect(self, conn):
        self.inbox.put((conn, None))

    def heartbeat_msg(self):
        self.hb_seq += 1
        return messages.heartbeat(self.hb_seq, boot=self.boot, queue=len(self.db))

    def _send(self, conn, msg):
        if conn is None:
            return
        conn.send(msg)
        if self.faults.duplicate_p and self.rng.random() < self.faults.duplicate_p:
            self.counts["sent_twice"] += 1
            conn.send(msg)

    # --- message handling -------------------------------------------------------------
    def _handle(self, conn, msg, wall):
        if msg is None:
            if conn is self.conn:
                self.conn = None
            self.live.discard(conn)
            return
        kind = msg["type"]
        if kind != "hello" and conn not in self.live:
            return          # sent before a restart: this controller never received it
        if kind == "hello":
            self._on_hello(conn, msg)
        elif kind == "heartbeat":
            self._on_heartbeat(conn, msg, wall)
        elif kind == "target":
            self._on_target(conn, msg, wall)
        elif kind == "read":
            self._on_read(conn, msg, wall)
        elif kind == "jog":
            self._on_jog(msg)
        elif kind == "cancel":
            if self.db.pop(msg["id"], None) is not None:
                self.counts["cancelled"] += 1
                self._outcome(msg["id"], "cancelled")
            self._ack(conn, msg["id"], wall)

    def _on_hello(self, conn, msg):
        self.conn = conn
        self.live.add(conn)
        self.counts["connections"] += 1
        self.conveyor = dict(msg.get("conveyor") or {})
        self.clock.wall = msg.get("clock") == "wall"
        rd = msg.get("readings")
        self.push_period_s = float(rd["period_s"]) if rd else None
        conn.send(messages.hello("controller", boot=self.boot))
        for out in self.outcomes:                 # unacknowledged outcomes, in order
            self._send(conn, out)

    def _on_heartbeat(self, conn, msg, wall):
        seq = int(msg.get("outcome_seq", 0))
        if seq and msg.get("boot", self.boot) == self.boot:
            self.outcomes = [o for o in self.outcomes if o["seq"] > seq]
        if "t_s" in msg and "encoder" in msg:
            self.hb_rx = max(self.hb_rx, int(msg["seq"]))
            if msg.get("ask_reading") and self.answers_heartbeats:
                self._asked = (conn, int(msg["seq"]))
            self.clock.add(float(msg["t_s"]), int(msg["encoder"]), wall)
            if self.boot_counts is None:
                self.boot_counts = self.encoder.counts_at(self.clock.samples[-1][0])
            if self.t_first is None and self.counts["targets"]:
                self.t_first = float(msg["t_s"])

    def _on_read(self, conn, msg, wall):
        """The controller's readings: its encoder latched as it handles the request, with the
        time of its own clock (seconds since its boot), the robot's joints and TCP (the
        controller's nominal kinematics, as a pendant shows them) and when it is free
        (``free_at``, its clock: the end of the pick it executes, or of the last one)."""
        self.reads += 1
        t = float(msg["t_s"])
        if self.clock.samples:           # the sorter's clock (the line's, while connected)
            self.clock.t_ahead = max(self.clock.t_ahead, t)
            t_latch = self.clock.now(wall, True)          # latched as the request is handled
            self._execute_due(t_latch)                    # the robot as it is at that instant
            enc = self.encoder.raw_of(self.encoder.counts_at(t_latch))
        else:                            # no line clock yet: the belt stands
            t_latch, enc = t, self.held_encoder
        self._send(conn, self._reading(msg["req"], enc, t_latch))

    def _reading(self, req, enc, t_latch, **extra):
        rb = self.robot
        extra["queued"] = len(self.db)
        if math.isfinite(rb.t_free):
            extra["free_at"] = rb.t_free - self.t_boot_line
        return messages.reading(req, enc, t_latch - self.t_boot_line, self.boot,
                                joints=[round(v, 4) for v in rb.q],
                                tcp=[round(v, 4) for v in rb.fk_nominal(rb.q)], **extra)

    def _answer_heartbeat(self, now_t):
        """The reply to a heartbeat that asked for a reading (spec §12.6): a heartbeat with
        ``ack`` (its seq) and ``reading``, latched now, after the picks due by then were
        executed; it stands for the push of that clock."""
        if self._asked is None:
            return
        conn, seq = self._asked
        self._asked = None
        if conn is not self.conn or conn not in self.live:
            return
        enc = self.encoder.raw_of(self.encoder.counts_at(now_t))
        self._pushed = (now_t, self.hb_rx, self.robot.t_free)
        self.pushes += 1
        self.reading_replies += 1
        reading = self._reading(messages.PUSHED, enc, now_t, hb=self.hb_rx)
        conn.send({**self.heartbeat_msg(), "ack": seq, "reading": reading})     # as pushes: not duplicated

    def _push(self, now_t):
        """Pushed readings (spec §12.6): every ``push_period_s`` of the controller's clock, and at
        once when a new sorter clock arrived or the robot's state changed (a pick executed),
        each latched now, after the picks due by now were executed."""
        last_t, last_hb, last_free = self._pushed
        if self.push_period_s is None or self.conn is None or self.conn not in self.live:
            return
        if now_t - last_t < self.push_period_s and self.hb_rx == last_hb and self.robot.t_free == last_free:
            return
        if not self.encoder.knows(now_t):
            return
        enc = self.encoder.raw_of(self.encoder.counts_at(now_t))
        self._pushed = (now_t, self.hb_rx, self.robot.t_free)
        self.pushes += 1
        self._send_push(self.conn, self._reading(messages.PUSHED, enc, now_t, hb=self.hb_rx))

    def _send_push(self, conn, msg):
        """A push goes out at once (on OPC UA the subscription then publishes it)."""
        conn.send(msg)

    def _on_jog(self, msg):
        """The pendant (simulated): put the robot at ``joints`` (deg) or at the TCP ``tcp``
        (mm, nominal kinematics), and/or the stopped belt at the reading ``encoder``."""
        rb = self.robot
        if msg.get("joints") is not None:
            rb.q = [float(v) for v in msg["joints"]]
        elif msg.get("tcp") is not None:
            q = rb.ik_nominal(*[float(v) for v in msg["tcp"]])
            if q is None:
                log.warning("jog: TCP %s out of reach, robot not moved", msg["tcp"])
            else:
                rb.q = list(q)
        if isinstance(msg.get("encoder"), int):
            self.held_encoder = int(msg["encoder"])

    def _on_target(self, conn, msg, wall):
        tid = msg["id"]
        if not self.seen.add(tid):
            self.counts["duplicate_targets"] += 1
            self._ack(conn, tid, wall, duplicate=True)
            return
        self.counts["targets"] += 1
        if self.t_first is None and self.clock.samples:
            self.t_first = self.clock.samples[-1][0]
        if self._before_boot(msg):
            self.counts["refused_before_boot"] += 1
            self._outcome(tid, "expired", reason="planned grasp before the controller's boot")
        else:
            if len(self.db) >= self.queue_limit:
                self._make_room()
            self.db[tid] = msg
        self._ack(conn, tid, wall)

    def _before_boot(self, msg):
        if self.counts["restarts"] == 0 or self.boot_counts is None:
            return False
        return self._counts_of(msg["encoder_grasp"]) < self.boot_counts

    def _counts_of(self, raw):
        return self.encoder.unwrap(int(raw))

    def _make_room(self):
        now = self.clock.samples[-1][0] if self.clock.samples else -math.inf
        gone = [i for i, t in self.db.items() if t["t_deadline_s"] < now] or \
            [min(self.db, key=lambda i: self.db[i]["t_deadline_s"])]
        for i in gone:
            del self.db[i]
            self._outcome(i, "expired", reason="controller queue full")
        self.counts["queue_dropped"] += len(gone)

    def _ack(self, conn, tid, wall, duplicate=False):
        msg = messages.ack(tid, duplicate)
        if self.faults.ack_delay_s > 0:
            heapq.heappush(self.delayed, (wall + self.faults.ack_delay_s, id(msg), conn, msg))
        else:
            self._send(conn, msg)

    def _outcome(self, tid, result, **extra):
        msg = {"type": "outcome", "id": int(tid), "seq": self.next_seq, "result": result, **extra}
        self.next_seq += 1
        self.outcomes.append(msg)
        self._send(self.conn, msg)

    # --- execution --------------------------------------------------------------------
    def _belt_dir(self):
        return [float(v) for v in self.conveyor.get("belt_dir", (1.0, 0.0, 0.0))]

    def _speed(self):
        """Belt speed (mm/s) from the controller's own encoder and the conveyor scale it was
        configured with (the sorter's hello)."""
        f = float(self.conveyor.get("mm_per_count", self.robot.f_true))
        return f * self.encoder.counts_per_s()

    def _execute_due(self, now_t):
        """Execute every queued target whose grasp instant has come (earliest first)."""
        while self.db:
            tid = min(self.db, key=lambda i: self.db[i]["t_grasp_s"])
            tgt = self.db[tid]
            start = max(self.robot.t_free, float(tgt.get("t_received_s", -math.inf)))
            plan = self.robot.plan(tgt, start, self._belt_dir(), self._speed())
            if plan is None or plan[0] > float(tgt["t_deadline_s"]):
                del self.db[tid]
                self.counts["expired"] += 1
                self._outcome(tid, "expired", reason="cannot reach it before its deadline")
                continue
            t_g, cmd, q = plan
            if t_g > now_t:
                return
            del self.db[tid]
            self._grasp(tgt, start, t_g, cmd, q)

    def _grasp(self, tgt, start, t_g, cmd, q):
        """Conveyor tracking: the command goes where the lump is by the controller's own
        encoder at the grasp (the planned command moved by the travel since ``encoder_grasp``)."""
        c_g = self.encoder.counts_at(t_g)
        f = float(self.conveyor.get("mm_per_count", self.robot.f_true))
        shift = f * (c_g - self._counts_of(tgt["encoder_grasp"]))
        bd0 = self._belt_dir()
        cmd = [float(tgt["cmd"][i]) + shift * bd0[i] for i in range(3)]
        q = self.robot.ik_nominal(*cmd) or q
        lump = self.robot.lump_robot(tgt, c_g, self._counts_of(tgt["encoder_latch"]))
        ok, tcp = self.robot.grasp(cmd, q, lump)
        rb = self.robot
        # the dwell, then from the grasp joints to the bin and the release (the line simulator's
        # cycle, so that both count the same picks)
        rb.q = list(rb.q_bin)
        rb.t_free = t_g + rb.dwell_s + move_time_s(q, rb.q_bin, rb.limits) + rb.release_s
        tid = int(tgt["id"])
        self.executed_ids[tid] = self.executed_ids.get(tid, 0) + 1
        lump = int(tgt.get("lump", tid))
        self.counts["picked" if ok else "missed"] += 1
        x_b = float(tgt["x_belt"]) + rb.f_true * (c_g - self._counts_of(tgt["encoder_latch"]))
        enc_g = self.encoder.raw_of(c_g)
        self.picks.append({"pick": len(self.picks), "robot": int(tgt.get("robot", 0)), "target": lump,
                           "t_dispatch_s": start,
                           "t_grasp_s": t_g, "encoder_grasp": enc_g, "x_belt": x_b,
                           "y_belt": float(tgt["y_belt"]), "height": float(tgt["height"]),
                           "cmd_x": cmd[0], "cmd_y": cmd[1], "cmd_z": cmd[2],
                           "class": tgt["class"], "outcome": "success" if ok else "miss"})
        self._outcome(tid, "success" if ok else "miss", t_grasp_s=t_g, encoder_grasp=enc_g,
                      grasp_robot=[round(v, 3) for v in tcp])

    # --- faults -----------------------------------------------------------------------
    def _faults(self, now_t, wall):
        f = self.faults
        if self.t_first is None or now_t is None:
            return
        since = now_t - self.t_first
        if f.drop_at_s is not None and "drop" not in self._done_faults and since >= f.drop_at_s:
            self._done_faults.add("drop")
            self.counts["drops"] += 1
            log.warning("fault: dropping connections for %.1f s", f.drop_for_s)
            self._refuse(now_t + f.drop_for_s)
        if f.restart_at_s is not None and "restart" not in self._done_faults and since >= f.restart_at_s:
            self._done_faults.add("restart")
            self.counts["restarts"] += 1
            log.warning("fault: controller restart (state lost)")
            self._refuse(now_t + f.restart_down_s)
            self._boot_state()
            # the conveyor tracking survives (the encoder is the controller's own hardware): the
            # boot reading is the belt at the restart, not the sorter's next (lagging) heartbeat
            self.boot_counts = self.encoder.counts_at(now_t + EARLY_PICK_S)
            self.t_boot_line = now_t
        if self.refuse_until is not None and now_t >= self.refuse_until:
            self.refuse_until = None
            if self.server is not None:
                self.server.refusing = False

    def _refuse(self, until):
        self.refuse_until = until
        if self.server is not None:
            self.server.refusing = True
            self.server.drop_all()
        self.conn = None

    # --- the loop -----------------------------------------------------------------------
    def step(self, timeout_s: float = 0.01):
        """Handle queued messages, due acks, faults and the picks that are due."""
        try:
            conn, msg = self.inbox.get(timeout=timeout_s)
            batch = [(conn, msg)]
        except queue.Empty:
            batch = []
        while True:
            try:
                batch.append(self.inbox.get_nowait())
            except queue.Empty:
                break
        for conn, msg in batch:
            wall = time.monotonic()
            if msg is not None and msg["type"] == "target" and self.clock.samples:
                msg["t_received_s"] = self.clock.now(wall, True)
            self._handle(conn, msg, wall)
            self._advance(wall)
        self._advance(time.monotonic())

    def _advance(self, wall):
        while self.delayed and self.delayed[0][0] <= wall:
            _, _, conn, msg = heapq.heappop(self.delayed)
            if conn is self.conn:
                self._send(conn, msg)
        now_t = self.clock.now(wall, self.conn is not None)
        if now_t is None:
            return
        self._faults(now_t, wall)
        self._execute_due(now_t)
        self._answer_heartbeat(now_t)
        self._push(now_t)

    def run(self, stop: threading.Event):
        while not stop.is_set():
            self.step(min(0.01, self.push_period_s or 0.01))

    def summary(self) -> dict:
        dup = sum(n - 1 for n in self.executed_ids.values() if n > 1)
        return {**self.counts, "duplicate_picks": dup, "picks": len(self.picks), "boot": self.boot,
                "reads": self.reads, "pushes": self.pushes, "reading_replies": self.reading_replies}


def load_cell(path):
    """The true cell: a ``sortcal-truth/1`` file (``sortcal simulate``) or a calibration file
    (its ``calibrated`` robot is taken as the true one). Both are checked by the calibration
    reader (a truth file as the calibration it is: its ``robot.true`` as ``calibrated``), so a
    field that no cell has is an InputError naming it."""
    from pathlib import Path

    from calib.calfile import calibration_from_dict, load_calibration
    from calib.errors import InputError
    from calib.session import parse_json_bytes, read_bytes

    doc = parse_json_bytes(read_bytes(Path(path)), str(path))
    if not isinstance(doc, dict) or doc.get("format") != "sortcal-truth/1":
        return load_calibration(path)
    robot = doc.get("robot") if isinstance(doc.get("robot"), dict) else {}
    as_cal = {**doc, "format": "sortcal-calibration/1", "method": "truth",
              "robot": {**robot, "calibrated": robot.get("true")}}
    as_cal["robot"].pop("true", None)
    try:
        return calibration_from_dict(as_cal, str(path))
    except InputError as exc:      # the truth file's own name for the true robot
        field = exc.field.replace("robot.calibrated", "robot.true") if exc.field else None
        raise InputError(exc.reason, source=str(path), field=field) from None


def write_picks(path, picks) -> None:
    """The picks file (spec §10), written atomically."""
    from calib.atomic import write_text_atomic
    lines = [",".join(PICK_COLUMNS)]
    for p in picks:
        lines.append(f"{p['pick']},{p['robot']},{p['target']},{p['t_dispatch_s']:.4f},"
                     f"{p['t_grasp_s']:.4f},{p['encoder_grasp']},{p['x_belt']:.3f},{p['y_belt']:.3f},"
                     f"{p['height']:.2f},{p['cmd_x']:.3f},{p['cmd_y']:.3f},{p['cmd_z']:.3f},"
                     f"{p['class']},{p['outcome']}")
    write_text_atomic(path, "\n".join(lines) + "\n")


def _serve_until_stopped(controller, scheme, host, port, pki_dir, on_listening, stop) -> None:
    from runtime.hostport import join_hostport
    if scheme == "tcp":
        from runtime.link.tcp import TcpServer
        server = TcpServer(host, port, controller)
        bound = f"tcp://{join_hostport(host, server.port)}"
    else:
        from runtime.link.opcua import OpcuaServer
        server = OpcuaServer(host, port, controller, pki_dir=pki_dir)
        bound = f"opc.tcp://{join_hostport(host, server.port)}"
    server.heartbeat_msg = controller.heartbeat_msg
    controller.server = server
    if on_listening:
        on_listening(bound)
    try:
        controller.run(stop)
    finally:
        server.close()


def serve(controller: Controller, url: str, pki_dir=None, on_listening=None,
          stop: threading.Event | None = None) -> dict:
    """Serve ``controller`` at ``url`` until ``stop`` is set or SIGTERM/SIGINT arrives;
    returns the summary."""
    import signal

    from runtime.link import parse_url
    scheme, host, port = parse_url(url)
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, lambda *_: stop.set())
                    for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        _serve_until_stopped(controller, scheme, host, port, pki_dir, on_listening, stop)
    finally:            # (they were left set: after a refused port, a Ctrl-C only set `stop`)
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
    return controller.summary()
