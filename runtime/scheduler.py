"""Which lump next: the best pick sequence over a short horizon (after Han, Feng and Yu, *Toward
Fast and Optimal Robotic Pick-and-Place on a Moving Conveyor*, 2019).

Most-urgent-first (the queue's default order) sends the robot to the lump closest to leaving
its workspace, which is often a long move to the downstream edge; on a saturated belt the robot
then has no time for the lumps it passes on the way. Here every pick is a *cycle* from the
robot's rest point (where it releases the lump, e.g. over its bin) to the intercept, the grasp
while following the lump for ``dwell_s``, and back, with times from the motion-time model
(:mod:`runtime.motion`). Over the ``horizon`` most urgent queued targets the scheduler finds the
set and order that completes the most picks (then: finishes first), each before its exit
deadline (the queue's workspace exit), by dynamic programming over subsets: after a pick the
robot is back at rest, so the state is the set picked and the earliest time it can be done,
``f(S) = min over j in S of finish(j, f(S − {j}))`` — exact because the robot may wait
(``finish`` is tabulated against the start time and made non-decreasing). The first
target of the best sequence is planned next (exactly, by the queue); the rest are planned again
at the next decision with fresh readings.

Cycle times come from a table per robot (belt x, y, height on a grid; numpy IK once), so a
decision costs a few vectorised steps: ≈ 0.3 ms for a horizon of 6 targets. The same dynamic
programme over all targets (≤ 12: 4,096 subsets) is the exact optimum the benchmarks compare
against (:func:`best_sequence`).
"""
from __future__ import annotations

import logging

import numpy as np

from runtime.motion import MotionLimits
from runtime.targeting import Q_EXIT, Q_H, Q_XI, Q_Y

log = logging.getLogger(__name__)

FIXED_POINT_STEPS = 4                       # intercept iterations on the table


def _move_times(q_from, q_to, limits: MotionLimits):
    """Vectorised :func:`runtime.motion.move_time_s` (rows of joints, deg)."""
    d = np.abs(np.asarray(q_to) - np.asarray(q_from))
    v, a = limits.v_max_deg_s, limits.a_max_deg_s2
    t = np.where(d * a >= v * v, d / v + v / a, 2.0 * np.sqrt(d / a))
    return t.max(-1) + limits.settle_s


class CycleTable:
    """Move times rest → belt point and belt point → rest for one robot (its target queue's
    transform and calibrated Delta), on a grid of belt x, y, height; inf where unreachable."""

    def __init__(self, queue, rest_tcp_mm, x_mm=(-1500.0, 1500.0, 10.0), y_mm=(-600.0, 1000.0, 25.0),
                 h_mm=(0.0, 300.0, 50.0)):
        robot = queue.gate.cal.robot
        self.limits = queue.motion
        self.axes = [np.arange(lo, hi + 0.5 * st, st) for lo, hi, st in (x_mm, y_mm, h_mm)]
        self.origin = np.array([a[0] for a in self.axes])
        self.step = np.array([x_mm[2], y_mm[2], h_mm[2]])
        self.shape = np.array([len(a) for a in self.axes])
        X, Y, H = np.meshgrid(*self.axes, indexing="ij")
        belt = np.stack([X.ravel(), Y.ravel(), H.ravel()], -1)
        p = belt @ queue.tf.R_cr.T + queue.tf.t_cr
        q = robot.ik(p)
        ok = robot.within_limits(q, queue.gate.limits.joint_margin_deg)
        q_rest = robot.ik(np.asarray(rest_tcp_mm, float))
        go = np.full(len(p), np.inf)
        go[ok] = _move_times(q_rest[None, :], q[ok], self.limits)
        self.go = go.reshape(X.shape)           # symmetric model: back = go
        self.go_flat = go
        self.latency = self.limits.latency_s

    def lookup(self, x, y, h):
        """Move time (s) between rest and belt points (arrays); inf outside the grid/reach
        (nearest grid node; one flat index, no temporaries of shape (…, 3))."""
        flat = np.zeros(np.shape(x), dtype=np.int64)
        inside = np.ones(np.shape(x), dtype=bool)
        for axis, c in enumerate((x, y, h)):
            with np.errstate(invalid="ignore"):
                k = np.rint((c - self.origin[axis]) / self.step[axis])
            inside &= (k >= 0) & (k < self.shape[axis])          # NaN/inf fail both
            flat = flat * self.shape[axis] + np.where(inside, k, 0).astype(np.int64)
        return np.where(inside, self.go_flat[flat], np.inf)


