"""The sorting line simulated: a replayed stream, the runtime, N virtual Deltas and their grippers.

Each robot k sits ``spacing_mm``·k downstream of robot 0 on the same belt, under the same camera,
with its own Delta (mm-level deviations of its own, seed k) and its own calibration (here the
truth, so what is measured is the runtime, not the calibration). The runtime
(:class:`runtime.pipeline.Sorter` with one target queue per robot) plans and dispatches picks;
a robot is busy from the dispatch until it has grasped, carried the lump to its bin beside the
belt and released it (times from the motion-time model, :mod:`runtime.motion`).

**The gripper** succeeds when the TCP at the grasp instant is within ``tolerance_mm`` (default
15 mm) of the lump's *true* top centre (docs/spec.md §10), and the lump is still on the belt.
Where the TCP is depends on the controller (docs/spec.md §10, the two pick forms):

* ``tracking`` (form A): the controller follows the belt with its own encoder, as controller-sim
  does (docs/spec.md §12.3): at the grasp instant it goes to the pick's command moved along the
  belt direction by the *true* encoder travel since the pick's ``encoder_grasp``;
* ``ptp`` (form B): the controller goes to the pick's command.

Either way the real TCP is the true Delta's FK of the nominal IK of the command (the joints the
controller commands), and the robot waits at its bin with the nominal IK of the bin command —
the robot the link's controller drives, so that the line simulator is its reference.

Truth comes from the stream's simulator: the lumps' true top centres (``truth.csv``) and the
belt's true travel against time (``belt.csv``). Encoder readings the robots take have
``jitter_counts`` of latch jitter (default the stream's; 0 = a controller's own encoder, as
controller-sim's: the reference of ``studies.bench.line_processes --compare``).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from calib.errors import InputError
from kinematics.belt import encoder_delta
from runtime.motion import BIN_ROBOT_MM, move_time_s

RETRY_S = 0.02                           # after a cancelled dispatch the robot tries again


@dataclass
class LineConfig:
    robots: int = 1
    spacing_mm: float = 1200.0
    tolerance_mm: float = 15.0
    controller: str = "tracking"        # "tracking" (form A) or "ptp" (form B)
    scheduler: str = "urgent"           # "urgent" (most urgent first) or "horizon"
    horizon: int = 6                    # targets the horizon scheduler optimises over
    pick_classes: tuple = (1,)          # class codes to pick (1 = gangue)
    release_s: float = 0.05
    jitter_counts: float = 10.0
    seed: int = 0


@dataclass
class Truth:
    """The simulator's truth: lumps at reference readings, and the belt against time."""

    x_ref: np.ndarray
    y: np.ndarray
    h: np.ndarray
    cls: np.ndarray
    enc_ref: np.ndarray
    t_s: np.ndarray
    travel_mm: np.ndarray
    enc0: int                       # raw reading at travel 0
    f: float
    bits: int = 32
    seen_travel: np.ndarray | None = None   # per lump: the belt's travel when it was seen (NaN)
    lost_counts: np.ndarray | None = None   # per belt row: counts a slipping wheel lost (None: 0)

    def belt_count_at(self, t: float) -> int:
        """The belt's position at time ``t`` as the raw reading of an encoder that does not
        slip (linear in the belt's fine travel grid): what ``truth.csv``'s readings are."""
        s = float(np.interp(t, self.t_s, self.travel_mm))
        return (self.enc0 + int(round(s / self.f))) % (1 << self.bits)

    def encoder_at(self, t: float) -> int:
        """The encoder's true raw reading at time ``t``: the belt's count, less what a slipping
        wheel lost (what the robots and the controller's conveyor tracking read)."""
        return (self.belt_count_at(t) - self.lost_at(t)) % (1 << self.bits)

    def lost_at(self, t):
        """Counts the encoder's wheel lost by time(s) ``t`` (0 without a slip)."""
        if self.lost_counts is None:
            return 0 if np.ndim(t) == 0 else np.zeros(np.shape(t), np.int64)
        lost = np.round(np.interp(t, self.t_s, self.lost_counts))
        return int(lost) if np.ndim(t) == 0 else lost.astype(np.int64)

    def travel_at(self, t: float) -> float:
        return float(np.interp(t, self.t_s, self.travel_mm))

    def lump_belt(self, lump: int, encoder: int, travel_mm: float | None = None):
        """True top centre (x, y, h) of ``lump`` in robot 0's belt frame at reading ``encoder``
        (the belt's ``travel_mm`` then). The counter's difference to the lump's reference
        reading is taken whole, not modulo its range, when the travel since the lump was seen
        (``seen_travel``) tells how many turns lie between: a 16-bit counter at 0.05 mm/count
        wraps every 3.3 m, its half range (1.6 m) is shorter than camera to robot (before, the
        judge put such lumps 3.3 m off and called good picks misses: 11 of 96)."""
        d = encoder_delta(int(encoder), int(self.enc_ref[lump]), self.bits)
        seen = np.nan if self.seen_travel is None else float(self.seen_travel[lump])
        if travel_mm is not None and np.isfinite(seen):
            turn = (1 << self.bits)
            d += turn * round(((travel_mm - seen) / self.f - d) / turn)
        return (float(self.x_ref[lump]) + self.f * float(d), float(self.y[lump]), float(self.h[lump]))


