"""``sortcal run``: the sorter as a long-running process (spec §12).

Frames (detections + the encoder reading latched with the frame) come from a
:class:`FrameSource`; each frame goes through :class:`runtime.pipeline.Sorter`; picks are
planned for the controller's robot as the sorter models it (free at ``t_free`` with joints
``q_free``) and sent over :mod:`runtime.link` as target messages — one pick per lump — with the
belt position at the frame's encoder latch, the class, the compensated nominal command at the
planned grasp, and the deadline (the last instant the robot can still meet the lump). Outcomes
come back over the link; the drift watch (:mod:`runtime.drift`) reads the tracks and outcomes.

Clock: the frame's ``t_s`` (spec §10; ``frame / fps`` when the stream has none). With
``realtime`` the process paces frames on the wall clock; without it, it runs as fast as it can
and the controller follows the stream's clock (heartbeats carry ``t_s`` and the encoder) —
except while the link is down: then both ends let the line run in real time.

Stop: at the end of the source, or on SIGTERM/SIGINT, it stops taking frames, keeps planning
and sending the lumps already queued while they are still reachable, waits until every target
sent has an outcome or has expired, writes its log and returns the summary.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import sys
import threading
import time

import numpy as np

from runtime.link import messages
from runtime.motion import move_time_s

log = logging.getLogger(__name__)

# per pick cycle, the time the modelled robot is kept busy beyond the motion-time model, by
# where the encoder reading comes from (spec §12.5, docs/bench-line.md: measured)
SLACK_S = {"stream": 0.0, "controller": 0.0, "pushed": 0.0}
ENCODERS = tuple(SLACK_S)
# in real time, added: the controller grasps a few ms later than planned early in a run (the
# first four picks 3.5-4.6 ms: the target reaches it after the instant planned for), which the
# stream encoder, without readings, cannot see (docs/bench-line.md, round 6: measured)
REALTIME_SLACK_S = {"stream": 0.003}
MAX_REFUSAL_RETRIES = 3        # a lump refused "retry later" this often: the refusal is final
AMEND_LEAD_S = 0.05            # a target is amended only this long or more before its grasp


def first_target_id(now_s: float | None = None) -> int:
    """The first target id of a run: the start time in ms since 1970, times 1000.

    A controller that stays up while the sorter restarts remembers the ids it has accepted and
    drops a repeat as a duplicate (spec §12.2), so a second run that counted from 1 again had
    its targets discarded. Ids that start at the run's start time stay unique across runs
    (a run would need 1000 targets per millisecond to reach the next run's ids) and stay below
    2^53, so any JSON reader keeps them exact."""
    return int((time.time() if now_s is None else now_s) * 1000) * 1000


class JsonLog:
    """JSON-lines event log (one object per line, flushed); a no-op without a path. A write
    that fails (the disk full) stops the log, not the sorter: ``failed`` says why."""

    def __init__(self, path=None):
        from calib.atomic import refused_by_the_disk
        self.path, self.failed = path, None
        with refused_by_the_disk(path, "--log"):
            self.fh = open(path, "a", encoding="utf-8") if path else None

    def write(self, event: str, **fields):
        if self.fh is not None:
            try:
                self.fh.write(json.dumps({"event": event, "wall": round(time.time(), 4),
                                          **fields}) + "\n")
                self.fh.flush()
            except OSError as exc:
                self._stop(exc)

    def _stop(self, exc: OSError):
        self.failed = exc.strerror or str(exc)
        print(f"sortcal run: {self.path}: cannot write the log ({self.failed}): it stops here, "
              "the sorter goes on", file=sys.stderr, flush=True)
        with contextlib.suppress(OSError):
            self.fh.close()
        self.fh = None

    def close(self):
        if self.fh is not None:
            try:
                self.fh.close()
            except OSError as exc:
                self._stop(exc)
            self.fh = None


class StreamSource:
    """Frames of a parsed STREAM file (:func:`runtime.replay.read_stream`)."""

    def __init__(self, stream: dict, fps: float = 7.0):
        self.s, self.fps = stream, float(fps)
        self.class_names = stream["class_names"]

    def __iter__(self):
        s = self.s
        st, t_col = s["starts"], s.get("t_s")
        for k in range(s["n_frames"]):
            a, b = st[k], st[k + 1]
            t = float(t_col[k]) if t_col is not None else k / self.fps
            yield (t, int(s["encoder"][k]), s["u"][a:b], s["v"][a:b], s["radius_px"][a:b],
                   s["height"][a:b], s["cls"][a:b], int(s["frame"][k]))


class LineProcess:
    """The sorter on the line: frames in, target messages out, outcomes in."""

    def __init__(self, cal, link, class_names, pick_class: str = "gangue", realtime: bool = False,
                 lookahead_s: float = 1.0 / 7.0, dwell_s: float = 0.15, log_path=None, drift=None,
                 status_every_s: float = 5.0, status_out=None, bin_mm=None, release_s: float = 0.05,
                 encoder: str = "stream", slack_s: float | None = None):
        from runtime.pipeline import Sorter
        codes = [i for i, n in enumerate(class_names) if n == pick_class]
        self.sorter = Sorter(cal, pick_classes=codes or [-99])
        self.sorter.amend_lead_s = AMEND_LEAD_S     # grasps postponed while slipping: past it
        self.tf, self.link, self.class_names = self.sorter.tf, link, list(class_names)
        self.realtime, self.lookahead_s, self.dwell_s = bool(realtime), float(lookahead_s), float(dwell_s)
        self.release_s = float(release_s)
        if encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {', '.join(ENCODERS)}")
        # margin per pick cycle (spec §12.5): the robot is modelled from the planned grasp; the
        # controller tracks the lump with its own encoder, so where it really grasps, and hence
        # its move to the bin, differs by the error of the reading the pick was planned from
        if slack_s is None:
            slack_s = SLACK_S[encoder] + (REALTIME_SLACK_S.get(encoder, 0.0) if realtime else 0.0)
        self.slack_s = float(slack_s)
        self.reader, self.encoder = None, encoder
        if encoder == "controller":
            from runtime.link.readings import ControllerEncoder
            self.reader = ControllerEncoder(link, self._clock_now, self.tf.f_mm_per_count, self._wrap)
        elif encoder == "pushed":
            from runtime.link.readings import PushedEncoder
            period = getattr(link, "push_period_s", None) or 0.02
            self.reader = PushedEncoder(link, self._clock_now, self.tf.f_mm_per_count, self._wrap,
                                        max_age_s=max(0.05, 3.0 * period),
                                        sync=None if self.realtime else self._sync,
                                        settle=lambda: self._hb_seq)
        self._synced = (None, None)               # (line time, heartbeat seq) of the last sync
        self._hb_seq = 0                          # real time, pushed: the frame's heartbeat
        self._t_plan = None                       # simulated clock: the instant being planned
        self._rt = None                           # real time: (monotonic, line time) at start
        from runtime.motion import BIN_ROBOT_MM, ScalarIK   # the bin: a nominal command
        self.q_bin = ScalarIK(cal.nominal)(*(bin_mm or BIN_ROBOT_MM)) or [30.0, 30.0, 30.0]
        self.q_free = list(self.q_bin)            # the robot starts at its bin
        self.t_free = -math.inf
        self._t_grasp_sent = -math.inf            # planned grasp of the last target sent
        self.picks: dict[int, object] = {}        # message id → the runtime's Pick
        self._next_id = first_target_id()
        self.t = self.enc = None
        self.stop = threading.Event()
        self.log = JsonLog(log_path)
        self.drift = drift
        self.status_every_s, self.status_out = float(status_every_s), status_out
        self._last_status = time.monotonic()
        self.counts = {"frames": 0, "targets": 0, "expired_in_queue": 0, "success": 0, "miss": 0,
                       "expired": 0, "cancelled": 0, "refused": 0, "refused_retry": 0,
                       "amended": 0, "withdrawn": 0, "robot_busy": 0,
                       "robot_free_early": 0}
        self.sent: dict[int, dict] = {}
        self.refusals: dict[str, int] = {}        # the controller's reason → picks it refused
        self.refusals_retried: dict[str, int] = {}   # … → refusals it said to retry later
        self.retries: dict[int, int] = {}         # lump → its refusals retried
        self._retry_due: list = []                # (line time, pick) back in the queue then
        self._before_last = None                  # (id, t_free, q_free, t_grasp) before the last pick
        self._msg_of_lump: dict[int, int] = {}    # lump → the id of its latest target sent
        self.send_cpu_ms: list[float] = []
        self._cpu0 = 0.0
        self._wall_start = None

    # --- one frame ----------------------------------------------------------------------
    def frame(self, t, enc, u, v, r, h, c, frame_no=None):
        wall0, self._cpu0 = time.perf_counter(), time.thread_time()
        self.t, self.enc = float(t), int(enc)
        if self._asks_early():
            self._sync()            # the controller's reading comes back while the frame is worked on
        elif self.encoder == "pushed":              # (a controller on our encoder pushes at once)
            self._hb_seq = self.link.heartbeat(self.t, self.enc)
        res = self.sorter.frame(enc, u, v, r, h, c, frame=frame_no, t_s=t)
        self.counts["frames"] += 1
        if res.expired:
            self.counts["expired_in_queue"] += len(res.expired)
            self.log.write("expired_in_queue", t_s=self.t, lumps=[int(i) for i in res.expired])
        self._restore_refused()
        self._amend()
        self._dispatch(wall0)
        if self.encoder != "pushed":
            self.link.heartbeat(self.t, self.enc)
        self._collect()
        if self.drift is not None:
            self.drift.frame(enc, u, v, h, res.det_track, res.retired, self.t)
        self._status()

    def _encoder_at(self, t):
        """Raw reading predicted at line time ``t`` from the last frame and the belt speed."""
        counts = (t - self.t) * (self.sorter.counter_speed_mm_s or 0.0) / self.tf.f_mm_per_count
        return self._wrap(self.enc + int(round(counts)))

    def _clock_now(self):
        """The sorter's line clock now (None before the first frame): the wall clock in real
        time; else the last frame's time, or the later instant a pushed reading was asked
        for (what the controller's clock follows)."""
        if self._rt is not None:
            return self._rt[1] + (time.monotonic() - self._rt[0])
        return self.t if self._t_plan is None else max(self.t, self._t_plan)

    def _asks_early(self) -> bool:
        """Pushed readings on the simulated clock: the frame's heartbeat goes out before the
        frame is worked on (not after its targets) and asks for a reading in the reply. (In
        real time it goes out first too, without asking: a controller-sim whose encoder is the
        heartbeats' then pushes the frame's count before the sorter plans from it.)"""
        return self.encoder == "pushed" and not self.realtime

    def _sync(self):
        """Simulated clock, pushed readings: the seq of a heartbeat that carries the instant
        being planned and asks for a reading in the controller's reply (spec §12.6), sent now
        unless one was sent at this instant already, so that the controller latches its
        reading then, as a read does (``--encoder controller``) and as a push a few ms old
        does in real time; the heartbeat's reading is the prediction at that instant (the
        controller's own encoder is what it pushes)."""
        t = self._clock_now()
        if self._synced[0] != t:
            enc = self.enc if t == self.t else self._encoder_at(t)
            self._synced = (t, self.link.heartbeat(t, enc, ask_reading=True))
        return self._synced[1]

    def _reading_at(self, t_start):
        """The robot's encoder reading at ``t_start``: predicted from the frame, or read from
        the controller (None: no usable reading, counted; nothing is planned then)."""
        if self.reader is None:
            return self._encoder_at(t_start)
        asks = self.encoder == "controller" or not self.realtime   # a round trip, or a sync wait
        if asks and self.sorter.plan(self.q_free, encoder_now=self._encoder_at(t_start)) is None:
            return None                       # nothing reachable by the prediction: no need to ask
        self._t_plan = t_start
        return self.reader.at(t_start, self.sorter.counter_speed_mm_s or 0.0)

    def _wrap(self, raw):
        bits = self.tf.bits
        r = raw % (1 << bits)
        if self.tf.signed and r >= 1 << (bits - 1):
            r -= 1 << bits
        return r

    def _dispatch(self, wall0=None):
        """Plan and send picks while the modelled robot is free before the next frame (as
        the line simulator dispatches): one target message per pick, each with a new id."""
        while self.sorter.belt_speed_mm_s:
            # the robot cannot start before now: in real time the frame's time stamp is past; on
            # the simulated clock the controller's clock may be at an instant already asked for
            t_floor = max(self.t, self._clock_now())
            self._probe_free(t_floor)
            self._adopt_free_at(t_floor)
            t_start = max(self.t_free, t_floor)
            if t_start >= self.t + self.lookahead_s:
                return
            enc = self._reading_at(t_start)
            if enc is None:
                return
            if self._adopt_free_at(t_floor):      # a newer reading (real time) moved it
                continue
            # a reading of the controller's is a measurement of the belt (it feeds the belt
            # motion, with its time); a predicted one is not
            t_read = t_start if self.reader is not None else None
            pick = self.sorter.plan(self.q_free, encoder_now=enc, t_s=t_read)
            if pick is not None:
                pick = self.sorter.dispatch(pick, self.q_free, encoder_now=enc, t_s=t_read)
            if pick is None:
                return
            msg = self._target_msg(pick, t_start)
            self.link.send_target(msg, self.t, t_frame_wall=wall0)
            if wall0 is not None:       # this thread's CPU time, frame arrived → target handed over
                self.send_cpu_ms.append((time.thread_time() - self._cpu0) * 1e3)
            self.sent[msg["id"]] = msg
            self.picks[msg["id"]] = pick
            self._msg_of_lump[int(pick.target)] = msg["id"]
            self.counts["targets"] += 1
            self.log.write("target", **{k: msg[k] for k in ("id", "lump", "t_grasp_s", "encoder_grasp",
                                                            "class")})
            self._robot_after(pick, msg)

    def _probe_free(self, t_floor):
        """Simulated clock, readings from the controller: ask for a reading at the instant
        the last pick's grasp is done, before the next pick is planned from the modelled end
        of that pick; it tells when the controller's robot is really free. (The controller's
        clock follows the instants the sorter asks for and never runs back, so the earlier
        instant is asked for first.) In real time the readings come on their own."""
        if self.reader is None or self._rt is not None or self._controller_free_at() is not None:
            return
        t_p = max(t_floor, self._t_grasp_sent)
        if not math.isfinite(t_p) or t_p >= min(self.t_free, self.t + self.lookahead_s):
            return
        self._t_plan = t_p
        self.reader.at(t_p, self.sorter.counter_speed_mm_s or 0.0)

    def _adopt_free_at(self, t_floor) -> bool:
        """Plan from when the controller says its robot is free, once it has said so for the
        last pick sent (later than modelled: still busy; earlier: the pick took less than
        modelled); True when that moved the start of the next pick."""
        busy = self._controller_free_at()
        t_start = max(self.t_free, t_floor)
        if busy is None or abs(max(busy, t_floor) - t_start) <= 1e-4:
            return False
        self.counts["robot_busy" if busy > t_start else "robot_free_early"] += 1
        self.t_free = busy
        return True

    def _controller_free_at(self):
        """When the controller's robot is free (line clock) by its latest reading, once that
        reading tells of the last pick sent (free only after that pick's grasp); else None and
        the sorter's model of the robot holds (spec §12.5)."""
        busy = self.reader.free_at() if self.reader is not None else None
        if busy is None or busy <= self._t_grasp_sent:
            return None
        return busy

    def _target_msg(self, pick, t_start):
        v = self.sorter.belt_speed_mm_s
        t_g = t_start + pick.t_s
        x, y, h = pick.belt_mm
        exit_x = float(self.sorter.queues[pick.robot].exit_x([y], [h])[0]) - abs(v) * self.dwell_s
        t_dead = t_g + max(0.0, (exit_x - x) / v) if v > 1e-6 else t_g
        cls = int(pick.cls)
        self._next_id += 1
        return {"type": "target", "id": self._next_id, "lump": int(pick.target),
                "encoder_latch": int(pick.encoder_grasp), "x_belt": round(x, 3), "y_belt": round(y, 3),
                "height": round(h, 3),
                "class": self.class_names[cls] if 0 <= cls < len(self.class_names) else "",
                "encoder_grasp": int(pick.encoder_grasp), "t_grasp_s": round(t_g, 5),
                "cmd": [round(c, 4) for c in pick.command.cmd_mm],
                "encoder_deadline": self._encoder_at(t_dead), "t_deadline_s": round(t_dead, 5),
                "robot": int(pick.robot)}

    def _robot_after(self, pick, msg):
        """The modelled robot after the pick, as the line simulator's (:mod:`studies.line`):
        the dwell at the grasp, the move from the grasp joints to the bin, the release."""
        self._before_last = (msg["id"], self.t_free, list(self.q_free), self._t_grasp_sent)
        q = self.sorter.queues[pick.robot]
        self.q_free = list(self.q_bin)
        self._t_grasp_sent = msg["t_grasp_s"]
        self.t_free = msg["t_grasp_s"] + self.dwell_s + move_time_s(list(pick.joints_deg), self.q_bin,
                                                                   q.motion) + self.release_s + self.slack_s

    # --- outcomes, status ---------------------------------------------------------------
    def _collect(self):
        for out in self.link.outcomes():
            res = out["result"]
            pick = self.picks.pop(out["id"], None)
            if res == "refused":
                self._robot_not_busy_with(out["id"])
                if self._refusal_retried(out, pick):
                    res = "refused_retry"
            self.counts[res] = self.counts.get(res, 0) + 1
            if res == "refused":
                why = str(out.get("reason") or "no reason given")
                self.refusals[why] = self.refusals.get(why, 0) + 1
            self.log.write("outcome", **{k: out[k] for k in out if k != "type"})
            if self.drift is not None:
                self.drift.outcome(out, self.sent.get(out["id"]))
            if pick is not None and res in ("success", "miss"):
                self.sorter.report(pick, res == "success")

    def _refusal_retried(self, out, pick) -> bool:
        """A refusal the sorter can act on (``retry_after_s``, spec §12.1: not reachable yet,
        robot busy): the lump goes back to its robot's queue that much later, if it is still
        reachable then, and is planned again under a new id — at most
        ``MAX_REFUSAL_RETRIES`` times per lump (then the refusal is final). A final refusal
        is the controller's word: the lump is not planned again (exit 3)."""
        wait = messages.retry_after_s(out)
        if wait is None or pick is None:
            return False
        lump = int(pick.target)
        n = self.retries.get(lump, 0)
        if n >= MAX_REFUSAL_RETRIES:
            return False
        self.retries[lump] = n + 1
        why = str(out.get("reason") or "no reason given")
        self.refusals_retried[why] = self.refusals_retried.get(why, 0) + 1
        self._retry_due.append((self.t + wait, pick))
        return True

    def _amend(self):
        """Targets in flight the sorter amended (a slipping encoder: their count at the grasp
        is wrong, :meth:`runtime.pipeline.Sorter.amendments`) are cancelled and sent again
        under a new id, the same lump at the same grasp instant with the count and place known
        now; withdrawn ones (None) only cancelled, their lumps back in the queue while
        reachable. A target whose grasp is within ``AMEND_LEAD_S`` is left as it is (the
        controller may be grasping it: a cancel then comes too late, and the new target would
        send the robot to a lump already taken)."""
        for old, new in self.sorter.amendments():
            msg_id = self._msg_of_lump.get(int(old.target))
            if msg_id is None or msg_id not in self.picks or old.t_grasp_s - self.t < AMEND_LEAD_S:
                continue
            self.link.cancel(msg_id)
            self.picks.pop(msg_id)
            if new is None:
                self.counts["withdrawn"] += 1
                self.sorter.report(old, False, encoder_now=self.enc)
                continue
            self._next_id += 1
            msg = {**self.sent[msg_id], "id": self._next_id, "encoder_latch": int(new.encoder_grasp),
                   "encoder_grasp": int(new.encoder_grasp), "x_belt": round(new.belt_mm[0], 3),
                   "cmd": [round(c, 4) for c in new.command.cmd_mm]}
            self.link.send_target(msg, self.t)
            self.sent[msg["id"]], self.picks[msg["id"]] = msg, new
            self._msg_of_lump[int(new.target)] = msg["id"]
            self.counts["amended"] += 1
            self.log.write("amended", id=msg["id"], was=msg_id, lump=msg["lump"],
                           encoder_grasp=msg["encoder_grasp"])

    def _robot_not_busy_with(self, target_id):
        """A refused pick is not made: when it was the last one sent, the modelled robot is
        free from when it was free before it (else it stayed busy with a pick never made:
        the next lumps waited for it, and a lump refused "not reachable yet" passed)."""
        if self._before_last is not None and self._before_last[0] == target_id:
            _, self.t_free, self.q_free, self._t_grasp_sent = self._before_last
            self._before_last = None

    def _restore_refused(self):
        """Put the lumps whose refusal's wait is over back in their robots' queues (when still
        reachable: else they are lost as any that pass unpicked)."""
        due = [p for t, p in self._retry_due if t <= self.t]
        if due:
            self._retry_due = [(t, p) for t, p in self._retry_due if t > self.t]
            for pick in due:
                self.sorter.report(pick, False, encoder_now=self.enc)

    def status(self) -> dict:
        lat = np.asarray(getattr(self.link, "wire_latency_s", [])) * 1e3
        st = {"t_s": self.t, **self.counts, "queue": self.sorter.queue.size,
              "dropped": {k: n for k, n in self.sorter.dropped.items() if n},
              "link": self.link.status(),
              "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
              "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None,
              "latency_ms_max": float(lat.max()) if len(lat) else None,
              "send_cpu_ms_p50": float(np.percentile(self.send_cpu_ms, 50)) if self.send_cpu_ms else None,
              "send_cpu_ms_p99": float(np.percentile(self.send_cpu_ms, 99)) if self.send_cpu_ms else None,
              "wall_s": time.perf_counter() - self._wall_start if self._wall_start else None}
        if self.refusals:
            st["refusals"] = dict(self.refusals)
        if self.refusals_retried:
            st["refusals_retried"] = dict(self.refusals_retried)
        if self.reader is not None:
            st["encoder_readings"] = dict(self.reader.counts, offset_s=self.reader.offset_s(),
                                          failing=self.reader.failing())
            if hasattr(self.reader, "offset_bound_s"):
                st["encoder_readings"]["offset_bound_s"] = self.reader.offset_bound_s()
        if self.drift is not None:
            st["drift"] = self.drift.summary()
        return st

    def _status(self, force=False):
        now = time.monotonic()
        if not force and now - self._last_status < self.status_every_s:
            return
        self._last_status = now
        st = self.status()
        self.log.write("status", **st)
        if self.status_out is not None:
            lk = st["link"]
            t = "-" if st["t_s"] is None else f"{st['t_s']:.1f}"    # (before the first frame)
            self.status_out.write(
                f"t={t}s frames={st['frames']} targets={st['targets']} "
                f"success={st['success']} miss={st['miss']} expired={st['expired']} "
                f"queue={st['queue']} outbox={lk['outbox']} link={'up' if lk['connected'] else 'DOWN'}\n")
            self.status_out.flush()

    # --- the process --------------------------------------------------------------------
    def run(self, source, fps: float = 7.0, drain_timeout_s: float = 10.0) -> dict:
        self._wall_start = time.perf_counter()
        wall0 = t0 = None
        for fr in source:
            if self.stop.is_set():
                break
            if self.realtime:
                if wall0 is None:
                    wall0, t0 = time.monotonic(), fr[0]
                    self._rt = (wall0, t0)
                delay = (fr[0] - t0) - (time.monotonic() - wall0)
                if delay > 0 and self.stop.wait(delay):
                    break
            elif self.t is not None and not self.link.connected:
                # simulated clock with the link down: the line runs in real time meanwhile, as
                # the controller's does, so a fault lasts as long on both ends
                if self.stop.wait(max(0.0, fr[0] - self.t)):
                    break
            else:
                self._wait_for_link()
            self.frame(*fr)
        self.log.write("stopping", reason="signal" if self.stop.is_set() else "end of source")
        self._drain(fps, drain_timeout_s)
        self._status(force=True)
        st = self.status()
        self.log.write("summary", **st)
        self.log.close()
        return st

    def _wait_for_link(self, limit: int = 2, timeout_s: float = 5.0):
        """Simulated clock: do not outrun the link (a transport that queues, as OPC UA's, gets
        the frame's messages out before the next frame is read)."""
        t_end = time.monotonic() + timeout_s
        while self.link.backlog() > limit and self.link.connected and time.monotonic() < t_end:
            time.sleep(0.0002)

    def _drain(self, fps, timeout_s):
        """After the last frame: the line keeps moving (clock extrapolated at the belt speed);
        keep dispatching queued lumps while reachable, wait for every outcome."""
        if self.t is None:
            return
        dt = 1.0 / fps
        wall_end = None
        while True:
            # in real time the line clock is the wall's (a step ahead would run the controller's
            # clock, which follows the wall from the heartbeats, ahead of the sorter's)
            t_next = max(self.t, self._clock_now()) if self._rt is not None else self.t + dt
            self.enc = self._encoder_at(t_next)
            self.t = t_next
            tr = self.sorter.tracker
            if tr.last_encoder is not None:
                T_now = tr.T + float(self.tf.travel_mm(self.enc, tr.last_encoder))
                gone = self.sorter.queue.expire(T_now, self.sorter.belt_speed_mm_s or 0.0)
                self.counts["expired_in_queue"] += len(gone)
                if gone:
                    self.log.write("expired_in_queue", t_s=self.t, lumps=[int(i) for i in gone])
            self._restore_refused()
            self._dispatch()
            self.link.heartbeat(self.t, self.enc)
            self._collect()
            last = self.link.outbox.latest_deadline()
            if last is None and self.sorter.queue.size == 0 and not self._retry_due:
                return
            if last is None or self.t > last + 1.0:
                wall_end = wall_end or time.monotonic() + timeout_s
                if time.monotonic() > wall_end:
                    log.warning("drain: %d targets without outcome after %.0f s", len(self.link.outbox),
                                timeout_s)
                    return
            if self.realtime or (last is not None and self.t > last + 1.0):
                time.sleep(dt if self.realtime else 0.01)

