"""The one gate every robot command passes through.

:meth:`SafetyGate.command` turns a target (robot frame, mm: where the real TCP must go) into
the command for the nominal-model controller (docs/spec.md §2, ``FK_nominal(IK_calibrated(target))``)
and refuses — returning None with a reason, never raising — anything that is

* not three finite numbers;
* outside the configured robot-frame box (``box_min_mm``/``box_max_mm``), target or command;
* below the belt surface plus ``belt_clearance_mm`` or above ``max_height_mm`` (belt frame z);
* unreachable by the calibrated robot, or with a joint closer than ``joint_margin_deg`` to its
  limits;
* a command the nominal controller would not map back to the same joints (its nominal IK must
  agree with the calibrated joints within ``roundtrip_tol_deg``), or whose physical TCP
  (calibrated FK of the controller's joints) misses the target by more than ``roundtrip_tol_mm``.

Scalar pure-Python maths (one command at a time is the sorter's case and is several times
faster than numpy on 1-row arrays); :meth:`SafetyGate.command_many` loops over it so there is
exactly one code path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calib.calfile import Calibration
from kinematics.delta import DeltaGeometry
from runtime.motion import ScalarIK


@dataclass(frozen=True)
class SafetyLimits:
    """Configured limits. Box in the robot frame (mm); heights in the belt frame (mm)."""

    box_min_mm: tuple = (-900.0, -900.0, -1200.0)
    box_max_mm: tuple = (900.0, 900.0, -500.0)
    belt_clearance_mm: float = 5.0
    max_height_mm: float = 400.0
    joint_margin_deg: float = 2.0
    roundtrip_tol_mm: float = 0.05
    roundtrip_tol_deg: float = 1e-3


class ScalarFK:
    """FK of one joint reading (pure Python), the equations of
    :func:`kinematics.delta.tcp_from_joints_generic`."""

    def __init__(self, geometry: DeltaGeometry):
        rho, La, Lb, phi, dth = geometry.leg_constants()
        self.legs = [(float(rho[i]), float(La[i]), float(Lb[i]), math.cos(phi[i]),
                      math.sin(phi[i]), float(dth[i])) for i in range(3)]
        self.tool = [float(t) for t in geometry.tool]

    def __call__(self, q_deg):
        c = []
        for i, (rho, La, Lb, cp, sp, dth) in enumerate(self.legs):
            th = math.radians(q_deg[i]) + dth
            radial = rho + La * math.cos(th)
            c.append((radial * cp, radial * sp, -La * math.sin(th), Lb))
        (x1, y1, z1, L1), (x2, y2, z2, L2), (x3, y3, z3, L3) = c
        ax, ay, az = x2 - x1, y2 - y1, z2 - z1
        bx, by, bz = x3 - x1, y3 - y1, z3 - z1
        aa, bb, ab = ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz, ax * bx + ay * by + az * bz
        ka, kb = (L1 * L1 - L2 * L2 + aa) / 2, (L1 * L1 - L3 * L3 + bb) / 2
        det = aa * bb - ab * ab
        if det == 0:
            return None
        alpha, beta = (ka * bb - kb * ab) / det, (kb * aa - ka * ab) / det
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        nn = nx * nx + ny * ny + nz * nz
        mx, my, mz = alpha * ax + beta * bx, alpha * ay + beta * by, alpha * az + beta * bz
        disc = (L1 * L1 - (mx * mx + my * my + mz * mz)) / nn if nn > 0 else -1.0
        if not disc >= 0:
            return None
        sign = 1.0 if nz > 0 else (-1.0 if nz < 0 else 0.0)
        gamma = -sign * math.sqrt(disc)
        t = self.tool
        return (x1 + mx + gamma * nx + t[0], y1 + my + gamma * ny + t[1], z1 + mz + gamma * nz + t[2])


@dataclass
class SafeCommand:
    """A command that passed the gate: target (robot frame, mm), command for the nominal
    controller (mm), calibrated joint readings (deg)."""

    target_mm: tuple
    cmd_mm: tuple
    joints_deg: tuple


@dataclass
class SafetyGate:
    """Checks targets and builds commands for one calibration; counts refusals by reason."""

    cal: Calibration
    limits: SafetyLimits = field(default_factory=SafetyLimits)

    def __post_init__(self):
        real = self.cal.robot
        self.ik_cal = ScalarIK(real)
        self.fk_cal = ScalarFK(real)
        self.ik_nom = ScalarIK(self.cal.nominal)
        self.fk_nom = ScalarFK(self.cal.nominal)
        self.same_model = self.cal.calibrated is None
        H = np.asarray(self.cal.belt_to_robot, dtype=float)
        # belt-frame z of a robot point: Z_C · (p − t)
        self.zc = [float(v) for v in H[:3, 2]]
        self.tc = [float(v) for v in H[:3, 3]]
        self.lo = [float(v) for v in self.limits.box_min_mm]
        self.hi = [float(v) for v in self.limits.box_max_mm]
        self.refused: dict[str, int] = {}

    def _refuse(self, reason: str):
        self.refused[reason] = self.refused.get(reason, 0) + 1
        return None, reason

    def _in_box(self, p) -> bool:
        lo, hi = self.lo, self.hi
        return lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]

    def height_mm(self, p) -> float:
        """Belt-frame z (mm) of a robot-frame point."""
        zc, tc = self.zc, self.tc
        return zc[0] * (p[0] - tc[0]) + zc[1] * (p[1] - tc[1]) + zc[2] * (p[2] - tc[2])

    def command(self, target_mm):
        """(SafeCommand, "ok") or (None, reason). Never raises."""
        try:
            p = tuple(float(target_mm[i]) for i in range(3))
            if len(target_mm) != 3:
                return self._refuse("malformed")
        except Exception:   # wrong type, wrong length, not numbers
            return self._refuse("malformed")
        if not all(math.isfinite(c) for c in p):
            return self._refuse("nonfinite")
        lim = self.limits
        if not self._in_box(p):
            return self._refuse("box")
        h = self.height_mm(p)
        if not h >= lim.belt_clearance_mm:
            return self._refuse("below_belt")
        if not h <= lim.max_height_mm:
            return self._refuse("too_high")
        q = self.ik_cal(*p)
        if q is None:
            return self._refuse("unreachable")
        if not self.ik_cal.within_limits(q, lim.joint_margin_deg):
            return self._refuse("joint_limits")
        if self.same_model:
            cmd = p
        else:
            cmd = self.fk_nom(q)
            if cmd is None or not all(math.isfinite(c) for c in cmd):
                return self._refuse("cmd_nonfinite")
            if not self._in_box(cmd):
                return self._refuse("cmd_box")
            # what the controller will do with the command: its nominal IK → joints → real TCP
            q_ctrl = self.ik_nom(*cmd)
            if q_ctrl is None or max(abs(q_ctrl[i] - q[i]) for i in range(3)) > lim.roundtrip_tol_deg:
                return self._refuse("cmd_roundtrip")
        # physical TCP of the joints the controller will drive to
        real = self.fk_cal(q)
        if real is None or max(abs(real[i] - p[i]) for i in range(3)) > lim.roundtrip_tol_mm:
            return self._refuse("roundtrip")
        return SafeCommand(p, tuple(cmd), tuple(q)), "ok"

    def command_many(self, targets_mm):
        """List of (SafeCommand | None, reason) for an iterable of targets (same code path)."""
        try:
            rows = list(targets_mm)
        except Exception:
            return [self._refuse("malformed")]
        return [self.command(t) for t in rows]