class CycleModel:
    """Finish times of pick cycles for a set of targets seen at travel ``T`` and speed ``v``:
    belt x now ``x``, y, h, exit x; ``dwell_s`` following, ``release_s`` at rest.

    Each target's finish time is tabulated once against the start time (a grid of ``step_s``
    up to ``span_s``) and made non-decreasing from the right (the robot may wait: starting
    later never helps), so the dynamic programme only looks numbers up."""

    def __init__(self, table: CycleTable, x, y, h, exit_x, v, dwell_s, release_s,
                 span_s: float = 6.0, step_s: float = 0.02):
        self.x, self.exit = np.asarray(x, float), np.asarray(exit_x, float)
        self.step = float(step_s)
        s = np.arange(0.0, span_s + 0.5 * step_s, step_s)[None, :]
        x, y, h = (np.asarray(a, float)[:, None] for a in (x, y, h))
        ex = self.exit[:, None]
        v = float(v)
        with np.errstate(invalid="ignore"):
            shape = (len(x), s.shape[1])
            yy, hh = np.broadcast_to(y, shape), np.broadcast_to(h, shape)
            tau = table.lookup(np.broadcast_to(x + v * s, shape), yy, hh) + table.latency
            for _ in range(FIXED_POINT_STEPS):
                t_at = s + np.where(np.isfinite(tau), tau, 0.0)
                tau = table.lookup(x + v * t_at, yy, hh) + table.latency
            end = x + v * (s + tau + dwell_s)
            fin = s + tau + dwell_s + table.lookup(end, yy, hh) + release_s
            fin = np.where(np.isfinite(fin) & (end <= ex), fin, np.inf)
        # waiting allowed: the best finish from any later start
        self.grid = np.minimum.accumulate(fin[:, ::-1], axis=1)[:, ::-1]

    def subset(self, rows, t0_s: float = 0.0) -> CycleModel:
        """The model of targets ``rows`` with the clock started ``t0_s`` later (finish times
        then count from ``t0_s``)."""
        sub = object.__new__(CycleModel)
        k = min(int(np.ceil(t0_s / self.step - 1e-9)), self.grid.shape[1] - 1)
        sub.x, sub.exit, sub.step = self.x[rows], self.exit[rows], self.step
        sub.grid = self.grid[rows, k:] - k * self.step
        return sub

    def finish(self, j, start):
        """Earliest finish (s from now) of the cycles of targets ``j`` started at ``start``
        (arrays of equal shape; the start rounded up to the grid); inf when impossible."""
        idx = np.ceil(np.asarray(start) / self.step - 1e-9).astype(np.int64)
        inside = idx < self.grid.shape[1]
        out = self.grid[j, np.minimum(idx, self.grid.shape[1] - 1)]
        return np.where(inside, out, np.inf)


