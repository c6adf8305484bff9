"""The joint problem's global parameters: layout, names, priors, and how a perturbation
vector changes a :class:`Calibration`.

All perturbations are local around the current estimate ("right" perturbations):

- ``belt``: ``R_b ← R_b · Exp(w)``, plane offset ``d ← d + δd`` (belt origin = d · Z_C);
  in-plane translations of the belt frame are fixed by the docs/spec.md §1 convention;
- ``camera``: ``R_c ← R_c · Exp(w)``, ``t_c ← t_c + δt`` (camera_to_belt, belt frame mm);
- ``encoder``: ``f ← f · (1 + s)``;
- ``delta``: per-leg effective radius, upper arm, forearm (mm), azimuth, joint zero offset
  (rad), and tool offset (mm), added to the current values.

Units inside: mm and rad. The covariance in a calibration file is over the *solved* names,
in these units, at the stored estimate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from calib.calfile import Calibration
from kinematics.delta import DeltaGeometry

LEGS = (1, 2, 3)
BELT = ["belt.rot_x", "belt.rot_y", "belt.rot_z", "belt.offset"]
CAMERA = ["camera.rot_x", "camera.rot_y", "camera.rot_z", "camera.x", "camera.y", "camera.z"]
ENCODER = ["encoder.scale"]
DELTA = ([f"leg{i}.radius" for i in LEGS] + [f"leg{i}.upper_arm" for i in LEGS]
         + [f"leg{i}.forearm" for i in LEGS] + [f"leg{i}.azimuth" for i in LEGS]
         + [f"leg{i}.joint_offset" for i in LEGS] + ["tool.x", "tool.y", "tool.z"])
NAMES = BELT + CAMERA + ENCODER + DELTA
INDEX = {n: i for i, n in enumerate(NAMES)}
N_GLOBAL = len(NAMES)

# Gauge: the robot frame's x axis is defined by motor 1, and a tool offset cannot be told from
# a shift of the belt (the platform only translates: NOTES-api), so these stay at nominal.
GAUGE_FIXED = ("leg1.azimuth", "tool.x", "tool.y", "tool.z")

# Words for the identifiability report.
LABELS = {
    "belt.rot_x": "belt roll (about belt x)", "belt.rot_y": "belt pitch (about belt y)",
    "belt.rot_z": "belt yaw (about belt normal)", "belt.offset": "belt height (plane offset)",
    "camera.rot_x": "camera rotation about belt x", "camera.rot_y": "camera rotation about belt y",
    "camera.rot_z": "camera rotation about belt normal", "camera.x": "camera x (along the belt)",
    "camera.y": "camera y (across the belt)", "camera.z": "camera height",
    "encoder.scale": "encoder scale", "tool.x": "tool x", "tool.y": "tool y", "tool.z": "tool z",
}
for _i in LEGS:
    LABELS.update({f"leg{_i}.radius": f"leg {_i} effective radius",
                   f"leg{_i}.upper_arm": f"leg {_i} upper arm",
                   f"leg{_i}.forearm": f"leg {_i} forearm",
                   f"leg{_i}.azimuth": f"leg {_i} azimuth",
                   f"leg{_i}.joint_offset": f"leg {_i} joint zero"})

# Typical sizes, so that directions mixing mm and rad can be compared (mm, rad, 1).
TYPICAL = np.array([1e-3] * 3 + [1.0] + [1e-3] * 3 + [1.0] * 3 + [1e-3] + [1.0] * 9
                   + [1e-3] * 6 + [1.0] * 3)


@dataclass(frozen=True)
class Priors:
    """Manufacturing tolerances (1σ) of the Delta around its nominal geometry."""

    radius_mm: float = 2.0
    upper_arm_mm: float = 2.0
    forearm_mm: float = 2.0
    azimuth_deg: float = 0.5
    joint_offset_deg: float = 0.5

    def sigma(self) -> dict:
        s = {}
        for i in LEGS:
            s[f"leg{i}.radius"] = self.radius_mm
            s[f"leg{i}.upper_arm"] = self.upper_arm_mm
            s[f"leg{i}.forearm"] = self.forearm_mm
            s[f"leg{i}.azimuth"] = math.radians(self.azimuth_deg)
            s[f"leg{i}.joint_offset"] = math.radians(self.joint_offset_deg)
        return s


def exp_so3(w) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad), pinocchio's exponential map."""
    return pin.exp3(np.asarray(w, dtype=float))


def delta_vector(g: DeltaGeometry) -> np.ndarray:
    """The 18 Delta entries of the layout (effective radius, La, Lb, φ rad, δθ rad, tool)."""
    return np.concatenate([g.base_radius - g.platform_radius, g.upper_arm, g.forearm,
                           np.radians(g.azimuth_deg), np.radians(g.joint_offset_deg), g.tool])


def geometry_from_vector(v, template: DeltaGeometry) -> DeltaGeometry:
    v = np.asarray(v, dtype=float)
    return template.replace(base_radius=v[0:3] + template.platform_radius, upper_arm=v[3:6],
                            forearm=v[6:9], azimuth_deg=np.degrees(v[9:12]),
                            joint_offset_deg=np.degrees(v[12:15]), tool=v[15:18])


def perturb(cal: Calibration, names, delta) -> Calibration:
    """The calibration moved by ``delta`` along the named parameters (local perturbation)."""
    full = np.zeros(N_GLOBAL)
    for n, d in zip(names, delta, strict=False):
        full[INDEX[n]] = d
    H = np.array(cal.belt_to_robot, dtype=float)
    R_b = H[:3, :3] @ exp_so3(full[0:3])
    d = float(H[:3, 3] @ H[:3, 2]) + full[3]
    H_new = np.eye(4)
    H_new[:3, :3], H_new[:3, 3] = R_b, d * R_b[:, 2]
    C = cal.camera_to_belt
    if C is not None:
        C = np.array(C, dtype=float)
        C_new = np.eye(4)
        C_new[:3, :3] = C[:3, :3] @ exp_so3(full[4:7])
        C_new[:3, 3] = C[:3, 3] + full[7:10]
    else:
        C_new = None
    robot = cal.calibrated if cal.calibrated is not None else cal.nominal
    calibrated = cal.calibrated
    if np.any(full[11:] != 0):
        calibrated = geometry_from_vector(delta_vector(robot) + full[11:], robot)
    return replace(cal, belt_to_robot=H_new, camera_to_belt=C_new, calibrated=calibrated,
                   encoder_scale_mm_per_count=cal.encoder_scale_mm_per_count * (1 + full[10]))
