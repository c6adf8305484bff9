"""Motion-time model of the Delta and the intercept with a moving lump.

Joint moves are trapezoidal per joint (velocity limit ``v_max_deg_s``, acceleration limit
``a_max_deg_s2``, symmetric), synchronised so that the move takes the time of the slowest joint
(plus a fixed settle time). The controller's real profile differs; what matters for the
intercept is a good upper bound of the time to get there.

The intercept solves ``t = T_move(q_now → IK(p(t))) + latency`` for the lump's predicted robot
position ``p(t) = p_now + V·t·X_C`` by fixed-point iteration (a contraction while the belt moves
slower than the robot's TCP), with bisection as a fallback. Scalar maths in pure Python: for one
target this is several times faster than numpy on 1-element arrays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from kinematics.delta import DeltaGeometry

# where a robot drops a picked lump: beside the belt, robot frame (mm); the sorter, the line
# simulator and the virtual controller all plan the carry to this point
BIN_ROBOT_MM = (0.0, -300.0, -800.0)


@dataclass(frozen=True)
class MotionLimits:
    """Per-joint limits (deg/s, deg/s²) and fixed times (s)."""

    v_max_deg_s: float = 300.0
    a_max_deg_s2: float = 3000.0
    settle_s: float = 0.02
    latency_s: float = 0.01       # command transport + controller cycle


def joint_move_time_s(delta_deg: float, limits: MotionLimits) -> float:
    """Time (s) of a trapezoidal (or triangular) move of |delta_deg| from rest to rest."""
    d = abs(delta_deg)
    v, a = limits.v_max_deg_s, limits.a_max_deg_s2
    if d * a >= v * v:                       # reaches v_max: trapezoid
        return d / v + v / a
    return 2.0 * math.sqrt(d / a)            # triangle


def move_time_s(q_from_deg, q_to_deg, limits: MotionLimits) -> float:
    """Synchronised move time (s): the slowest joint, plus the settle time."""
    return max(joint_move_time_s(q_to_deg[i] - q_from_deg[i], limits) for i in range(3)) \
        + limits.settle_s


class ScalarIK:
    """IK of one TCP point (pure Python) for a :class:`DeltaGeometry` — the same equations as
    :func:`kinematics.delta.joints_from_tcp_generic` (the tests compare both)."""

    def __init__(self, geometry: DeltaGeometry):
        rho, La, Lb, phi, dth = geometry.leg_constants()
        self.legs = [(float(rho[i]), float(La[i]), float(Lb[i]), math.cos(phi[i]),
                      math.sin(phi[i]), float(dth[i])) for i in range(3)]
        self.tool = [float(t) for t in geometry.tool]
        self.lo, self.hi = geometry.joint_limits_deg

    def __call__(self, x: float, y: float, z: float):
        """Joint readings (deg, 3-tuple) or None when the point has no solution."""
        px, py, pz = x - self.tool[0], y - self.tool[1], z - self.tool[2]
        out = []
        for rho, La, Lb, c, s, dth in self.legs:
            radial = px * c + py * s - rho
            tangential = -px * s + py * c
            k = (radial * radial + tangential * tangential + pz * pz + La * La - Lb * Lb) / (2 * La)
            norm = math.sqrt(radial * radial + pz * pz)
            if not norm > 0:
                return None
            ratio = k / norm
            if not -1.0 <= ratio <= 1.0:
                return None
            th = -math.atan2(pz, radial) - math.acos(ratio)
            out.append(math.degrees(th - dth))
        return out

    def within_limits(self, q, margin_deg: float = 0.0) -> bool:
        return q is not None and all(self.lo + margin_deg <= a <= self.hi - margin_deg for a in q)


@dataclass
class Intercept:
    """Where and when the robot meets a lump: ``t_s`` after now, robot point (mm), joints (deg)."""

    t_s: float
    point_mm: tuple
    joints_deg: list
    iterations: int


def solve_intercept(ik: ScalarIK, q_now_deg, p_now_mm, belt_dir, belt_speed_mm_s: float,
                    limits: MotionLimits, t_max_s: float = 5.0, tol_s: float = 1e-4,
                    max_iter: int = 30, margin_deg: float = 0.0, travel=None,
                    not_before_s: float = 0.0):
    """Intercept of a lump now at robot point ``p_now_mm`` moving at ``belt_speed_mm_s`` along
    the unit vector ``belt_dir`` (robot frame); ``travel(t)`` (mm after t s), when given,
    replaces the constant speed (e.g. a ramping belt). Returns :class:`Intercept` or None when
    there is none within ``t_max_s`` inside the joint limits. ``not_before_s``: the grasp no
    earlier than this (the robot waits for the lump there; None when it cannot reach it then)."""
    px, py, pz = p_now_mm
    bx, by, bz = belt_dir
    vb = belt_speed_mm_s
    if travel is None:
        def travel(t):
            return vb * t

    def at(t):
        s = travel(t)
        return (px + s * bx, py + s * by, pz + s * bz)

    def g(t):
        q = ik(*at(t))
        if not ik.within_limits(q, margin_deg):
            return None, None
        return move_time_s(q_now_deg, q, limits) + limits.latency_s, q

    t = 0.0
    g0 = g(0.0)
    for it in range(1, max_iter + 1):
        t_new, q = g0 if it == 1 else g(t)
        if t_new is None:
            break
        if abs(t_new - t) < tol_s:
            if t_new > t_max_s:
                return None
            return _not_before(Intercept(t_new, at(t_new), q, it), g, at, not_before_s, t_max_s)
        t = t_new
    if g0[0] is None:                  # not reachable now: no intercept from here
        return None
    return _not_before(_bisect_intercept(g, at, t_max_s, tol_s, max_iter), g, at, not_before_s,
                       t_max_s)


def _not_before(sol, g, at, not_before_s: float, t_max_s: float):
    """``sol``, or when it is earlier than ``not_before_s`` the intercept then (None when the
    lump is out of reach then or later than ``t_max_s``)."""
    if sol is None or sol.t_s >= not_before_s:
        return sol
    if not_before_s > t_max_s:
        return None
    t_move, q = g(not_before_s)
    if t_move is None or t_move > not_before_s:
        return None
    return Intercept(not_before_s, at(not_before_s), q, sol.iterations)


def _bisect_intercept(g, at, t_max_s, tol_s, max_iter):
    """Fallback: bisection of h(t) = T(t) − t on [0, t_max] (h(0) > 0 when the lump is
    reachable now)."""
    lo, hi = 0.0, t_max_s
    h_hi, _ = g(hi)
    if h_hi is None or h_hi - hi > 0:
        return None
    it = 0
    for it in range(60):  # noqa: B007 (the count is reported)
        mid = 0.5 * (lo + hi)
        tm, _ = g(mid)
        if tm is None:
            return None
        if tm - mid > 0:
            lo = mid
        else:
            hi = mid
        if hi - lo < tol_s:
            break
    t_new, q = g(hi)
    if t_new is None:
        return None
    return Intercept(hi, at(hi), q, max_iter + it)