def best_sequence(model: CycleModel, n: int):
    """Exact best (most picks, then earliest finish) set and order of the first ``n`` targets
    of ``model`` from a robot at rest now: dynamic programming over the 2**n subsets. Returns
    (order: target indices in pick order, finish time s)."""
    size = 1 << n
    f = np.full(size, np.inf)
    last = np.full(size, -1, dtype=np.int64)
    f[0] = 0.0
    subsets = np.arange(size)
    pop = np.array([bin(s).count("1") for s in range(size)])
    for k in range(1, n + 1):
        S = subsets[pop == k]
        js = np.arange(n)
        SS, JJ = np.meshgrid(S, js, indexing="ij")
        has = (SS >> JJ) & 1 == 1
        SS, JJ = SS[has], JJ[has]
        prev = SS & ~(1 << JJ)
        start = f[prev]
        fin = np.full(len(SS), np.inf)
        ok = np.isfinite(start)
        if ok.any():
            fin[ok] = model.finish(JJ[ok], start[ok])
        order = np.lexsort((fin, SS))             # per subset, the smallest finish first
        first = np.ones(len(order), dtype=bool)
        first[1:] = SS[order][1:] != SS[order][:-1]
        pick = order[first]
        f[SS[pick]] = fin[pick]
        last[SS[pick]] = JJ[pick]
        if not np.isfinite(f[S]).any():
            break
    done = np.isfinite(f)
    most = pop[done].max()
    cands = subsets[done & (pop == most)]
    s = int(cands[np.argmin(f[cands])])
    finish = float(f[s])
    seq = []
    while s:
        j = int(last[s])
        seq.append(j)
        s &= ~(1 << j)
    return seq[::-1], finish


def greedy_sequence(model: CycleModel, n: int):
    """Most urgent first (the queue's default) on the same model: (order, finish)."""
    t, seq = 0.0, []
    urgency = np.argsort(model.exit[:n] - model.x[:n], kind="stable")
    remaining = list(urgency)
    while remaining:
        fin = model.finish(np.asarray(remaining), np.full(len(remaining), t))
        ok = np.isfinite(fin)
        if not ok.any():
            break
        k = int(np.nonzero(ok)[0][0])             # the most urgent one still possible
        seq.append(int(remaining.pop(k)))
        t = float(fin[k])
        remaining = [r for r in remaining if np.isfinite(model.finish(np.array([r]), np.array([t])))[0]]
    return seq, t


class HorizonScheduler:
    """The order in which :meth:`runtime.targeting.TargetQueue.plan` tries the queued targets:
    the first pick of the best sequence over the ``horizon`` most urgent ones, then the rest by
    urgency. ``rest_tcp_mm``: where each cycle starts and ends (robot frame); ``release_s``."""

    def __init__(self, rest_tcp_mm=(0.0, -300.0, -800.0), release_s: float = 0.05, horizon: int = 6):
        self.rest = tuple(float(c) for c in rest_tcp_mm)
        self.release_s, self.horizon = float(release_s), int(horizon)
        self._tables: dict = {}

    def prepare(self, queue) -> CycleTable:
        """The cycle-time table of ``queue``'s robot (built once)."""
        table = self._tables.get(id(queue))
        if table is None:
            table = self._tables[id(queue)] = CycleTable(queue, self.rest)
        return table

    def model(self, queue, T_mm: float, v: float, rows):
        table = self.prepare(queue)
        Q = queue.Q[rows]
        return CycleModel(table, Q[:, Q_XI] + T_mm, Q[:, Q_Y], Q[:, Q_H] + queue.grasp_offset_mm,
                          Q[:, Q_EXIT], v, queue.dwell_s, self.release_s)

    def order(self, queue, T_mm: float, v: float):
        """Queue rows to try, best first (an empty list when the queue is empty)."""
        if not queue.size:
            return []
        urgent = queue.urgency_order(T_mm)
        Q = queue.Q[urgent]
        alive = Q[:, Q_XI] + T_mm <= Q[:, Q_EXIT]
        rows = urgent[alive][: self.horizon]
        if len(rows) < 2:
            return list(urgent)
        seq, _ = best_sequence(self.model(queue, T_mm, v, rows), len(rows))
        if not seq:
            return list(urgent)
        first = int(rows[seq[0]])
        return [first] + [int(r) for r in urgent if r != first]