def truth_of(sim) -> Truth:
    t, b, cal = sim["truth"], sim["belt"], sim["cal"]
    f = float(cal.encoder_scale_mm_per_count)
    lost = b.get("lost_mm")
    lost = None if lost is None or not np.any(lost) else np.round(lost / f)
    return Truth(t["x_belt"], t["y_belt"], t["height_mm"], t["class"], t["encoder"], b["t_s"],
                 b["travel_mm"], int(b["encoder_start"]), f, int(cal.encoder_bits),
                 lost_counts=lost)


def read_truth(truth_csv, belt_csv, cal) -> Truth:
    """:class:`Truth` from ``truth.csv`` and ``belt.csv`` of ``sortcal simulate-stream``, each
    cell checked (:class:`calib.errors.InputError` naming the file, row and column)."""
    from runtime.options import belt_columns
    from studies.line_truth import read_lumps
    bits, signed = int(cal.encoder_bits), bool(cal.encoder_signed)
    lumps = read_lumps(str(truth_csv), bits, signed)
    belt = belt_columns(str(belt_csv), bits, signed, need_travel=True)
    x, y, h = (np.array(lumps[c], float) for c in ("x_belt", "y_belt", "height_mm"))
    cls = np.array([1 if c == "gangue" else 0 for c in lumps["class"]])
    t_s, travel = np.array(belt["t_s"], float), np.array(belt["travel_mm"], float)
    f = float(cal.encoder_scale_mm_per_count)
    _travel_not_metres(belt, travel, f, bits, str(belt_csv))
    enc0 = (belt["encoder"][0] - int(round(travel[0] / f))) % (1 << bits)
    # a slipping wheel: the rows' readings fall behind the belt's travel (belt.csv, spec §10.6)
    ideal = (enc0 + np.round(travel / f).astype(np.int64)) % (1 << bits)
    lost = encoder_delta(ideal, np.array(belt["encoder"], np.int64), bits)
    return Truth(x, y, h, cls, np.array(lumps["encoder"], np.int64), t_s, travel, enc0, f, bits,
                 lost_counts=lost.astype(float) if np.any(lost) else None)


TRAVEL_METRES_RATIO = 100.0     # a count this many times the travel: the travel is in metres
TRAVEL_METRES_MIN_MM = 100.0    # … judged once the count has moved this far


def _travel_not_metres(belt: dict, travel, f: float, bits: int, path: str) -> None:
    """``travel_mm`` written in metres: the count's travel (readings × the calibration's
    scale) about 1000× the column's. A slipping wheel counts less than the belt moves, never
    more, so a count far ahead of the travel is no slip: refused naming the row where the two
    are furthest apart (before: read as a wheel that lost almost all of its count)."""
    enc = np.array(belt["encoder"], np.int64)
    counted = np.abs(np.cumsum(np.concatenate([[0], encoder_delta(enc[1:], enc[:-1], bits)])) * f)
    moved = np.abs(travel - travel[0])
    k = int(np.argmax(counted - TRAVEL_METRES_RATIO * moved))
    if counted[k] >= TRAVEL_METRES_MIN_MM and counted[k] > TRAVEL_METRES_RATIO * moved[k]:
        raise InputError(f"the belt moved {counted[k]:.0f} mm by its encoder (the readings × "
                         f"{f:g} mm/count) but {moved[k]:.4g} by travel_mm: is the column in "
                         "metres? sortcal files use millimetres", source=path,
                         row=int(belt["row"][k]), field="travel_mm")


def robot_calibration(cal0, k: int, spacing_mm: float, seed: int = 0):
    """Robot k's true calibration: robot 0's cell moved ``k·spacing_mm`` downstream along the
    belt (its belt frame's origin moves with it), with a Delta of its own (k = 0: ``cal0``)."""
    if k == 0:
        return cal0
    from studies.stream import truth_calibration
    c = copy.copy(cal0)
    shift = np.eye(4)
    shift[0, 3] = -k * spacing_mm              # P_Ck = P_C0 − (kD, 0, 0)
    c.camera_to_belt = shift @ np.asarray(cal0.camera_to_belt, float)
    c.calibrated = truth_calibration(seed + 1000 * k).calibrated
    return c


