"""The Delta robot of docs/spec.md §2: geometry, forward and inverse kinematics, reachability.

Frames and units: robot frame R (origin at the centre of the motor circle, z up, x towards
motor 1), millimetres, joint angles in degrees at the API (radians inside).

The kinematic equations are written once, in :func:`tcp_from_joints_generic` and
:func:`joints_from_tcp_generic`, over an ``ops`` namespace (numpy or casadi), so the numpy
model used at run time and the casadi model used for exact derivatives are the same code.

Generalised per-leg model (the calibrated robot). For leg i:
``base_radius[i]`` R_i, ``platform_radius[i]`` r_i, ``upper_arm[i]`` La_i, ``forearm[i]`` Lb_i,
``azimuth_deg[i]`` φ_i, ``joint_offset_deg[i]`` δθ_i (the physical arm angle is the controller's
reading plus δθ_i), and one ``tool`` offset t (TCP = platform centre + t, robot axes).
Only R_i − r_i enters the equations (the platform only translates), so the calibration estimates
an effective radius per leg and keeps r_i at nominal.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
from types import SimpleNamespace

import numpy as np

from kinematics.frozen import readonly

DEFAULT_JOINT_LIMITS_DEG = (-60.0, 100.0)

NUMPY_OPS = SimpleNamespace(cos=np.cos, sin=np.sin, sqrt=np.sqrt, atan2=np.arctan2,
                            arccos=np.arccos, sign=np.sign)

LEG_FIELDS = ("base_radius", "platform_radius", "upper_arm", "forearm",
              "azimuth_deg", "joint_offset_deg")


def _leg_array(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise ValueError(f"'{name}' must be a number or a list of 3 numbers, got shape {arr.shape}")
    return readonly(arr)


@dataclass(frozen=True)
class DeltaGeometry:
    """Geometry of a Delta robot; every per-leg field is an array of shape (3,), mm or deg.

    Immutable: the arrays are read-only copies (:mod:`kinematics.frozen`), so what the runtime
    derives from a geometry once (``runtime.motion.ScalarIK``, ``runtime.safety.ScalarFK``)
    cannot go stale; a changed geometry is a new one (:meth:`replace`).
    """

    base_radius: np.ndarray
    platform_radius: np.ndarray
    upper_arm: np.ndarray
    forearm: np.ndarray
    azimuth_deg: np.ndarray
    joint_offset_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tool: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -50.0]))
    joint_limits_deg: tuple[float, float] = DEFAULT_JOINT_LIMITS_DEG

    def __post_init__(self):
        for name in LEG_FIELDS:
            object.__setattr__(self, name, _leg_array(getattr(self, name), name))
        tool = np.asarray(self.tool, dtype=float)
        if tool.shape != (3,):
            raise ValueError(f"'tool' must be a list of 3 numbers, got shape {tool.shape}")
        object.__setattr__(self, "tool", readonly(tool))
        lo, hi = (float(v) for v in self.joint_limits_deg)
        if not lo < hi:
            raise ValueError(f"joint limits must satisfy min < max, got {self.joint_limits_deg}")
        object.__setattr__(self, "joint_limits_deg", (lo, hi))

    # --- construction and files -------------------------------------------------------
    @classmethod
    def nominal(cls, base_radius=200.0, platform_radius=50.0, upper_arm=400.0, forearm=950.0,
                azimuth_deg=(0.0, 120.0, 240.0), tool=(0.0, 0.0, -50.0),
                joint_limits_deg=DEFAULT_JOINT_LIMITS_DEG) -> "DeltaGeometry":
        """The docs/spec.md §2 reference robot unless told otherwise."""
        return cls(base_radius, platform_radius, upper_arm, forearm, azimuth_deg,
                   np.zeros(3), tool, joint_limits_deg)

    @classmethod
    def from_dict(cls, d: dict, joint_limits_deg=None) -> "DeltaGeometry":
        """From a session/calibration ``robot.nominal`` or ``robot.calibrated`` block."""
        kwargs = {name: d[name] for name in LEG_FIELDS[:5]}
        kwargs["joint_offset_deg"] = d.get("joint_offset_deg", 0.0)
        kwargs["tool"] = d.get("tool", (0.0, 0.0, 0.0))
        limits = joint_limits_deg or d.get("joint_limits_deg") or DEFAULT_JOINT_LIMITS_DEG
        return cls(joint_limits_deg=tuple(limits), **kwargs)

    def to_dict(self) -> dict:
        d = {name: getattr(self, name).tolist() for name in LEG_FIELDS}
        d["tool"] = self.tool.tolist()
        d["joint_limits_deg"] = list(self.joint_limits_deg)
        return d

    def replace(self, **changes) -> "DeltaGeometry":
        return replace(self, **changes)

    # --- kinematics -------------------------------------------------------------------
    def leg_constants(self):
        """Per-leg constants of the equations: effective radius, La, Lb, azimuth (rad), offset (rad)."""
        return (self.base_radius - self.platform_radius, self.upper_arm, self.forearm,
                np.radians(self.azimuth_deg), np.radians(self.joint_offset_deg))

    def fk(self, joints_deg) -> np.ndarray:
        """TCP (N,3) mm from joint readings (N,3) deg (or (3,) → (3,)); NaN where no assembly."""
        q = np.asarray(joints_deg, dtype=float)
        single = q.ndim == 1
        q = np.atleast_2d(q)
        with np.errstate(invalid="ignore"):
            x, y, z = tcp_from_joints_generic(np.radians(q).T, self.leg_constants(), self.tool,
                                              NUMPY_OPS)
        out = np.stack([x, y, z], axis=-1)
        return out[0] if single else out

    def ik(self, tcp_mm) -> np.ndarray:
        """Joint readings (N,3) deg for TCP (N,3) mm (elbow-out branch); NaN where unreachable.

        Joint limits are not applied here: see :meth:`reachable`.
        """
        p = np.asarray(tcp_mm, dtype=float)
        single = p.ndim == 1
        p = np.atleast_2d(p)
        with np.errstate(invalid="ignore"):
            th = joints_from_tcp_generic(p.T, self.leg_constants(), self.tool, NUMPY_OPS)
        out = np.degrees(np.stack(th, axis=-1))
        return out[0] if single else out

    def within_limits(self, joints_deg, margin_deg: float = 0.0) -> np.ndarray:
        """True where all three joint readings lie inside the joint range (minus a margin)."""
        q = np.asarray(joints_deg, dtype=float)
        lo, hi = self.joint_limits_deg
        with np.errstate(invalid="ignore"):
            ok = (q >= lo + margin_deg) & (q <= hi - margin_deg)
        return np.all(ok, axis=-1)

    def reachable(self, tcp_mm, margin_deg: float = 0.0) -> np.ndarray:
        """True where the TCP has an IK solution with every joint inside the range."""
        return self.within_limits(self.ik(tcp_mm), margin_deg)


def tcp_from_joints_generic(theta, legs, tool, ops):
    """Forward kinematics written once for numpy and casadi.

    theta: sequence of 3 joint readings (rad), each an array (N,) or a casadi scalar.
    legs: (rho, La, Lb, phi, dtheta), each indexable by leg (rho = R − r effective radius).
    tool: 3 components of the tool offset. Returns (x, y, z) of the TCP.

    Each leg constrains the platform centre P to the sphere of radius Lb_i around
    c_i = (rho_i + La_i cos θ_i) u_i − La_i sin θ_i e_z; the three spheres meet in two points
    and the robot is in the lower one.
    """
    rho, La, Lb, phi, dth = legs
    cx, cy, cz = [], [], []
    for i in range(3):
        th = theta[i] + dth[i]
        radial = rho[i] + La[i] * ops.cos(th)
        cx.append(radial * ops.cos(phi[i]))
        cy.append(radial * ops.sin(phi[i]))
        cz.append(-La[i] * ops.sin(th))
    # x = P − c1 = α a + β b + γ n with a = c2 − c1, b = c3 − c1, n = a × b
    ax, ay, az = cx[1] - cx[0], cy[1] - cy[0], cz[1] - cz[0]
    bx, by, bz = cx[2] - cx[0], cy[2] - cy[0], cz[2] - cz[0]
    aa = ax * ax + ay * ay + az * az
    bb = bx * bx + by * by + bz * bz
    ab = ax * bx + ay * by + az * bz
    ka = (Lb[0] * Lb[0] - Lb[1] * Lb[1] + aa) / 2
    kb = (Lb[0] * Lb[0] - Lb[2] * Lb[2] + bb) / 2
    det = aa * bb - ab * ab
    alpha = (ka * bb - kb * ab) / det
    beta = (kb * aa - ka * ab) / det
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    nn = nx * nx + ny * ny + nz * nz
    mx, my, mz = alpha * ax + beta * bx, alpha * ay + beta * by, alpha * az + beta * bz
    gamma = -ops.sign(nz) * ops.sqrt((Lb[0] * Lb[0] - (mx * mx + my * my + mz * mz)) / nn)
    return (cx[0] + mx + gamma * nx + tool[0],
            cy[0] + my + gamma * ny + tool[1],
            cz[0] + mz + gamma * nz + tool[2])


def joints_from_tcp_generic(tcp, legs, tool, ops):
    """Inverse kinematics (elbow-out branch) written once for numpy and casadi.

    tcp: (x, y, z) each (N,) or scalar. Returns the three joint readings (rad, controller zero).
    In the leg's vertical plane, with the platform joint at radial distance ρ and height z
    relative to the motor, the elbow constraint reduces to ρ cos θ − z sin θ = K.
    """
    rho, La, Lb, phi, dth = legs
    px, py, pz = tcp[0] - tool[0], tcp[1] - tool[1], tcp[2] - tool[2]
    out = []
    for i in range(3):
        c, s = ops.cos(phi[i]), ops.sin(phi[i])
        radial = px * c + py * s - rho[i]
        tangential = -px * s + py * c
        k = (radial * radial + tangential * tangential + pz * pz + La[i] * La[i]
             - Lb[i] * Lb[i]) / (2 * La[i])
        th = -ops.atan2(pz, radial) - ops.arccos(k / ops.sqrt(radial * radial + pz * pz))
        out.append(th - dth[i])
    return out


def compensated_command(target_mm, calibrated: DeltaGeometry, nominal: DeltaGeometry):
    """docs/spec.md §2 command: ``FK_nominal(IK_calibrated(target))`` (N,3) mm.

    The point to send to a controller that runs the nominal model so that the real TCP reaches
    ``target``. NaN rows where the calibrated robot cannot reach the target.
    """
    return nominal.fk(calibrated.ik(target_mm))


WORKSPACE_SEARCH_RADIUS_MM = 2000.0   # no Delta of this family reaches farther from its axis
WORKSPACE_BISECTIONS = 40              # 2000 mm / 2^40: far below any length that matters


def workspace_radius_at(geometry: DeltaGeometry, z_mm: float, margin_deg: float = 0.0,
                        n_azimuth: int = 72) -> float:
    """Radius (mm) of the largest disc centred on the z axis at TCP height ``z_mm`` that is
    reachable, found by bisection along ``n_azimuth`` rays (a conservative inscribed radius)."""
    if not geometry.reachable([0.0, 0.0, z_mm], margin_deg):
        return 0.0
    radii = []
    for a in np.linspace(0, 2 * math.pi, n_azimuth, endpoint=False):
        lo, hi = 0.0, WORKSPACE_SEARCH_RADIUS_MM
        for _ in range(WORKSPACE_BISECTIONS):
            mid = 0.5 * (lo + hi)
            if geometry.reachable([mid * math.cos(a), mid * math.sin(a), z_mm], margin_deg):
                lo = mid
            else:
                hi = mid
        radii.append(lo)
    return float(min(radii))
