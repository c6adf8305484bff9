"""Grasp targeting: the target queue (the paper's "information database") and pick planning.

A target is a confirmed lump of a class to pick, kept in *material* coordinates
(ξ = x_belt − travel, y_belt, height; mm) so that its belt position at any later moment is
``ξ + T`` with T the tracker's cumulative travel. The queue

* refreshes positions from the tracker's fused estimates (more sightings, better position);
* expires a target when the belt has carried it past the last point where the robot can still
  meet it and follow it through the grasp (``exit_x`` below);
* plans a pick: most urgent target first, intercept from the motion-time model, reachability,
  joint limits and the configured box checked at the intercept *and* at the end of the grasp,
  command from :class:`runtime.safety.SafetyGate` (the only source of commands);
* holds every target at most once, as a hard property: :meth:`TargetQueue.take` removes a
  target when its pick is dispatched (it is then *in flight*), :meth:`TargetQueue.report` ends it
  on a success and puts it back only on a reported miss while the lump is still reachable;
  an id once dispatched is never queued again by a later confirmation or refresh.

``exit_x(y, h)``: the largest belt x (mm) at which the point (x, y, h) of the belt frame is still
reachable, from a table computed once per calibration (bisection on the calibrated IK, on a grid
of y and h; the table takes the smaller neighbour so it never overstates the workspace).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from runtime.motion import Intercept, MotionLimits, ScalarIK, solve_intercept
from runtime.safety import SafeCommand, SafetyGate

log = logging.getLogger(__name__)

Q_ID, Q_XI, Q_Y, Q_H, Q_CLS, Q_EXIT = range(6)


@dataclass
class PlannedPick:
    """A pick the queue planned (not yet dispatched): target id, the intercept (``t_s`` after
    now), the safe command there, and the lump's belt position (mm) at the intercept."""

    target: int
    intercept: Intercept
    command: SafeCommand
    belt_mm: tuple
    cls: int
    travel_mm: float          # belt travel from now to the intercept

    @property
    def t_s(self) -> float:
        return self.intercept.t_s


def workspace_exit_table(transform, gate: SafetyGate, y_mm, h_mm, x_range_mm=(-1500.0, 1500.0),
                         margin_deg: float = 2.0, iters: int = 36):
    """(len(y), len(h)) table of the largest belt x reachable at belt (y, h); NaN where none of
    the line is reachable. Vectorised bisection between the best reachable point on a coarse
    scan and the end of the range."""
    robot = gate.cal.robot
    Y, Hh = np.meshgrid(np.asarray(y_mm, float), np.asarray(h_mm, float), indexing="ij")
    xs = np.linspace(x_range_mm[0], x_range_mm[1], 121)
    pts = np.stack(np.broadcast_arrays(xs[None, None, :], Y[..., None], Hh[..., None]), -1)
    ok = robot.reachable(transform.belt_to_robot(pts.reshape(-1, 3)), margin_deg).reshape(pts.shape[:3])
    any_ok = ok.any(-1)
    last = np.where(any_ok, ok.shape[-1] - 1 - np.argmax(ok[..., ::-1], -1), 0)
    lo = xs[last]
    hi = np.minimum(xs[np.minimum(last + 1, len(xs) - 1)], x_range_mm[1])
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        p = np.stack([mid.ravel(), Y.ravel(), Hh.ravel()], -1)
        r = robot.reachable(transform.belt_to_robot(p), margin_deg).reshape(mid.shape)
        lo = np.where(r, mid, lo)
        hi = np.where(r, hi, mid)
    return np.where(any_ok, lo, np.nan)