@dataclass
class RobotState:
    index: int
    cal: object
    ik: object
    fk: object
    shift_mm: float
    q_deg: list
    t_free: float = 0.0
    picks: int = 0


@dataclass
class LineResult:
    picks: list = field(default_factory=list)         # (Pick, outcome) in dispatch order
    lump_of_pick: list = field(default_factory=list)  # the true lump each pick went for (−1)
    already_picked: int = 0
    outside_workspace: int = 0      # planned intercept outside the real robot's workspace
    lump_left_workspace: int = 0    # the lump was elsewhere at the grasp (belt changed course)
    errors_mm: list = field(default_factory=list)
    duration_s: float = 0.0
    sorter: object = None
    replay: dict = field(default_factory=dict)
    plan_ms: list = field(default_factory=list)
    error_of_pick: dict = field(default_factory=dict)   # index in ``picks`` → error (mm)
    amended: int = 0                # picks in flight the sorter amended (a slipping encoder)
    withdrawn: int = 0              # … and withdrew

    def outcomes(self) -> dict:
        out = {"success": 0, "miss": 0, "cancelled": 0}
        for _, o in self.picks:
            out[o] += 1
        return out


class Line:
    """Drives the robots between frames (``on_frame`` of :func:`runtime.replay.replay`)."""

    def __init__(self, cal, truth: Truth, cfg: LineConfig, lump_of_target):
        from runtime.pipeline import Sorter
        from runtime.safety import ScalarFK
        from runtime.motion import ScalarIK
        self.cfg, self.truth = cfg, truth
        self.rng = np.random.default_rng(cfg.seed + 17)
        cals = [robot_calibration(cal, k, cfg.spacing_mm, cfg.seed) for k in range(cfg.robots)]
        if cfg.scheduler not in ("urgent", "horizon"):
            raise ValueError("scheduler must be 'urgent' or 'horizon'")
        scheduler = None
        if cfg.scheduler == "horizon":
            from runtime.scheduler import HorizonScheduler
            scheduler = HorizonScheduler(BIN_ROBOT_MM, cfg.release_s, cfg.horizon)
        self.sorter = Sorter(cal, pick_classes=list(cfg.pick_classes), record=True, robots=cals[1:],
                             scheduler=scheduler)
        self.robots = []
        self.nominal_ik = [ScalarIK(c.nominal) for c in cals]
        for k, c in enumerate(cals):
            # the bin is a command: the joints are the controller's (nominal) IK of it
            bin_q = self.nominal_ik[k](*BIN_ROBOT_MM)
            self.robots.append(RobotState(k, c, ScalarIK(c.robot), ScalarFK(c.robot),
                                          k * cfg.spacing_mm, list(bin_q)))
        self.lump_of_target = lump_of_target
        self.picked_lumps: set = set()
        self.pending: list = []         # [index in result.picks, robot, pick] until the grasp
        self.result = LineResult(sorter=self.sorter)

    def reading(self, t: float) -> int:
        e = self.truth.encoder_at(t) + int(round(self.rng.normal(0, self.cfg.jitter_counts)))
        return e % (1 << self.truth.bits)

    def on_frame(self, k, t_s, encoder, t_next):
        if t_s is None:
            return
        self._amend()
        self.settle(t_next)
        for robot in self.robots:
            t = max(robot.t_free, t_s)
            while t < t_next:
                if not self._cycle(robot, t):
                    break
                t = robot.t_free

    def _cycle(self, robot: RobotState, t: float) -> bool:
        """One pick of ``robot`` starting at ``t``; False when there was nothing to pick."""
        import time
        enc = self.reading(t)
        t0 = time.perf_counter()
        pick = self.sorter.plan(robot.q_deg, enc, t, robot=robot.index)
        self.result.plan_ms.append((time.perf_counter() - t0) * 1e3)
        if pick is None:
            return False
        sent = self.sorter.dispatch(pick, robot.q_deg, self.reading(t), t)
        if sent is None:
            self.result.picks.append((pick, "cancelled"))
            self.result.lump_of_pick.append(self.lump_of_target(pick.target))
            robot.t_free = t + RETRY_S         # try again a little later, not in a loop
            return True
        self._execute(robot, sent)
        return True

    def _execute(self, robot: RobotState, pick) -> None:
        """The robot takes the pick: busy until it has grasped, carried the lump to its bin and
        released it; the grasp is judged when its instant has come (:meth:`settle`), with the
        pick as the sorter last amended it (:meth:`runtime.pipeline.Sorter.amendments`)."""
        lump = self.lump_of_target(pick.target)
        _, joints = self._tcp_at_grasp(robot, pick, self.truth.encoder_at(pick.t_grasp_s))
        # grasp (follow the lump), carry to the bin, release
        q_grasp = joints if joints is not None else list(pick.joints_deg)
        q_bin = self.nominal_ik[robot.index](*BIN_ROBOT_MM)
        limits = self.sorter.queues[robot.index].motion
        t_end = pick.t_grasp_s + self.sorter.queues[robot.index].dwell_s \
            + move_time_s(q_grasp, q_bin, limits) + self.cfg.release_s
        robot.q_deg, robot.t_free = list(q_bin), t_end
        robot.picks += 1
        # the reading the outcome is reported with (drawn now: the readings' noise in order)
        self.pending.append([len(self.result.picks), robot, pick, self.reading(t_end)])
        self.result.picks.append((pick, None))
        self.result.lump_of_pick.append(lump)

    def _amend(self) -> None:
        """The sorter's amendments of picks in flight reach the controller before their grasp
        (they are sent with the frame): the grasp uses the amended pick; a withdrawn one is not
        made (``cancelled``; its lump back in the queue while reachable)."""
        amendments = getattr(self.sorter, "amendments", None)   # (None: an earlier round's
        for old, new in amendments() if amendments else ():     # runtime, benchmarked)
            for entry in self.pending:
                if entry[2].target == old.target:
                    if new is None:
                        self.pending.remove(entry)
                        self.result.picks[entry[0]] = (old, "cancelled")
                        self.result.withdrawn += 1
                        self.sorter.report(old, False, entry[3])
                    else:
                        entry[2] = new
                        self.result.amended += 1
                    break

    def settle(self, t_until: float = math.inf) -> None:
        """Judge the grasps due before ``t_until`` (no amendment can reach them any more)."""
        due = [e for e in self.pending if e[2].t_grasp_s <= t_until]
        for entry in due:
            self.pending.remove(entry)
            self._judge(*entry)

    def _judge(self, index: int, robot: RobotState, pick, report_reading: int) -> None:
        lump = self.result.lump_of_pick[index]
        t_g = pick.t_grasp_s
        enc_g = self.truth.encoder_at(t_g)            # what the controller's tracking reads
        tcp, _ = self._tcp_at_grasp(robot, pick, enc_g)
        ok = False
        if lump >= 0:
            if lump in self.picked_lumps:
                self.result.already_picked += 1
            xb, yb, hb = self.truth.lump_belt(lump, self.truth.belt_count_at(t_g),
                                              self.truth.travel_at(t_g))
            true_r = robot.cal.belt_to_robot @ np.array([xb - robot.shift_mm, yb, hb, 1.0])
            if not bool(robot.cal.robot.reachable(true_r[None, :3])[0]):
                self.result.lump_left_workspace += 1
            if tcp is not None:
                err = float(np.linalg.norm(np.asarray(tcp) - true_r[:3]))
                self.result.errors_mm.append(err)
                self.result.error_of_pick[index] = err
                ok = err <= self.cfg.tolerance_mm and lump not in self.picked_lumps
        if not bool(robot.cal.robot.reachable(np.asarray(pick.command.target_mm)[None, :])[0]):
            self.result.outside_workspace += 1
        if ok:
            self.picked_lumps.add(lump)
        self.result.picks[index] = (pick, "success" if ok else "miss")
        self.sorter.report(pick, ok, report_reading)

    def _tcp_at_grasp(self, robot: RobotState, pick, enc_g):
        """(TCP of the real robot at the grasp instant, its calibrated joints) or (None, None)
        when the controller cannot go there."""
        cmd = pick.command.cmd_mm
        if self.cfg.controller != "ptp":
            # the controller's conveyor tracking (docs/spec.md §12.3, as controller-sim's): the
            # command moved along the belt direction it was given by the travel its own encoder
            # counts since the planned grasp reading
            f = float(robot.cal.encoder_scale_mm_per_count)
            d = encoder_delta(int(enc_g), int(pick.encoder_grasp), self.truth.bits)
            belt_dir = np.asarray(robot.cal.belt_to_robot, float)[:3, 0]
            cmd = [float(c) + f * float(d) * float(b) for c, b in zip(cmd, belt_dir, strict=True)]
        q = self.nominal_ik[robot.index](*cmd)
        if q is None:
            return None, None
        return robot.fk(q), robot.ik(*robot.fk(q))


def run_line(cal, stream: dict, truth: Truth, cfg: LineConfig | None = None) -> LineResult:
    """Replay ``stream`` (a parsed STREAM with ``t_s`` and ``truth_id``) through the runtime and
    the line of ``cfg.robots`` virtual Deltas; returns the picks and their judgement."""
    from runtime.replay import replay
    cfg = cfg or LineConfig()
    tid = stream.get("truth_id")
    line_ref = {}

    def lump_of_target(target: int) -> int:
        keys = line_ref["line"].sorter.tracker.members.get(int(target), [])
        if tid is None or not keys:
            return -1
        vals, cnt = np.unique(tid[np.asarray(keys)], return_counts=True)
        lump = int(vals[np.argmax(cnt)])
        return lump if 0 <= lump < len(truth.x_ref) else -1   # a label the truth does not know

    if tid is not None:
        truth = copy.copy(truth)
        truth.seen_travel = seen_travel(stream, truth)
    line = Line(cal, truth, cfg, lump_of_target)
    line_ref["line"] = line
    times = stream["t_s"]
    dt = float(np.median(np.diff(times))) if len(times) > 1 else 0.0

    def on_frame(k, t_s, encoder):
        t_next = times[k + 1] if k + 1 < len(times) else t_s + dt
        line.on_frame(k, t_s, encoder, t_next)

    rep = replay(cal, stream, sorter=line.sorter, record=True, on_frame=on_frame)
    line.settle()
    line.result.replay = rep
    line.result.duration_s = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    return line.result