class TargetQueue:
    """The robot's target database. ``pick_classes``: class codes to pick (None = all)."""

    def __init__(self, transform, gate: SafetyGate, motion: MotionLimits | None = None,
                 pick_classes=None, dwell_s: float = 0.15, grasp_offset_mm: float = 0.0,
                 y_grid_mm=None, h_grid_mm=None, max_tries: int = 4):
        self.tf, self.gate = transform, gate
        self.motion = motion or MotionLimits()
        self.pick_classes = None if pick_classes is None else np.asarray(sorted(pick_classes))
        self.dwell_s = float(dwell_s)
        self.grasp_offset_mm = float(grasp_offset_mm)
        self.max_tries = int(max_tries)
        self.ik = ScalarIK(gate.cal.robot)
        self.belt_dir = tuple(float(v) for v in transform.x_belt_in_robot)
        self._R_rows = transform.R_cr.tolist()
        self._t = transform.t_cr.tolist()
        self.y_grid = np.arange(-1000.0, 1000.1, 20.0) if y_grid_mm is None else np.asarray(y_grid_mm, float)
        self.h_grid = np.arange(0.0, 401.0, 25.0) if h_grid_mm is None else np.asarray(h_grid_mm, float)
        table = workspace_exit_table(transform, gate, self.y_grid, self.h_grid,
                                     margin_deg=gate.limits.joint_margin_deg)
        # conservative node value: the smallest over the 3×3 neighbourhood (NaN = unreachable);
        # the table's border is made unreachable so clipped indices stay conservative
        t = np.pad(np.where(np.isnan(table), -np.inf, table), 1, constant_values=-np.inf)
        nb = np.min([t[1 + a:t.shape[0] - 1 + a, 1 + b:t.shape[1] - 1 + b]
                     for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)
        nb[0, :] = nb[-1, :] = nb[:, 0] = nb[:, -1] = -np.inf
        self.exit_table = nb
        dy, dh = np.diff(self.y_grid), np.diff(self.h_grid)
        if not (np.allclose(dy, dy[0]) and np.allclose(dh, dh[0])):
            raise ValueError("y and h grids must be uniform")
        # grid of (y, h): origin, inverse step, last index
        self._yh0 = np.array([self.y_grid[0], self.h_grid[0]])
        self._inv_dyh = np.array([1.0 / dy[0], 1.0 / dh[0]])
        self._nyh = np.array([len(self.y_grid) - 1, len(self.h_grid) - 1], dtype=np.int64)
        self.Q = np.zeros((64, 6))
        self.size = 0
        self.stats = {"queued": 0, "picked": 0, "expired": 0, "not_a_pick_class": 0,
                      "no_intercept": 0, "refused": 0, "retracted": 0, "dispatched": 0,
                      "missed": 0, "restored": 0, "not_requeued": 0}
        self.in_flight: dict = {}      # target id → its queue row, while its pick is out
        self._dispatched: set = set()  # ids taken and not put back
        self._ever: set = set()        # ids ever queued: add_block never queues them again

    def exit_x(self, y_mm, h_mm):
        """Largest reachable belt x (mm) for belt y, height (arrays (N,)); −inf outside the
        table. Nearest grid node, whose value is the smallest over its 3×3 neighbourhood (so
        never more than the true exit anywhere within half a step); indices clipped to the
        table, whose border is unreachable (−inf)."""
        y, h = np.broadcast_arrays(np.asarray(y_mm, dtype=float).reshape(-1),
                                   np.asarray(h_mm, dtype=float).reshape(-1))
        return self._exit_of(np.column_stack([y, h]))

    def _exit_of(self, yh):
        """:meth:`exit_x` of a (k, 2) array of (y, h), both grid indices in one pass."""
        ij = ((yh - self._yh0) * self._inv_dyh + 0.5).astype(np.int64)
        # np.maximum / np.minimum in place: the same as np.clip for ints, without its overhead
        np.maximum(ij, 0, out=ij)
        np.minimum(ij, self._nyh, out=ij)
        return self.exit_table[ij[:, 0], ij[:, 1]]

    # --- the database ------------------------------------------------------------------
    def add(self, ids, xi_mm, y_mm, h_mm, cls):
        """Queue confirmed lumps (arrays (N,)); lumps of other classes are counted and
        skipped."""
        cols = [np.asarray(a, dtype=float).reshape(-1) for a in (ids, xi_mm, y_mm, h_mm, cls)]
        self.add_block(np.column_stack(cols + [np.zeros(len(cols[0]))]))

    def add_block(self, B):
        """Queue a (k, 6) block [id, ξ, y, height, class, ·] (the tracker's confirmations);
        lumps of other classes are counted and skipped."""
        if self.pick_classes is not None:
            if len(self.pick_classes) == 1:
                keep = B[:, Q_CLS] == self.pick_classes[0]
            else:
                keep = (B[:, Q_CLS, None] == self.pick_classes[None, :]).any(1)
            if not keep.all():
                self.stats["not_a_pick_class"] += int(len(keep) - keep.sum())
                B = B[keep]
        if len(B):
            # one pick per lump: an id once queued is never queued again (it comes back only
            # through report() after a miss)
            ids = B[:, Q_ID].tolist()
            ever = self._ever
            if len(ids) != len(set(ids)) or any(i in ever for i in ids):
                keep, seen = [], set()
                for j, i in enumerate(ids):
                    if i not in ever and i not in seen:
                        keep.append(j)
                        seen.add(i)
                self.stats["not_requeued"] += len(ids) - len(keep)
                B = B[keep]
                ids = B[:, Q_ID].tolist()
            ever.update(ids)
        k = len(B)
        if not k:
            return
        while self.size + k > len(self.Q):
            self.Q = np.vstack([self.Q, np.zeros_like(self.Q)])
        block = self.Q[self.size:self.size + k]
        block[:] = B
        yh = B[:, Q_Y:Q_H + 1]
        if self.grasp_offset_mm:                # h + 0.0 = h: skip the addition otherwise
            yh = yh.copy()
            yh[:, 1] += self.grasp_offset_mm
        block[:, Q_EXIT] = self._exit_of(yh)
        self.size += k
        self.stats["queued"] += k

    def refresh(self, ids, xi_mm, y_mm, h_mm):
        """Replace the positions of queued targets by newer fused estimates (ids ascending)."""
        n = self.size
        if not n or not len(ids):
            return
        qid = self.Q[:n, Q_ID]
        pos = np.searchsorted(ids, qid)
        pos = np.minimum(pos, len(ids) - 1)
        hit = ids[pos] == qid
        if hit.any():
            # the exit stays the one computed when queued (y, h change by a few mm at most)
            p = pos[hit]
            rows = np.nonzero(hit)[0]
            self.Q[rows, Q_XI] = xi_mm[p]
            self.Q[rows, Q_Y] = y_mm[p]
            self.Q[rows, Q_H] = h_mm[p]

    def expire(self, T_mm, belt_speed_mm_s: float = 0.0):
        """Drop targets whose belt x at travel ``T_mm`` is past their exit less the belt travel
        during a grasp; returns the expired ids."""
        n = self.size
        if not n:
            return []
        Q = self.Q[:n]
        gone = Q[:, Q_XI] + T_mm > Q[:, Q_EXIT] - abs(belt_speed_mm_s) * self.dwell_s
        rows = gone.nonzero()[0]
        if not len(rows):
            return []
        ids = Q[rows, Q_ID].astype(np.int64).tolist()
        j = len(rows)
        k = n - j
        if rows[-1] == j - 1:                   # the oldest targets (the usual case): shift down
            self.Q[:k] = self.Q[j:n]
        else:
            self.Q[:k] = Q[~gone]
        self.size = k
        self.stats["expired"] += len(ids)
        return ids

    def _remove(self, mask):
        n = self.size
        keep = ~mask
        k = int(keep.sum())
        self.Q[:k] = self.Q[:n][keep]
        self.size = k

    def remove(self, ids):
        """Take targets out without a pick (e.g. retracted by the tracker)."""
        n = self.size
        m = np.isin(self.Q[:n, Q_ID], np.asarray(ids, dtype=float))
        if m.any():
            self._remove(m)
            self.stats["retracted"] += int(m.sum())

    def take(self, target_id: int) -> bool:
        """Dispatch: the target leaves the queue and is in flight until :meth:`report`.
        False when it is not queued (already taken, expired or retracted)."""
        n = self.size
        m = self.Q[:n, Q_ID] == target_id
        if not m.any():
            return False
        self.in_flight[int(target_id)] = self.Q[:n][m][0].copy()
        self._dispatched.add(int(target_id))
        self._remove(m)
        self.stats["dispatched"] += 1
        return True

    def report(self, target_id: int, success: bool, T_mm: float | None = None,
               belt_speed_mm_s: float = 0.0) -> bool:
        """The outcome of a dispatched pick. A success ends the target; a miss puts it back
        when, at travel ``T_mm``, the lump is still before its exit (True when restored)."""
        row = self.in_flight.pop(int(target_id), None)
        if row is None:
            return False
        if success:
            self.stats["picked"] += 1
            return False
        self.stats["missed"] += 1
        if T_mm is None or row[Q_XI] + T_mm > row[Q_EXIT] - abs(belt_speed_mm_s) * self.dwell_s:
            return False
        while self.size + 1 > len(self.Q):
            self.Q = np.vstack([self.Q, np.zeros_like(self.Q)])
        self.Q[self.size] = row
        self.size += 1
        self._dispatched.discard(int(target_id))
        self.stats["restored"] += 1
        return True

    def done(self, target_id: int, success: bool = True):
        """A grasp finished (the pick was planned and sent without :meth:`take`): on success
        the target leaves the database."""
        if int(target_id) in self.in_flight:
            self.report(target_id, success)
            return
        if success:
            n = self.size
            m = self.Q[:n, Q_ID] == target_id
            if m.any():
                self._remove(m)
                self._dispatched.add(int(target_id))
                self.stats["picked"] += 1

    def take_elsewhere(self, target_id: int) -> None:
        """Another robot took the target: out of this queue for good."""
        n = self.size
        m = self.Q[:n, Q_ID] == target_id
        self._dispatched.add(int(target_id))
        if m.any():
            self._remove(m)

    def rows_of(self, ids):
        """Queue rows holding ``ids`` (in queue order)."""
        return np.nonzero(np.isin(self.Q[:self.size, Q_ID], np.asarray(ids, dtype=float)))[0]

    def row(self, target_id: int):
        """The queue row [id, ξ, y, h, class, exit] of a queued target, or None."""
        n = self.size
        m = np.nonzero(self.Q[:n, Q_ID] == target_id)[0]
        return self.Q[m[0]].copy() if len(m) else None

    def ids(self):
        return self.Q[:self.size, Q_ID].astype(np.int64)

    # --- planning ---------------------------------------------------------------------
    def urgency_order(self, T_mm: float):
        """Queue rows, most urgent first (least belt left before the exit)."""
        n = self.size
        slack = self.Q[:n, Q_EXIT] - (self.Q[:n, Q_XI] + T_mm)
        return np.argsort(slack, kind="stable")

    def plan(self, q_now_deg, T_mm: float, belt_speed_mm_s: float, order=None, travel=None):
        """The next pick from joints ``q_now_deg`` at travel ``T_mm``: the first target of
        ``order`` (queue rows; default most urgent first) with a safe intercept (tries
        ``max_tries``). ``travel(t)``: belt travel (mm) ``t`` s from now (default constant
        speed). Returns :class:`PlannedPick` or None when nothing is pickable."""
        n = self.size
        if not n:
            return None
        if order is None:
            order = self.urgency_order(T_mm) if n > 1 else [0]
        for j in list(order)[: self.max_tries]:
            planned = self.plan_row(int(j), q_now_deg, T_mm, belt_speed_mm_s, travel)
            if planned is not None:
                return planned
        return None

    def command_at(self, belt_mm):
        """The safe command (:class:`runtime.safety.SafeCommand`) at a lump's grasp point
        ``belt_mm`` (x, y, height with the grasp offset, as :class:`PlannedPick`), or None
        when the gate refuses it."""
        xb, yb, hb = belt_mm
        R, t = self._R_rows, self._t
        return self.gate.command(tuple(r[0] * xb + r[1] * yb + r[2] * hb + t[i]
                                       for i, r in enumerate(R)))[0]

    def plan_row(self, j: int, q_now_deg, T_mm: float, belt_speed_mm_s: float, travel=None,
                 not_before_s: float = 0.0):
        """Intercept and safe command for queue row ``j`` (None when there is none), its grasp
        no earlier than ``not_before_s`` from now."""
        _, xi, yb, hb, cls, _ = self.Q[j].tolist()
        xb = xi + T_mm
        hb += self.grasp_offset_mm
        # belt → robot in scalars (numpy on 3-vectors costs more than the arithmetic)
        R, t = self._R_rows, self._t
        p = tuple(r[0] * xb + r[1] * yb + r[2] * hb + t[i] for i, r in enumerate(R))
        sol = solve_intercept(self.ik, q_now_deg, p, self.belt_dir, belt_speed_mm_s, self.motion,
                              margin_deg=self.gate.limits.joint_margin_deg, travel=travel,
                              not_before_s=not_before_s)
        if sol is None:
            self.stats["no_intercept"] += 1
            return None
        # the robot follows the lump during the grasp: the end point must be safe too
        end = [sol.point_mm[i] + belt_speed_mm_s * self.dwell_s * self.belt_dir[i] for i in range(3)]
        cmd_end, _ = self.gate.command(end)
        cmd, _reason = self.gate.command(sol.point_mm)
        if cmd is None or cmd_end is None:
            self.stats["refused"] += 1
            return None
        moved = belt_speed_mm_s * sol.t_s if travel is None else travel(sol.t_s)
        return PlannedPick(int(self.Q[j, Q_ID]), sol, cmd, (float(xb + moved), float(yb), float(hb)),
                           int(cls), float(moved))