def seen_travel(stream: dict, truth: Truth) -> np.ndarray:
    """Per lump of ``truth``, the belt's true travel at the first frame that saw it (NaN when
    none did): where the lump was is then known to within the camera's view."""
    out = np.full(len(truth.x_ref), np.nan)
    tid = np.asarray(stream["truth_id"])
    frame_of = np.searchsorted(stream["starts"], np.arange(len(tid)), side="right") - 1
    ok = (tid >= 0) & (tid < len(out))
    lumps, first = np.unique(tid[ok], return_index=True)
    t = np.asarray(stream["t_s"], float)[frame_of[ok][first]]
    out[lumps] = np.interp(t, truth.t_s, truth.travel_mm)
    return out


def summary(result: LineResult, truth: Truth, stream: dict, pick_classes=(1,)) -> dict:
    """The figures of docs/bench-runtime.md for one line run."""
    from studies.stream import evaluate_members
    s = result.sorter
    tid = stream.get("truth_id")
    if tid is not None:                  # labels the truth does not know count as spurious
        tid = np.where((tid >= 0) & (tid < len(truth.x_ref)), tid, -1)
    members = {t: [int(tid[j]) for j in keys] for t, keys in s.tracker.members.items()
               if t in {r[0] for r in result.replay["targets"]}}
    seen = np.unique(tid[tid >= 0]) if tid is not None else None
    ev = evaluate_members(members, len(truth.x_ref), seen)
    out = result.outcomes()
    dispatched = out["success"] + out["miss"]
    gangue_seen = [i for i in (seen if seen is not None else []) if truth.cls[i] in pick_classes]
    picked = {lump for (p, o), lump in zip(result.picks, result.lump_of_pick, strict=True)
              if o == "success"}
    err = np.asarray(result.errors_mm) if result.errors_mm else np.zeros(1)
    hours = result.duration_s / 3600.0
    return {"lumps_seen": ev["lumps"], "targets": ev["targets"], "duplicate_targets": ev["duplicates"],
            "lost_lumps": ev["misses"], "dispatched": dispatched, "success": out["success"],
            "miss": out["miss"], "cancelled": out["cancelled"],
            "success_rate": out["success"] / dispatched if dispatched else math.nan,
            "already_picked": result.already_picked, "outside_workspace": result.outside_workspace,
            "lump_left_workspace": result.lump_left_workspace,
            "pick_class_lumps_seen": len(gangue_seen), "picked_lumps": len(picked),
            "picked_per_hour": len(picked) / hours if hours else math.nan,
            "err_p50_mm": float(np.median(err)), "err_p99_mm": float(np.percentile(err, 99)),
            "plan_ms_p50": float(np.median(result.plan_ms)) if result.plan_ms else math.nan,
            "plan_ms_p99": float(np.percentile(result.plan_ms, 99)) if result.plan_ms else math.nan,
            "fast_frames": s.fast["frames"], "fps_needed": s.fast["fps_needed"],
            "glitches": s.dropped.get("glitch", 0), "duration_s": result.duration_s}
